"""Depth evaluation metrics (DESIGN.md section 5). numpy only.

Errors are measured in the index domain of the standard discretisation:
``num_bins`` (192) hypotheses evenly spaced in inverse depth from 0
(max depth infinite) to ``1 / min_depth``, so

    index = invdepth / step,  step = (1 / min_depth) / (num_bins - 1)

(the same mapping as ``InvDepthHypotheses(192, min_depth)``). Over the valid
pixels (finite GT depth, not a hole, inside the evaluated band):

* ``bad1`` / ``bad3`` / ``bad5``: % of pixels with |index error| > 1 / 3 / 5,
* ``mae`` / ``rmse``: mean absolute / root mean square index error,
* ``absrel``: mean |d_pred - d_gt| / d_gt in metres (both depths clipped to
  ``max_eval_depth`` so that a prediction of inverse depth 0 stays finite, and
  matches ground truth beyond that depth),
* ``delta125``: % of pixels with max(d_pred/d_gt, d_gt/d_pred) < 1.25,

and over the sky pixels (GT inverse depth 0, not a hole):

* ``sky_phantom``: % predicted nearer than ``phantom_depth`` (20 m).

``n_valid`` and ``n_sky`` give the pixel counts. A metric without pixels is NaN.

**The published protocol** (``pub_*``, :data:`PUBLISHED_METRIC_NAMES`): the
evaluation code released with OmniMVS and RomniStereo, which produced the
published tables DESIGN.md quotes, measures the error in **percent of the
index range**, ``|index error| / num_bins * 100`` (one unit = 1.92 bins),
applies the > 1 / 3 / 5 thresholds to that, keeps only GT with index
<= ``num_bins``, and averages each metric **over frames** (every frame's MAE
and RMSE first, then their mean). So ``pub_mae`` is about 0.52 x ``mae``,
and ``pub_bad3`` counts errors above 5.76 bins. Compare with published
numbers only in these units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = [
    "METRIC_NAMES",
    "MetricAccumulator",
    "PUBLISHED_METRIC_NAMES",
    "clipped_depth",
    "depth_metrics",
    "format_table",
    "invdepth_to_index",
    "nearer_than_sweep",
]

NUM_BINS = 192
PHANTOM_DEPTH = 20.0  # metres
MAX_EVAL_DEPTH = 1000.0  # metres; predicted depth is clipped to this for AbsRel / delta
METRIC_NAMES: tuple[str, ...] = (
    "bad1",
    "bad3",
    "bad5",
    "mae",
    "rmse",
    "absrel",
    "delta125",
    "sky_phantom",
)
PUBLISHED_METRIC_NAMES: tuple[str, ...] = ("pub_bad1", "pub_bad3", "pub_bad5", "pub_mae", "pub_rmse")


def nearer_than_sweep(gt_invdepth: Any, valid: Any, min_depth: float) -> bool:
    """Whether any valid ground-truth pixel is nearer than ``min_depth``: outside the sweep, its
    index lies beyond the last bin and its error is unbounded."""
    return bool(np.any(np.asarray(valid, bool) & (np.asarray(gt_invdepth) > (1.0 + 1e-4) / min_depth)))


def invdepth_to_index(invdepth: np.ndarray, min_depth: float, num_bins: int = NUM_BINS) -> np.ndarray:
    """Inverse depth (1/m) -> continuous index of the ``num_bins`` discretisation."""
    if not min_depth > 0:
        raise ValueError(f"min_depth must be > 0, got {min_depth}")
    if num_bins < 2:
        raise ValueError(f"num_bins must be >= 2, got {num_bins}")
    step = (1.0 / min_depth) / (num_bins - 1)
    return np.asarray(invdepth, dtype=np.float64) / step


def clipped_depth(invdepth: np.ndarray, max_eval_depth: float = MAX_EVAL_DEPTH) -> np.ndarray:
    """Depth in metres for AbsRel / delta: inverse depth 0 (infinity) becomes ``max_eval_depth``."""
    return 1.0 / np.maximum(np.asarray(invdepth, dtype=np.float64), 1.0 / max_eval_depth)


def erp_window_extremes(index: np.ndarray, known: np.ndarray, size: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Min and max of ``index`` over each pixel's ``size`` x ``size`` ERP window.

    The window wraps in longitude (the ERP seam) and is cut at the poles; pixels
    where ``known`` is False are left out of every window (+inf / -inf where none is known).
    """
    index = np.asarray(index, dtype=np.float64)
    known = np.asarray(known, dtype=bool)
    if index.ndim != 2 or index.shape != known.shape:
        raise ValueError(f"index and known must be equal 2D shapes, got {index.shape} and {known.shape}")
    if size < 1 or size % 2 == 0:
        raise ValueError(f"size must be odd and >= 1, got {size}")
    # max and min over a rectangle are separable: the window's columns first, then its rows
    hi = _window_reduce(np.where(known, index, -np.inf), size // 2, np.maximum, -np.inf)
    lo = _window_reduce(np.where(known, index, np.inf), size // 2, np.minimum, np.inf)
    return lo, hi


def _window_reduce(values: np.ndarray, r: int, reduce: np.ufunc, fill: float) -> np.ndarray:
    """``reduce`` over each pixel's (2r + 1)^2 window: wrapped in longitude, ``fill`` past the poles."""
    h, w = values.shape
    across = values[:, np.arange(-r, w + r) % w]  # (h, w + 2r), the seam's columns on both sides
    out = across[:, :w].copy()
    for k in range(1, 2 * r + 1):
        reduce(out, across[:, k : k + w], out=out)
    down = np.full((h + 2 * r, w), fill)
    down[r : r + h] = out
    out = down[:h].copy()
    for k in range(1, 2 * r + 1):
        reduce(out, down[k : k + h], out=out)
    return out


def erp_window_range(index: np.ndarray, known: np.ndarray, size: int = 3) -> np.ndarray:
    """Max minus min of ``index`` over each pixel's ``size`` x ``size`` ERP window
    (:func:`erp_window_extremes`; 0 where no pixel of the window is known)."""
    lo, hi = erp_window_extremes(index, known, size)
    return np.where(np.isfinite(hi), hi - lo, 0.0)


def _as_array(x: Any, name: str, dtype: Any) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor, without importing torch
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: cannot convert {type(x).__name__} to an array") from exc


@dataclass
class _Sums:
    """Pixel counts and sums from which every metric is computed."""

    n_valid: int = 0
    bad1: int = 0
    bad3: int = 0
    bad5: int = 0
    abs_err: float = 0.0
    sq_err: float = 0.0
    absrel: float = 0.0
    delta125: int = 0
    n_sky: int = 0
    sky_phantom: int = 0
    # the published protocol: sums over frames of each frame's metric (percent-of-range units)
    pub_frames: int = 0
    pub_bad1: float = 0.0
    pub_bad3: float = 0.0
    pub_bad5: float = 0.0
    pub_mae: float = 0.0
    pub_rmse: float = 0.0

    def __iadd__(self, other: "_Sums") -> "_Sums":
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))
        return self

    def result(self) -> dict[str, float]:
        n, ns = self.n_valid, self.n_sky

        def ratio(count: float, total: int, scale: float = 1.0) -> float:
            return scale * count / total if total else math.nan

        return {
            "bad1": ratio(self.bad1, n, 100.0),
            "bad3": ratio(self.bad3, n, 100.0),
            "bad5": ratio(self.bad5, n, 100.0),
            "mae": ratio(self.abs_err, n),
            "rmse": math.sqrt(self.sq_err / n) if n else math.nan,
            "absrel": ratio(self.absrel, n),
            "delta125": ratio(self.delta125, n, 100.0),
            "sky_phantom": ratio(self.sky_phantom, ns, 100.0),
            **{name: ratio(getattr(self, name), self.pub_frames) for name in PUBLISHED_METRIC_NAMES},
            "n_valid": float(n),
            "n_sky": float(ns),
        }


