"""Which camera's stamps are off the others' clock (pure Python + numpy, no rclpy).

A camera stamped by another host without PTP or chrony, or one that took its time lock late, sends
good images whose stamps are seconds (or tens of milliseconds) off the other cameras'. The
approximate-time sync then never completes a set: every set waits for that camera, and the
other cameras' messages are the ones dropped as unmatched. This module finds such a camera from
the recent stamps of all of them, so the node can take it out of the view set and name the
problem, and bring it back once its stamps agree again.

For cameras ``a`` and ``b``, the offset of ``a`` from ``b`` is the median, over ``a``'s recent
stamps, of the signed distance to the nearest of ``b``'s recent stamps. Two cameras *agree* when
the offset either way is within the slop: a camera at half the rate of the other finds a partner
for each of its stamps, although the faster one does not. A camera is **off** when it agrees with
none of the others while at least two of those agree with each other: with two cameras, or two
pairs that disagree, there is no majority to tell which clock is wrong, and nothing is judged.
"""

from __future__ import annotations

import collections
from typing import Sequence

import numpy as np

__all__ = ["StampAlignment"]


class StampAlignment:
    """Recent stamps of ``num_cameras`` cameras and which of them are off the others' clock."""

    def __init__(self, num_cameras: int, slop_ns: int, history: int = 32, min_stamps: int = 8) -> None:
        if num_cameras < 1 or history < 2 or not 1 <= min_stamps <= history or slop_ns < 0:
            raise ValueError(f"bad StampAlignment({num_cameras}, {slop_ns}, {history}, {min_stamps})")
        self.slop_ns = int(slop_ns)
        self.min_stamps = min_stamps
        self._stamps: list[collections.deque[int]] = [collections.deque(maxlen=history) for _ in range(num_cameras)]
        # stamp minus arrival time: the camera's clock offset plus its latency, whatever its rate
        self._lead: list[collections.deque[int]] = [collections.deque(maxlen=history) for _ in range(num_cameras)]

    def add(self, camera: int, stamp_ns: int, arrival_ns: int | None = None) -> None:
        """A stamp of ``camera``; ``arrival_ns`` (any clock common to all cameras) sizes large offsets."""
        self._stamps[camera].append(int(stamp_ns))
        if arrival_ns is not None:
            self._lead[camera].append(int(stamp_ns) - int(arrival_ns))

    def forget(self, camera: int) -> None:
        """Drop a camera's stamps (its stream restarted: a bag played again, a driver restarted)."""
        self._stamps[camera].clear()
        self._lead[camera].clear()

    def offset_ns(self, a: int, b: int) -> int | None:
        """Median signed distance from ``a``'s recent stamps to the nearest of ``b``'s; None without
        ``min_stamps`` stamps of both."""
        if len(self._stamps[a]) < self.min_stamps or len(self._stamps[b]) < self.min_stamps:
            return None
        mine = np.fromiter(self._stamps[a], dtype=np.int64)
        theirs = np.sort(np.fromiter(self._stamps[b], dtype=np.int64))
        if mine.min() > theirs[-1] or mine.max() < theirs[0]:
            # no overlap at all (an offset beyond the history's span): the nearest stamp would be
            # the window's end; stamp minus arrival gives the size (the latencies nearly cancel),
            # else the medians of the stamps do
            lead_a, lead_b = self._lead[a], self._lead[b]
            if len(lead_a) >= self.min_stamps and len(lead_b) >= self.min_stamps:
                return int(np.median(np.fromiter(lead_a, np.int64)) - np.median(np.fromiter(lead_b, np.int64)))
            return int(np.median(mine) - np.median(theirs))
        pos = np.clip(np.searchsorted(theirs, mine), 1, len(theirs) - 1)
        before, after = theirs[pos - 1], theirs[pos]
        nearest = np.where(np.abs(mine - before) <= np.abs(mine - after), before, after)
        return int(np.median(mine - nearest))

    def _agree(self, a: int, b: int) -> bool | None:
        ab, ba = self.offset_ns(a, b), self.offset_ns(b, a)
        if ab is None or ba is None:
            return None
        return abs(ab) <= self.slop_ns or abs(ba) <= self.slop_ns

    def off_cameras(self, candidates: Sequence[int]) -> dict[int, float]:
        """Of the ``candidates`` (the cameras otherwise usable), those whose stamps are off the others'
        clock, with their offset in seconds (median over the cameras that agree with each other)."""
        cams = [c for c in candidates if len(self._stamps[c]) >= self.min_stamps]
        agree = {(a, b): self._agree(a, b) for a in cams for b in cams if a < b}

        def agrees(a: int, b: int) -> bool:
            return bool(agree[(a, b) if a < b else (b, a)])

        off: dict[int, float] = {}
        for a in cams:
            others = [b for b in cams if b != a]
            if any(agrees(a, b) for b in others):
                continue
            # a majority: two or more of the others that agree with each other
            cluster = [b for b in others if any(agrees(b, c) for c in others if c != b)]
            if len(cluster) >= 2:
                offsets = [self.offset_ns(a, b) for b in cluster]
                off[a] = float(np.median([o for o in offsets if o is not None])) * 1e-9
        return off
