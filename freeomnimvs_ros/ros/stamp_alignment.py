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
within what the sync's queue of ``b`` holds (``queue_size`` messages at its rate): stamps a
whole number of frame periods apart pair up too, but then their messages arrive that far apart,
and a message later than the queue lasts is never matched anyway. A camera at half the rate of another finds a partner for each
of its stamps, although the faster one does not, hence "either way". The offset of ``a`` from
``b`` is the median over the pairs of (stamp - arrival) of ``a`` minus that of ``b``; without
pairs (an offset beyond the windows' span), the difference of the windows' medians of (stamp -
arrival), or of the stamps when arrival times are not known.

A camera is **off** when it agrees with none of the others while at least two of those agree with
each other: with two cameras, or two pairs that disagree, there is no majority to tell which
clock is wrong, and nothing is judged (:meth:`StampAlignment.disagreeing_pairs` says what is seen).

A camera that agrees, but whose messages arrive more than a frame period (plus the slop, and at
least 50 ms) from every other camera's of the same stamps, is **lagging**
(:attr:`Assessment.lagging`): a slow link, or a clock a whole number of periods off, whose images
the sync fuses with others taken that far apart. Stamps and arrivals cannot tell the two apart, so
it is named, not dropped.
"""

from __future__ import annotations

import collections
import dataclasses
from dataclasses import dataclass
from typing import Collection, Sequence

import numpy as np

__all__ = ["Assessment", "StampAlignment"]

# lagging needs arrivals this far apart at least: executor callbacks of a loaded host, which the
# arrival times are taken in, run tens of milliseconds late, at high camera rates over a frame
LAG_FLOOR_NS = 50_000_000


@dataclass(frozen=True)
class _Pairing:
    """How camera ``a``'s recent stamps relate to camera ``b``'s."""

    paired: bool  # a's stamps inside the time b's cover found partners (else the offset is larger)
    distance_ns: int  # median stamp distance to the partners (or of the windows' medians, unpaired)
    arrival_ns: int | None  # median arrival difference of the pairs (paired, with arrival times)
    lead_ns: int | None  # clock offset: (stamp - arrival) of a minus that of b (with arrival times)


@dataclass(frozen=True)
class _Window:
    """A camera's recent stamps, their arrival times (None if not all known), how long its sync
    queue lasts at its rate, and its arrival period."""

    stamps: np.ndarray
    arrivals: np.ndarray | None
    queue_span_ns: float | None
    period_ns: float | None = None  # median gap between its arrivals


@dataclass(frozen=True)
class Assessment:
    """What the recent stamps say about the cameras' clocks.

    ``verdicts``: for each camera that can be judged, its offset in seconds from the others'
    clock (median over those that agree with each other), or None where it agrees with one of
    them. Not judged (absent): cameras with fewer than ``min_stamps`` stamps, and any camera when
    no two others agree (no majority). ``disagreeing``: every pair (a, b, offset of a from b in
    seconds) whose stamps disagree beyond the slop: what there is to report without a majority.
    """

    verdicts: dict[int, float | None]
    disagreeing: list[tuple[int, int, float]]
    # cameras whose stamps agree with the others' but whose messages arrive more than a frame period
    # (plus the slop, at least LAG_FLOOR_NS) after or before every other camera's of the same stamps:
    # a slow link, or a clock a whole number of periods off, whose images are fused with others taken
    # that far apart.
    # The two look alike in stamps and arrivals; the median arrival difference in seconds, + = later.
    lagging: dict[int, float] = dataclasses.field(default_factory=dict)


class StampAlignment:
    """Recent stamps of ``num_cameras`` cameras and which of them are off the others' clock."""

    def __init__(self, num_cameras: int, slop_ns: int, queue_size: int = 10, history: int = 32,
                 min_stamps: int = 8) -> None:
        if num_cameras < 1 or history < 2 or not 1 <= min_stamps <= history or slop_ns < 0 or queue_size < 1:
            raise ValueError(f"bad StampAlignment({num_cameras}, {slop_ns}, {queue_size}, {history}, {min_stamps})")
        self.slop_ns = int(slop_ns)
        self.queue_size = queue_size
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

    def _arrays(self, camera: int) -> _Window:
        recent = self._recent[camera]
        stamps = np.fromiter((s for s, _ in recent), dtype=np.int64, count=len(recent))
        if any(t is None for _, t in recent):
            return _Window(stamps, None, None)
        arrivals = np.fromiter((t for _, t in recent), dtype=np.int64, count=len(recent))
        # the frame period, by arrivals; and how long the sync's queue of this camera lasts (a
        # message later than that is never matched), by the longer of the arrivals' and the stamps'
        # periods: arrivals come in bursts on a busy host (an executor starved for a moment delivers
        # several at once), and their median gap then collapses, where the stamps' does not
        period = float(np.median(np.diff(np.sort(arrivals)))) if len(arrivals) > 1 else 0.0
        stamp_period = float(np.median(np.diff(np.sort(stamps)))) if len(stamps) > 1 else 0.0
        return _Window(stamps, arrivals, self.queue_size * max(period, stamp_period), period)

    def _pairing(self, mine: _Window, theirs_window: _Window) -> _Pairing:
        """``a``'s stamps (``mine``) paired with ``b``'s nearest (module docstring)."""
        order = np.argsort(theirs_window.stamps, kind="stable")
        theirs = theirs_window.stamps[order]
        mine_t = mine.arrivals
        theirs_t = None if theirs_window.arrivals is None else theirs_window.arrivals[order]
        timed = mine_t is not None and theirs_t is not None
        stamps = mine.stamps
        # only the time b's window covers: a slower camera's older stamps have no partner there
        inside = (stamps >= theirs[0] - self.slop_ns) & (stamps <= theirs[-1] + self.slop_ns)
        if inside.sum() < 2:  # an offset beyond the windows' span
            lead = int(np.median(stamps - mine_t) - np.median(theirs - theirs_t)) if timed else None
            return _Pairing(False, int(np.median(stamps) - np.median(theirs)), None, lead)
        shared = stamps[inside]
        pos = np.clip(np.searchsorted(theirs, shared), 1, len(theirs) - 1)
        nearest = np.where(np.abs(shared - theirs[pos - 1]) <= np.abs(shared - theirs[pos]), pos - 1, pos)
        distance = int(np.median(shared - theirs[nearest]))
        if not timed:
            return _Pairing(True, distance, None, None)
        arrival = mine_t[inside] - theirs_t[nearest]
        lead = (shared - theirs[nearest]) - arrival  # (stamp - arrival) of a minus that of b
        return _Pairing(True, distance, int(np.median(arrival)), int(np.median(lead)))

    def assess(self, candidates: Sequence[int], off_now: Collection[int] = ()) -> Assessment:
        """Judge the ``candidates`` (the cameras otherwise usable): see :class:`Assessment`.

        ``off_now``: the cameras found off before; they must come within half the slop to agree
        again, so a camera near the slop does not flap in and out."""
        cams = [c for c in candidates if len(self._recent[c]) >= self.min_stamps]
        windows = {c: self._arrays(c) for c in cams}
        pairing = {(a, b): self._pairing(windows[a], windows[b]) for a in cams for b in cams if a != b}

        def one_way(a: int, b: int, tolerance_ns: int) -> bool:
            p = pairing[(a, b)]
            if not p.paired or abs(p.distance_ns) > tolerance_ns:
                return False
            bound = windows[b].queue_span_ns
            return p.arrival_ns is None or bound is None or abs(p.arrival_ns) <= bound

        def offset(a: int, b: int) -> int:
            p = pairing[(a, b)]
            return p.lead_ns if p.lead_ns is not None else p.distance_ns

        agree: dict[tuple[int, int], bool] = {}
        disagreeing = []
        for i, a in enumerate(cams):
            for b in cams[i + 1 :]:
                agrees = one_way(a, b, self.slop_ns) or one_way(b, a, self.slop_ns)
                if not agrees:
                    disagreeing.append((a, b, offset(a, b) * 1e-9))
                elif a in off_now or b in off_now:  # back only within half the slop
                    agrees = one_way(a, b, self.slop_ns // 2) or one_way(b, a, self.slop_ns // 2)
                agree[(a, b)] = agree[(b, a)] = agrees
        verdicts: dict[int, float | None] = {}
        for a in cams:
            others = [b for b in cams if b != a]
            if any(agree[(a, b)] for b in others):
                verdicts[a] = None
                continue
            cluster = [b for b in others if any(agree[(b, c)] for c in others if c != b)]
            if len(cluster) >= 2:
                verdicts[a] = float(np.median([offset(a, b) for b in cluster])) * 1e-9
        return Assessment(verdicts, disagreeing, self._lagging(cams, verdicts, pairing, windows))

    def _lagging(self, cams: list[int], verdicts: dict[int, float | None], pairing: dict[tuple[int, int], _Pairing],
                 windows: dict[int, _Window]) -> dict[int, float]:
        """:attr:`Assessment.lagging`: of the cameras on the others' clock, those whose arrivals are
        more than a frame period (+ slop) from every other's, judged when at least two others are."""
        fine = [c for c in cams if verdicts.get(c, False) is None]
        lagging = {}
        for a in fine:
            gaps = []
            for b in (b for b in fine if b != a):
                p, period = pairing[(a, b)], windows[b].period_ns
                if not p.paired or p.arrival_ns is None or period is None:
                    break
                # (gap, a frame + slop, and at least the callbacks' jitter on a busy host)
                gaps.append((p.arrival_ns, max(period + self.slop_ns, LAG_FLOOR_NS)))
            else:
                if len(gaps) >= 2 and all(abs(gap) > bound for gap, bound in gaps):
                    lagging[a] = float(np.median([gap for gap, _ in gaps])) * 1e-9
        return lagging

    def offset_ns(self, a: int, b: int) -> int | None:
        """The offset of ``a``'s clock from ``b``'s (see the module docstring); None without
        ``min_stamps`` stamps of both."""
        if len(self._recent[a]) < self.min_stamps or len(self._recent[b]) < self.min_stamps:
            return None
        p = self._pairing(self._arrays(a), self._arrays(b))
        return p.lead_ns if p.lead_ns is not None else p.distance_ns

    def verdicts(self, candidates: Sequence[int], off_now: Collection[int] = ()) -> dict[int, float | None]:
        """:attr:`Assessment.verdicts` of :meth:`assess`."""
        return self.assess(candidates, off_now).verdicts

    def off_cameras(self, candidates: Sequence[int]) -> dict[int, float]:
        """The judged cameras that are off the others' clock, with their offsets."""
        return {c: off for c, off in self.verdicts(candidates).items() if off is not None}

    def disagreeing_pairs(self, cameras: Sequence[int]) -> list[tuple[int, int, float]]:
        """:attr:`Assessment.disagreeing` of :meth:`assess`."""
        return self.assess(cameras).disagreeing