def _sums(
    pred_invdepth: Any,
    gt_invdepth: Any,
    valid: Any,
    sky: Any | None,
    min_depth: float,
    num_bins: int,
    phantom_depth: float,
    max_eval_depth: float,
) -> _Sums:
    pred = _as_array(pred_invdepth, "pred_invdepth", np.float64)
    gt = _as_array(gt_invdepth, "gt_invdepth", np.float64)
    valid_mask = _as_array(valid, "valid", bool)
    if pred.ndim not in (2, 3):
        raise ValueError(f"pred_invdepth must be (h, w) or (B, h, w), got shape {pred.shape}")
    for name, arr in (("gt_invdepth", gt), ("valid", valid_mask)):
        if arr.shape != pred.shape:
            raise ValueError(f"{name} shape {arr.shape} != pred_invdepth shape {pred.shape}")
    if not (phantom_depth > 0 and max_eval_depth > 0):
        raise ValueError(f"phantom_depth and max_eval_depth must be > 0, got {phantom_depth}, {max_eval_depth}")

    # A pixel without a positive finite GT has no depth to compare with.
    mask = valid_mask & np.isfinite(gt) & (gt > 0)
    sums = _Sums()
    p, g = pred[mask], gt[mask]
    if not np.all(np.isfinite(p)):
        raise ValueError("pred_invdepth has non-finite values at valid pixels")
    err = np.abs(invdepth_to_index(p, min_depth, num_bins) - invdepth_to_index(g, min_depth, num_bins))
    sums.n_valid = int(p.size)
    sums.bad1 = int(np.count_nonzero(err > 1.0))
    sums.bad3 = int(np.count_nonzero(err > 3.0))
    sums.bad5 = int(np.count_nonzero(err > 5.0))
    sums.abs_err = float(err.sum())
    sums.sq_err = float(np.square(err).sum())
    _add_published(sums, pred, gt, mask, min_depth, num_bins)
    pred_depth = clipped_depth(p, max_eval_depth)
    gt_depth = clipped_depth(g, max_eval_depth)  # the same cap: GT beyond it (finite, not sky) is matchable
    sums.absrel = float((np.abs(pred_depth - gt_depth) / gt_depth).sum())
    sums.delta125 = int(np.count_nonzero(np.maximum(pred_depth / gt_depth, gt_depth / pred_depth) < 1.25))

    if sky is not None:
        sky_mask = _as_array(sky, "sky", bool)
        if sky_mask.shape != pred.shape:
            raise ValueError(f"sky shape {sky_mask.shape} != pred_invdepth shape {pred.shape}")
        ps = pred[sky_mask]
        sums.n_sky = int(ps.size)
        # Non-finite predictions on sky are counted as phantom obstacles (conservative).
        sums.sky_phantom = int(np.count_nonzero(~np.isfinite(ps) | (ps > 1.0 / phantom_depth)))
    return sums


