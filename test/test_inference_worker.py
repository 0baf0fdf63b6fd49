"""LatestWorker (ros/inference_worker.py): newest item wins, bounded, survives errors."""

import threading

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
