"""Which camera's stamps are off the others' clock (pure Python + numpy, no rclpy).

A camera stamped by another host without PTP or chrony, or one that took its time lock late, sends
good images whose stamps are seconds (or tens of milliseconds) off the other cameras'. The
approximate-time sync then never completes a set: every set waits for that camera, and the
other cameras' messages are the ones dropped as unmatched. This module finds such a camera from
the recent stamps (and arrival times) of all of them, so the node can take it out of the view set
and name the problem, and bring it back once its stamps agree again.

For cameras ``a`` and ``b``, each of ``a``'s recent stamps inside the time ``b``'s recent stamps
cover is paired with the nearest of them. The two *agree* when, over those pairs, the median stamp
distance is within a tolerance (the slop) either way, and the median arrival-time difference is
under :data:`ARRIVAL_BOUND_NS`: stamps a whole number of frame periods apart pair up too, but then
their messages arrive that far apart. A camera at half the rate of another finds a partner for each
of its stamps, although the faster one does not, hence "either way". The offset of ``a`` from
``b`` is the median of (stamp - arrival) over the pairs minus the same of ``b``, or, without
pairs (an offset beyond the windows' span), the difference of their medians over the windows.

A camera is **off** when it agrees with none of the others while at least two of those agree with
each other: with two cameras, or two pairs that disagree, there is no majority to tell which
clock is wrong, and nothing is judged (:meth:`StampAlignment.disagreeing_pairs` says what is seen).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import Collection, Sequence

import numpy as np

__all__ = ["ARRIVAL_BOUND_NS", "StampAlignment"]

# Messages of one moment arrive within this of each other, whatever their transports' latencies;
# stamps that pair up although their messages arrive farther apart are another frame's.
ARRIVAL_BOUND_NS = 250_000_000


@dataclass(frozen=True)
class _Pairing:
    """How camera ``a``'s recent stamps relate to camera ``b``'s."""

    paired: bool  # a's stamps inside the time b's cover found partners (else the offset is larger)
    distance_ns: int  # median stamp distance to the partners (or of the windows' medians, unpaired)
    arrival_ns: int | None  # median arrival difference of the pairs (paired, with arrival times)
    lead_ns: int | None  # clock offset: (stamp - arrival) of a minus that of b (with arrival times)


class StampAlignment:
    """Recent stamps of ``num_cameras`` cameras and which of them are off the others' clock."""

    def __init__(self, num_cameras: int, slop_ns: int, history: int = 32, min_stamps: int = 8) -> None:
        if num_cameras < 1 or history < 2 or not 1 <= min_stamps <= history or slop_ns < 0:
            raise ValueError(f"bad StampAlignment({num_cameras}, {slop_ns}, {history}, {min_stamps})")
        self.slop_ns = int(slop_ns)
        self.min_stamps = min_stamps
        # per camera: (stamp, arrival) of its recent messages; arrival None when not given
        self._recent: list[collections.deque[tuple[int, int | None]]] = [
            collections.deque(maxlen=history) for _ in range(num_cameras)
        ]

    def add(self, camera: int, stamp_ns: int, arrival_ns: int | None = None) -> None:
        """A stamp of ``camera``; ``arrival_ns`` (any clock common to all cameras) tells stamps a
        whole number of frame periods apart from agreeing ones, and sizes large offsets."""
        self._recent[camera].append((int(stamp_ns), None if arrival_ns is None else int(arrival_ns)))

    def forget(self, camera: int) -> None:
        """Drop a camera's stamps (its stream restarted, or it was silent)."""
        self._recent[camera].clear()

    def _arrays(self, camera: int) -> tuple[np.ndarray, np.ndarray | None]:
        stamps = np.array([s for s, _ in self._recent[camera]], dtype=np.int64)
        arrivals = [t for _, t in self._recent[camera]]
        return stamps, None if None in arrivals else np.array(arrivals, dtype=np.int64)

    def _pairing(self, a: int, b: int) -> _Pairing | None:
        """``a``'s stamps paired with ``b``'s nearest (module docstring); None without
        ``min_stamps`` stamps of both."""
        if len(self._recent[a]) < self.min_stamps or len(self._recent[b]) < self.min_stamps:
            return None
        mine, mine_t = self._arrays(a)
        theirs, theirs_t = self._arrays(b)
        order = np.argsort(theirs, kind="stable")
        theirs = theirs[order]
        theirs_t = None if theirs_t is None else theirs_t[order]
        timed = mine_t is not None and theirs_t is not None
        # only the time b's window covers: a slower camera's older stamps have no partner there
        inside = (mine >= theirs[0] - self.slop_ns) & (mine <= theirs[-1] + self.slop_ns)
        if inside.sum() < 2:  # an offset beyond the windows' span
            lead = int(np.median(mine - mine_t) - np.median(theirs - theirs_t)) if timed else None
            return _Pairing(False, int(np.median(mine) - np.median(theirs)), None, lead)
        shared = mine[inside]
        pos = np.clip(np.searchsorted(theirs, shared), 1, len(theirs) - 1)
        nearest = np.where(np.abs(shared - theirs[pos - 1]) <= np.abs(shared - theirs[pos]), pos - 1, pos)
        distance = int(np.median(shared - theirs[nearest]))
        if not timed:
            return _Pairing(True, distance, None, None)
        arrival = mine_t[inside] - theirs_t[nearest]
        lead = (shared - theirs[nearest]) - arrival  # (stamp - arrival) of a minus that of b
        return _Pairing(True, distance, int(np.median(arrival)), int(np.median(lead)))

    def offset_ns(self, a: int, b: int) -> int | None:
        """The offset of ``a``'s clock from ``b``'s (see the module docstring); None without
        ``min_stamps`` stamps of both."""
        pairing = self._pairing(a, b)
        if pairing is None:
            return None
        return pairing.lead_ns if pairing.lead_ns is not None else pairing.distance_ns

    def _one_way(self, a: int, b: int, tolerance_ns: int) -> bool:
        pairing = self._pairing(a, b)
        if pairing is None or not pairing.paired or abs(pairing.distance_ns) > tolerance_ns:
            return False
        return pairing.arrival_ns is None or abs(pairing.arrival_ns) <= ARRIVAL_BOUND_NS

    def _agree(self, a: int, b: int, tolerance_ns: int) -> bool:
        return self._one_way(a, b, tolerance_ns) or self._one_way(b, a, tolerance_ns)

    def verdicts(self, candidates: Sequence[int], off_now: Collection[int] = ()) -> dict[int, float | None]:
        """For each of the ``candidates`` (the cameras otherwise usable) that can be judged, its offset
        in seconds from the others' clock (median over those that agree with each other), or None
        where it agrees with one of them. Not judged (absent): cameras with fewer than
        ``min_stamps`` stamps, and any camera when no two others agree (no majority).

        ``off_now``: the cameras found off before; they must come within half the slop to agree
        again, so a camera near the slop does not flap in and out."""
        cams = [c for c in candidates if len(self._recent[c]) >= self.min_stamps]
        agree: dict[tuple[int, int], bool] = {}
        for i, a in enumerate(cams):
            for b in cams[i + 1 :]:
                tolerance = self.slop_ns // 2 if a in off_now or b in off_now else self.slop_ns
                agree[(a, b)] = agree[(b, a)] = self._agree(a, b, tolerance)
        result: dict[int, float | None] = {}
        for a in cams:
            others = [b for b in cams if b != a]
            if any(agree[(a, b)] for b in others):
                result[a] = None
                continue
            cluster = [b for b in others if any(agree[(b, c)] for c in others if c != b)]
            if len(cluster) >= 2:
                offsets = [o for o in (self.offset_ns(a, b) for b in cluster) if o is not None]
                result[a] = float(np.median(offsets)) * 1e-9
        return result

    def off_cameras(self, candidates: Sequence[int]) -> dict[int, float]:
        """The judged cameras that are off the others' clock, with their offsets (see :meth:`verdicts`)."""
        return {c: off for c, off in self.verdicts(candidates).items() if off is not None}

    def disagreeing_pairs(self, cameras: Sequence[int]) -> list[tuple[int, int, float]]:
        """Pairs of ``cameras`` whose stamps disagree, as (a, b, offset of a from b in seconds): what
        there is to report when no majority tells which clock is off."""
        cams = [c for c in cameras if len(self._recent[c]) >= self.min_stamps]
        return [(a, b, float(self.offset_ns(a, b) or 0) * 1e-9)
                for i, a in enumerate(cams) for b in cams[i + 1 :] if not self._agree(a, b, self.slop_ns)]