def _add_published(sums: _Sums, pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, min_depth: float,
                   num_bins: int) -> None:
    """Each frame's metrics in the published protocol (module docstring), added to ``sums``."""
    frames = zip(pred, gt, mask) if pred.ndim == 3 else [(pred, gt, mask)]
    for pred_f, gt_f, mask_f in frames:
        gt_index = invdepth_to_index(gt_f, min_depth, num_bins)
        keep = mask_f & (gt_index <= num_bins)
        if not keep.any():
            continue  # a frame without valid pixels has no metrics to average
        err_pct = np.abs(invdepth_to_index(pred_f[keep], min_depth, num_bins) - gt_index[keep]) / num_bins * 100.0
        sums.pub_frames += 1
        sums.pub_bad1 += 100.0 * float(np.mean(err_pct > 1.0))
        sums.pub_bad3 += 100.0 * float(np.mean(err_pct > 3.0))
        sums.pub_bad5 += 100.0 * float(np.mean(err_pct > 5.0))
        sums.pub_mae += float(np.mean(err_pct))
        sums.pub_rmse += math.sqrt(float(np.mean(np.square(err_pct))))


def depth_metrics(
    pred_invdepth: Any,
    gt_invdepth: Any,
    valid: Any,
    sky: Any | None = None,
    min_depth: float = 0.5,
    *,
    num_bins: int = NUM_BINS,
    phantom_depth: float = PHANTOM_DEPTH,
    max_eval_depth: float = MAX_EVAL_DEPTH,
) -> dict[str, float]:
    """Metrics of one map ``(h, w)`` or a batch ``(B, h, w)`` (pixels pooled), inverse depth in 1/m.

    ``valid`` is the bool evaluation mask (e.g. ``OmniMVSSample.valid_gt``),
    ``sky`` the bool sky mask (``sky_gt``); without it ``sky_phantom`` is NaN.
    Returns the keys of :data:`METRIC_NAMES` and :data:`PUBLISHED_METRIC_NAMES` (those a mean
    over the batch's maps) plus ``n_valid`` and ``n_sky``.
    """
    return _sums(pred_invdepth, gt_invdepth, valid, sky, min_depth, num_bins, phantom_depth, max_eval_depth).result()


