"""Filters of a published ERP depth map: the pixels a planner should not see. numpy only.

A planner takes every finite depth pixel as an obstacle, so a wrong one costs more than a
missing one. Two filters, both marking the dropped pixels NaN (REP 118: no estimate); with
both on, a pixel goes when either drops it:

* ``min_confidence``: the network's confidence at the pixel's depth is below a threshold;
* ``max_depth_ratio``: the pixel's 3x3 ERP window straddles a depth discontinuity. The network
  mixes the two sides of an edge where it upsamples, so the pixels there are often wrong: in
  mid-air between an object and what is behind it (flying pixels), or one side given the other's
  depth. The window's ratio is the largest over the smallest ``1 / d + 1 / far`` in it, with
  ``far`` = :data:`FAR_DEPTH_FACTOR` x the rig's min depth (one step of the 192-bin index
  domain; 315 m for the Sunny rig): a depth d reads as ``d far / (d + far)``, so for near and
  mid-range pixels the ratio is that of the farthest to the nearest depth, and far ones saturate
  towards ``far`` (sky reads as ``far``), so distant background does not read as edges of
  itself. It drops a band of about one pixel on each side of every edge, and with it anything
  thinner than the window (3 pixels).

``benchmarks/check_output_filters.py`` measures what each one keeps and removes.
"""

from __future__ import annotations

import numpy as np

from .config import valid_max_depth_ratio, valid_min_confidence
from .metrics import NUM_BINS, erp_window_range

FAR_DEPTH_FACTOR = NUM_BINS - 1  # far = 191 x min depth: depths beyond it saturate in the ratio


def ratio_levels(invdepth: np.ndarray, min_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """log(invdepth + 1 / far), far = :data:`FAR_DEPTH_FACTOR` x ``min_depth``, and the known
    (finite) pixels: the domain :func:`window_depth_ratio` compares depths in.
    (h, w) -> two (h, w) maps."""
    if not min_depth > 0:
        raise ValueError(f"min_depth must be > 0, got {min_depth}")
    invdepth = np.asarray(invdepth, dtype=np.float64)
    known = np.isfinite(invdepth)
    floor = 1.0 / (FAR_DEPTH_FACTOR * min_depth)  # 1 / far
    return np.log(np.where(known, np.maximum(invdepth, 0.0), 0.0) + floor), known


def window_depth_ratio(invdepth: np.ndarray, min_depth: float) -> np.ndarray:
    """Per pixel, the depth ratio across its 3x3 ERP window (wrapping in longitude, cut at the
    poles): max / min of ``invdepth + 1 / far`` over it, >= 1. Non-finite pixels (no estimate)
    are left out of every window (1 where the whole window is unknown).
    invdepth (h, w) in 1/m -> (h, w) float32."""
    level, known = ratio_levels(invdepth, min_depth)
    return np.exp(erp_window_range(level, known)).astype(np.float32)


def filter_depth(
    depth: np.ndarray, invdepth: np.ndarray, confidence: np.ndarray, min_depth: float,
    min_confidence: float = 0.0, max_depth_ratio: float = 0.0,
) -> np.ndarray:
    """``depth`` (h, w) with NaN where ``confidence`` < ``min_confidence``, where the window ratio of
    :func:`window_depth_ratio` > ``max_depth_ratio``, and where ``invdepth`` is not finite; 0
    turns a filter off. The ratio is measured on the network's whole map, so the pixels the
    confidence drops still show their edges to their neighbours: the two filters add up. Returns
    ``depth`` itself when nothing is dropped, else a new array."""
    if not valid_min_confidence(min_confidence):
        raise ValueError(f"min_confidence must be in [0, 1], got {min_confidence}")
    if not valid_max_depth_ratio(max_depth_ratio):
        raise ValueError(f"max_depth_ratio must be 0 (off) or a finite ratio > 1, got {max_depth_ratio}")
    if not depth.shape == np.shape(invdepth) == np.shape(confidence):
        raise ValueError(f"depth {depth.shape}, invdepth {np.shape(invdepth)} and confidence "
                         f"{np.shape(confidence)} must have one shape")
    drop = ~np.isfinite(invdepth)  # no estimate in, none out
    if min_confidence > 0:
        drop |= confidence < min_confidence
    if max_depth_ratio > 0:
        drop |= window_depth_ratio(invdepth, min_depth) > max_depth_ratio
    return np.where(drop, np.float32(np.nan), depth).astype(depth.dtype, copy=False) if drop.any() else depth
