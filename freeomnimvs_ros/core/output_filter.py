"""Filters of a published ERP depth map: the pixels a planner should not see. numpy only.

A planner takes every finite depth pixel as an obstacle, so a wrong one costs more than a
missing one. Two filters, both marking the dropped pixels NaN (REP 118: no estimate):

* ``min_confidence``: the network's confidence at the pixel's depth is below a threshold;
* ``max_depth_jump``: the pixel's 3x3 ERP window straddles a depth discontinuity. The network
  mixes the two sides of an edge where it upsamples, so the pixels there are often wrong: in
  mid-air between an object and what is behind it (flying pixels), or one side given the other's
  depth. The jump is the largest over the smallest ``invdepth + 1 / far_depth`` in the window,
  with ``far_depth`` = 191 x the rig's min depth (one step of the 192-bin index domain): for
  near and mid-range pixels the ratio of the farthest to the nearest depth, and everything
  beyond ``far_depth`` (sky too) counts as that far, so the far background does not read as
  edges of itself. It drops a band of about one pixel on each side of every edge, and with it
  anything thinner than the window (3 pixels).

``benchmarks/check_output_filters.py`` measures what each one keeps and removes.
"""

from __future__ import annotations

import numpy as np

from .metrics import NUM_BINS, erp_window_range


def depth_levels(invdepth: np.ndarray, min_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """log(invdepth + 1 / far_depth), far_depth = 191 x ``min_depth``, and the known (finite)
    pixels: the domain :func:`depth_jump_ratio` compares depths in. (h, w) -> two (h, w) maps."""
    if not min_depth > 0:
        raise ValueError(f"min_depth must be > 0, got {min_depth}")
    invdepth = np.asarray(invdepth, dtype=np.float64)
    known = np.isfinite(invdepth)
    floor = 1.0 / ((NUM_BINS - 1) * min_depth)  # 1 / far_depth
    return np.log(np.where(known, np.maximum(invdepth, 0.0), 0.0) + floor), known


def depth_jump_ratio(invdepth: np.ndarray, min_depth: float) -> np.ndarray:
    """Per pixel, the depth jump across its 3x3 ERP window (wrapping in longitude, cut at the
    poles): max / min of ``invdepth + 1 / far_depth`` over it, >= 1. NaN pixels (no estimate)
    are left out of every window (1 where the whole window is unknown).
    invdepth (h, w) in 1/m -> (h, w) float32."""
    level, known = depth_levels(invdepth, min_depth)
    return np.exp(erp_window_range(level, known)).astype(np.float32)


def filter_depth(
    depth: np.ndarray, invdepth: np.ndarray, confidence: np.ndarray, min_depth: float,
    min_confidence: float = 0.0, max_depth_jump: float = 0.0,
) -> np.ndarray:
    """``depth`` (h, w) with NaN where ``confidence`` < ``min_confidence`` or the depth jump of
    :func:`depth_jump_ratio` > ``max_depth_jump``; 0 turns a filter off. The jump is measured on
    the inverse depth the confidence filter left, so its holes do not count as edges."""
    if not 0.0 <= min_confidence <= 1.0:
        raise ValueError(f"min_confidence must be in [0, 1], got {min_confidence}")
    if max_depth_jump != 0.0 and not max_depth_jump >= 1.0:
        raise ValueError(f"max_depth_jump must be 0 (off) or >= 1, got {max_depth_jump}")
    drop = ~np.isfinite(invdepth)  # no estimate in, none out
    if min_confidence > 0:
        drop |= confidence < min_confidence
    if max_depth_jump > 0:
        drop |= depth_jump_ratio(np.where(drop, np.nan, invdepth), min_depth) > max_depth_jump
    return np.where(drop, np.float32(np.nan), depth).astype(depth.dtype, copy=False) if drop.any() else depth
