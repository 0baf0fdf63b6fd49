"""Finding the camera whose stamps are off the others' clock."""

from __future__ import annotations

import numpy as np
import pytest

from freeomnimvs_ros.ros.stamp_alignment import StampAlignment

MS = 1_000_000
PERIOD = 33 * MS  # 30 Hz


def _feed(align: StampAlignment, offsets_ns, frames: int = 40, jitter_ns: int = 0, rates=None, seed: int = 0,
          arrivals: bool = True):
    """``frames`` frames of every camera, camera i's stamps shifted by ``offsets_ns[i]``, arriving
    interleaved as a real rig's do (a few ms after capture, on the receiver's clock); ``rates[i]`` =
    k keeps only every k-th frame of camera i; ``arrivals=False`` gives stamps only."""
    rng = np.random.default_rng(seed)
    for f in range(frames):
        for cam, offset in enumerate(offsets_ns):
            if rates and f % rates[cam]:
                continue
            arrival = 5 * 10**9 + f * PERIOD + (3 + cam) * MS + int(rng.integers(0, 2 * MS))
            align.add(cam, 10**12 + f * PERIOD + offset + int(rng.integers(-jitter_ns, jitter_ns + 1)),
                      arrival if arrivals else None)


@pytest.mark.parametrize("rates", [[1, 1, 2, 1], [1, 1, 15, 1], [1, 4, 6, 1]])
@pytest.mark.parametrize("jitter_ms", [0, 2])
def test_synchronised_cameras_are_all_fine_at_any_rates(rates, jitter_ms):
    """A camera at 15 Hz (or 2 Hz) beside 30 Hz ones keeps its stamps over a longer time: its older
    stamps have no partner in the others' windows, which must not make it look off."""
    for arrivals in (True, False):
        align = StampAlignment(4, slop_ns=10 * MS)
        _feed(align, [0, 0, 0, 0], frames=300, jitter_ns=jitter_ms * MS, rates=rates, arrivals=arrivals)
        assessment = align.assess(range(4))
        assert align.off_cameras(range(4)) == {} and assessment.lagging == {}, (rates, jitter_ms, arrivals)
    assert abs(align.offset_ns(0, 1)) <= 2 * jitter_ms * MS + 1


@pytest.mark.parametrize("offset_ns", [5_000 * MS, -5_000 * MS, 900 * MS, -15 * MS, 48 * MS])
def test_the_camera_off_the_others_clock_is_found_with_its_offset(offset_ns):
    align = StampAlignment(4, slop_ns=10 * MS)
    _feed(align, [0, 0, 0, offset_ns])
    off = align.off_cameras(range(4))
    assert list(off) == [3]
    # sized from stamp minus arrival: 900 ms is 27.3 periods, its stamps 9 ms from another frame's
    assert off[3] == pytest.approx(offset_ns * 1e-9, abs=6e-3)
    # only the cameras asked about are judged: without camera 4, nobody is off
    assert align.off_cameras([0, 1, 2]) == {}


def test_without_arrival_times_an_offset_near_whole_periods_pairs_with_another_frame():
    """What arrival times are for: 900 ms is 9 ms from 27 periods, within the slop by stamps alone."""
    align = StampAlignment(4, slop_ns=10 * MS)
    _feed(align, [0, 0, 0, 900 * MS], arrivals=False)
    assert align.off_cameras(range(4)) == {}
    far = StampAlignment(4, slop_ns=10 * MS)
    _feed(far, [0, 0, 0, 5_000 * MS], arrivals=False)  # beyond the windows' span: found all the same
    assert list(far.off_cameras(range(4))) == [3]


def test_a_camera_found_off_must_come_within_half_the_slop_to_return():
    align = StampAlignment(4, slop_ns=10 * MS)
    _feed(align, [0, 0, 0, 8 * MS])
    assert align.verdicts(range(4)) == {0: None, 1: None, 2: None, 3: None}  # 8 ms: within the slop
    held = align.verdicts(range(4), off_now={3})
    assert held[3] == pytest.approx(8e-3, abs=3e-3)  # but not within half of it: stays off
    close = StampAlignment(4, slop_ns=10 * MS)
    _feed(close, [0, 0, 0, 3 * MS])
    assert close.verdicts(range(4), off_now={3})[3] is None


def test_cameras_with_too_few_stamps_are_not_judged():
    align = StampAlignment(4, slop_ns=10 * MS)
    _feed(align, [0, 0, 0, 5_000 * MS])
    align.forget(3)  # silent, then back: not enough stamps to judge yet
    for f in range(3):
        align.add(3, 10**12 + 5 * 10**9 + f * PERIOD, 5 * 10**9 + f * PERIOD)
    verdicts = align.verdicts(range(4))
    assert 3 not in verdicts and verdicts[0] is None


