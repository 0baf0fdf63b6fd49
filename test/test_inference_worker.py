"""LatestWorker (ros/inference_worker.py): newest item wins, bounded, survives errors."""

import threading
import time

import pytest

from freeomnimvs_ros.ros.inference_worker import LatestWorker


def test_newest_wins_and_stale_counted():
    gate = threading.Event()
    started = threading.Event()
    done = []

    def process(item):
        started.set()
        gate.wait(5)
        done.append(item)

    w = LatestWorker(process)
    try:
        w.submit(0)
        assert started.wait(5)
        for k in range(1, 100):  # submitted while 0 is in progress: only the newest survives
            w.submit(k)
        assert w.dropped_stale == 98
        gate.set()
        assert w.wait_idle(5)
        assert done == [0, 99]
        assert w.processed == 2 and w.submitted == 100
    finally:
        assert w.stop(5)


def test_errors_do_not_kill_the_worker():
    errors = []
    seen = []

    def process(item):
        if item == "bad":
            raise RuntimeError("boom")
        seen.append(item)

    w = LatestWorker(process, on_error=errors.append)
    try:
        w.submit("bad")
        assert w.wait_idle(5)
        w.submit("good")
        assert w.wait_idle(5)
        assert seen == ["good"] and w.errors == 1 and str(errors[0]) == "boom" and w.alive
    finally:
        w.stop(5)


def test_poke_runs_prepare_without_item():
    calls = []
    w = LatestWorker(lambda item: calls.append(("process", item)), prepare=lambda: calls.append("prepare"))
    try:
        w.poke()
        assert w.wait_idle(5)
        assert calls == ["prepare"]
        w.submit(1)
        assert w.wait_idle(5)
        assert calls == ["prepare", "prepare", ("process", 1)]
    finally:
        w.stop(5)


def test_sets_submitted_during_a_long_prepare_replace_the_one_pending_when_it_began():
    """A sweep-table rebuild (prepare) takes seconds: the set pending when it began was processed
    after it, seconds stale, while newer sets waited."""
    rebuilding, release, done = threading.Event(), threading.Event(), []
    rebuilds = iter([True])

    def prepare():
        if next(rebuilds, False):
            rebuilding.set()
            release.wait(5)

    w = LatestWorker(done.append, prepare=prepare)
    try:
        w.submit("old")
        assert rebuilding.wait(5)
        w.submit("newer")
        w.submit("newest")
        release.set()
        assert w.wait_idle(5)
        assert done == ["newest"] and w.dropped_stale == 2 and w.processed == 1
    finally:
        assert w.stop(5)


def test_stop_during_prepare_processes_nothing():
    rebuilding, release, done = threading.Event(), threading.Event(), []

    def prepare():
        rebuilding.set()
        release.wait(5)

    w = LatestWorker(done.append, prepare=prepare)
    w.submit("set")
    assert rebuilding.wait(5)
    stopper = threading.Thread(target=w.stop, args=(5,))
    stopper.start()
    deadline = time.monotonic() + 5
    while not w._stop and time.monotonic() < deadline:  # stop() has begun (no sleep: a loaded machine)
        time.sleep(0.005)
    release.set()
    stopper.join(5)
    assert not w.alive and done == []


def test_stop_discards_pending_and_joins():
    gate, started = threading.Event(), threading.Event()
    done = []
    w = LatestWorker(lambda item: (started.set(), gate.wait(5), done.append(item)))
    w.submit(1)
    assert started.wait(5)  # 1 is in progress (no sleep: a loaded machine may start it late)
    w.submit(2)
    release = threading.Timer(0.2, gate.set)  # 1 finishes while stop() is already joining
    release.start()
    assert w.stop(5)
    release.join()
    assert not w.alive and done == [1]
    assert not w.submit(3)


def test_min_period_caps_the_rate_and_keeps_the_newest():
    import time

    starts, done = [], []

    def process(item):
        starts.append(w._last_start)  # the worker's own start time, where the cap acts
        done.append(item)

    w = LatestWorker(process, min_period_s=0.25)
    try:
        t0 = time.monotonic()
        k = 0
        # 100 Hz of submissions for 1 s, and on until four were processed (a stall of this process
        # can take part of that second)
        while time.monotonic() - t0 < 1.0 or (len(done) < 4 and time.monotonic() - t0 < 20.0):
            w.submit(k)
            k += 1
            time.sleep(0.01)
        elapsed = time.monotonic() - t0
        assert w.wait_idle(5)
        gaps = [b - a for a, b in zip(starts, starts[1:])]
        # at 4 Hz (+ the first), not one for each of the ~100 a second
        assert 4 <= len(done) <= 4 * elapsed + 2 and min(gaps) >= 0.25 - 1e-6, (gaps, elapsed)
        assert done[-1] == k - 1  # the set processed after the last wait is the newest one
        assert w.dropped_stale == k - len(done)
    finally:
        w.stop(5)


def test_poke_is_not_held_back_by_the_rate_cap():
    import time

    calls = []
    w = LatestWorker(lambda item: calls.append(("process", item)), prepare=lambda: calls.append("prepare"),
                     min_period_s=5.0)
    try:
        w.submit(1)
        assert w.wait_idle(2) and calls == ["prepare", ("process", 1)]
        w.submit(2)  # waits for the period
        time.sleep(0.1)
        w.poke()
        deadline = time.monotonic() + 2
        while calls.count("prepare") < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert calls == ["prepare", ("process", 1), "prepare"]  # prepared now, item 2 still waits
        assert w.busy
    finally:
        w.stop(5)
    import pytest

    with pytest.raises(ValueError, match="min_period_s"):
        LatestWorker(lambda item: None, min_period_s=-1.0)


def test_lifting_the_rate_cap_while_an_item_waits_starts_it_at_once():
    import time

    starts = []
    w = LatestWorker(lambda item: starts.append((item, w._last_start)), min_period_s=30.0)
    try:
        w.submit(1)
        assert w.wait_idle(5) and [i for i, _ in starts] == [1]
        w.submit(2)  # held back by the 30 s cap
        time.sleep(0.3)
        assert len(starts) == 1
        lifted = time.monotonic()
        w.set_min_period(0.0)
        assert w.wait_idle(5) and [i for i, _ in starts] == [1, 2]
        assert starts[1][1] - lifted < 10.0  # not the rest of the 30 s
        w.set_min_period(0.5)  # a new cap counts from the last start
        w.submit(3)
        assert w.wait_idle(5) and starts[2][1] - starts[1][1] >= 0.5 - 1e-6
        with pytest.raises(ValueError, match="min_period_s"):
            w.set_min_period(float("nan"))
    finally:
        w.stop(5)


def test_a_rate_cap_longer_than_a_thread_can_wait_holds_without_ending_the_worker():
    """A period past threading.TIMEOUT_MAX once raised OverflowError in the worker thread, which
    ended it for good: no more depth until a restart. The cap now holds the item, and a lifted cap
    starts it."""
    done = []
    w = LatestWorker(done.append, min_period_s=2 * threading.TIMEOUT_MAX)
    try:
        w.submit(1)
        assert w.wait_idle(5) and done == [1]  # the first item starts at once
        w.submit(2)  # held by the cap
        time.sleep(0.3)
        assert w.alive and done == [1] and w.busy
        w.set_min_period(0.0)
        assert w.wait_idle(5) and done == [1, 2] and w.alive
    finally:
        assert w.stop(5)
