"""Finding the camera whose stamps are off the others' clock."""

from __future__ import annotations

import numpy as np
import pytest

from freeomnimvs_ros.ros.stamp_alignment import StampAlignment

MS = 1_000_000
PERIOD = 33 * MS  # 30 Hz


def _feed(align: StampAlignment, offsets_ns, frames: int = 40, jitter_ns: int = 0, rates=None, seed: int = 0):
    """``frames`` frames of every camera, camera i's stamps shifted by ``offsets_ns[i]``, arriving
    interleaved as a real rig's do; ``rates[i]`` = k keeps only every k-th frame of camera i."""
    rng = np.random.default_rng(seed)
    for f in range(frames):
        for cam, offset in enumerate(offsets_ns):
            if rates and f % rates[cam]:
                continue
            align.add(cam, 10**12 + f * PERIOD + offset + int(rng.integers(-jitter_ns, jitter_ns + 1)))


def test_synchronised_cameras_are_all_fine_with_jitter_and_mixed_rates():
    align = StampAlignment(4, slop_ns=10 * MS)
    _feed(align, [0, 0, 0, 0], jitter_ns=2 * MS, rates=[1, 1, 2, 1])  # camera 3 at 15 Hz
    assert align.off_cameras(range(4)) == {}
    assert abs(align.offset_ns(0, 1)) <= 4 * MS


@pytest.mark.parametrize("offset_ns", [5_000 * MS, -5_000 * MS, 48 * MS, -15 * MS])
def test_the_camera_off_the_others_clock_is_found_with_its_offset(offset_ns):
    align = StampAlignment(4, slop_ns=10 * MS)
    _feed(align, [0, 0, 0, offset_ns])
    off = align.off_cameras(range(4))
    assert list(off) == [3]
    # beyond half a frame period the nearest stamp is another frame's: the offset is known modulo the period
    expected = offset_ns if abs(offset_ns) < PERIOD / 2 or abs(offset_ns) > 40 * PERIOD else None
    if expected is not None:
        assert off[3] == pytest.approx(expected * 1e-9, abs=2e-3)
    # only the cameras asked about are judged: without camera 4, nobody is off
    assert align.off_cameras([0, 1, 2]) == {}


def test_no_majority_no_verdict():
    align = StampAlignment(4, slop_ns=10 * MS)
    _feed(align, [0, 0, 500 * MS, 500 * MS])  # two pairs that disagree: which clock is wrong?
    assert align.off_cameras(range(4)) == {}
    two = StampAlignment(2, slop_ns=10 * MS)
    _feed(two, [0, 500 * MS])
    assert two.off_cameras(range(2)) == {}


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