def test_no_majority_no_verdict_but_the_disagreement_is_seen():
    align = StampAlignment(4, slop_ns=10 * MS)
    _feed(align, [0, 0, 500 * MS, 500 * MS])  # two pairs that disagree: which clock is wrong?
    assert align.off_cameras(range(4)) == {}
    pairs = align.disagreeing_pairs(range(4))
    assert [(a, b) for a, b, _ in pairs] == [(0, 2), (0, 3), (1, 2), (1, 3)]
    assert pairs[0][2] == pytest.approx(-0.5, abs=6e-3)
    two = StampAlignment(2, slop_ns=10 * MS)
    _feed(two, [0, 500 * MS])
    assert two.off_cameras(range(2)) == {} and len(two.disagreeing_pairs(range(2))) == 1


def test_too_few_stamps_and_forget():
    align = StampAlignment(3, slop_ns=10 * MS, min_stamps=8)
    _feed(align, [0, 0, 900 * MS], frames=5)
    assert align.off_cameras(range(3)) == {} and align.offset_ns(0, 2) is None
    _feed(align, [0, 0, 900 * MS], frames=40)
    assert list(align.off_cameras(range(3))) == [2]
    align.forget(2)  # its stream restarted
    assert align.off_cameras(range(3)) == {}
    with pytest.raises(ValueError):
        StampAlignment(4, slop_ns=-1)


def test_a_large_offset_is_sized_from_stamp_minus_arrival_whatever_the_rates():
    """Camera 3 at 15 Hz and 5 s ahead: its 32 stamps span twice the others' time, so the medians of
    the stamps would be off by half a second; stamp minus arrival is not."""
    align = StampAlignment(4, slop_ns=10 * MS)
    for f in range(80):
        arrival = 5 * 10**9 + f * PERIOD + 3 * MS  # the receiving host's clock, 3 ms latency
        for cam in range(4):
            if cam == 3 and f % 2:
                continue
            stamp = 10**12 + f * PERIOD + (5_000 * MS if cam == 3 else 0)
            align.add(cam, stamp, arrival)
    off = align.off_cameras(range(4))
    assert list(off) == [3] and off[3] == pytest.approx(5.0, abs=1e-3)


def test_a_camera_delivering_late_with_right_stamps_is_fine_within_the_sync_queue():
    """Right stamps, messages 0.2 s late (a slow link): the sync's queue of 10 holds 0.33 s at
    30 Hz, so it is matched and must stay. 0.5 s late is beyond what the queue holds."""
    for late_ms, off in ((200, False), (500, True)):
        align = StampAlignment(4, slop_ns=10 * MS, queue_size=10)
        for f in range(60):
            for cam in range(4):
                arrival = 5 * 10**9 + f * PERIOD + 3 * MS + (late_ms * MS if cam == 3 else 0)
                align.add(cam, 10**12 + f * PERIOD, arrival)
        assert (3 in align.off_cameras(range(4))) is off, late_ms
        if not off:  # kept, but named: its arrivals cannot tell a slow link from a clock 6 periods off
            assert align.assess(range(4)).lagging == {3: pytest.approx(0.2, abs=3e-3)}


@pytest.mark.parametrize("offset_ms, lagging", [(8, False), (33, False), (66, True), (200, True), (-300, True)])
def test_a_clock_off_by_whole_periods_is_matched_but_its_arrivals_name_it(offset_ms, lagging):
    """Stamps 200 ms ahead are 6 periods and 2 ms from another frame's: within the slop, so the sync
    fuses them with images taken 0.2 s apart. Their arrivals are 0.2 s early against every other
    camera's: more than a frame period (+ slop) from all, where a latency spread is not. One
    period (33 ms) is within that bound, the price of telling it from a driver a frame late."""
    align = StampAlignment(4, slop_ns=10 * MS)
    _feed(align, [0, 0, 0, offset_ms * MS])
    assessment = align.assess(range(4))
    assert all(v is None for v in assessment.verdicts.values())
    if lagging:  # + = arrives later: a clock ahead pairs with later frames, so its own arrive earlier
        assert list(assessment.lagging) == [3]
        assert assessment.lagging[3] == pytest.approx(-round(offset_ms / 33) * PERIOD * 1e-9, abs=5e-3)
    else:
        assert assessment.lagging == {}
    # with only two cameras besides it on the others' clock it is still named; with one, not
    assert list(align.assess([0, 1, 3]).lagging) == ([3] if lagging else [])
    assert align.assess([0, 3]).lagging == {}


def test_arrivals_in_bursts_do_not_shrink_what_the_sync_queue_holds():
    """A starved executor delivers messages in bursts: their median arrival gap collapses to a
    millisecond, and a camera 0.3 s late with right stamps (matched by the sync's queue) was no
    longer judged to agree. The queue's span now also goes by the stamps' period."""
    align = StampAlignment(4, slop_ns=10 * MS)
    for f in range(60):
        burst = 5 * 10**9 + (f // 5 + 1) * 5 * PERIOD  # five frames at once
        for cam in range(4):
            align.add(cam, 10**12 + f * PERIOD, burst + (300 * MS if cam == 2 else 0) + cam * MS)
    assessment = align.assess(range(4))
    assert assessment.verdicts == {0: None, 1: None, 2: None, 3: None}
    assert list(assessment.lagging) == [2] and assessment.lagging[2] == pytest.approx(0.3, abs=5e-3)