class MetricAccumulator:
    """Aggregates metrics over a dataset, pixel-weighted.

    Every metric of :data:`METRIC_NAMES` is computed from the pooled pixels of
    all updates (sums of counts and errors, RMSE = sqrt(total squared error /
    total pixels)), not as a mean of per-frame metrics: a frame with few valid
    pixels weighs accordingly, and the result equals :func:`depth_metrics` on
    all frames stacked into one batch. The ``pub_*`` metrics are the published
    protocol's mean over frames (module docstring).
    """

    def __init__(
        self,
        min_depth: float = 0.5,
        *,
        num_bins: int = NUM_BINS,
        phantom_depth: float = PHANTOM_DEPTH,
        max_eval_depth: float = MAX_EVAL_DEPTH,
    ) -> None:
        self.min_depth = min_depth
        self.num_bins = num_bins
        self.phantom_depth = phantom_depth
        self.max_eval_depth = max_eval_depth
        self.num_frames = 0
        self._sums = _Sums()

    def update(self, pred_invdepth: Any, gt_invdepth: Any, valid: Any, sky: Any | None = None) -> None:
        """Add one map ``(h, w)`` or batch ``(B, h, w)``."""
        self._sums += _sums(
            pred_invdepth,
            gt_invdepth,
            valid,
            sky,
            self.min_depth,
            self.num_bins,
            self.phantom_depth,
            self.max_eval_depth,
        )
        shape = np.shape(pred_invdepth)
        self.num_frames += shape[0] if len(shape) == 3 else 1

    def result(self) -> dict[str, float]:
        """Metrics over everything added so far (plus ``n_valid``, ``n_sky``, ``n_frames``)."""
        return {**self._sums.result(), "n_frames": float(self.num_frames)}


def format_table(
    rows: Mapping[str, Mapping[str, float]],
    columns: Sequence[str] = METRIC_NAMES,
    digits: int = 2,
) -> str:
    """Markdown table, one row per dataset (``rows``: name -> metrics dict); missing/NaN -> ``-``."""
    labels = {
        "bad1": ">1 (%)",
        "bad3": ">3 (%)",
        "bad5": ">5 (%)",
        "mae": "MAE",
        "rmse": "RMSE",
        "absrel": "AbsRel",
        "delta125": "δ<1.25 (%)",
        "sky_phantom": "sky phantom (%)",
        "pub_bad1": ">1 % of range (%)",
        "pub_bad3": ">3 % of range (%)",
        "pub_bad5": ">5 % of range (%)",
        "pub_mae": "MAE (% of range)",
        "pub_rmse": "RMSE (% of range)",
        "n_valid": "valid px",
        "n_sky": "sky px",
        "n_frames": "frames",
        "kept_pct": "kept (%)",
    }

    def cell(value: float | None) -> str:
        if value is None or not math.isfinite(float(value)):
            return "-"
        return f"{float(value):.{digits}f}"

    lines = [
        "| dataset | " + " | ".join(labels.get(c, c) for c in columns) + " |",
        "|---|" + "---|" * len(columns),
    ]
    for name, metrics in rows.items():
        lines.append(f"| {name} | " + " | ".join(cell(metrics.get(c)) for c in columns) + " |")
    return "\n".join(lines)


def json_numbers(metrics: dict[str, float]) -> dict[str, float | None]:
    """Metrics for JSON: NaN (nothing evaluated, e.g. the sky phantoms of a set without sky) as
    null, since strict JSON has no NaN."""
    return {k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in metrics.items()}
