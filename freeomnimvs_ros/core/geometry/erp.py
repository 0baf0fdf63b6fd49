"""Equirectangular (ERP) grid, inverse-depth hypotheses and the REP 103 output axes."""

from __future__ import annotations

import math

import numpy as np

from ..config import ErpConfig
from ._backend import Array, is_torch, ops


def erp_lonlat(erp: ErpConfig) -> tuple[np.ndarray, np.ndarray]:
    """Longitude ``theta`` and latitude ``phi`` (radians) of every ERP pixel centre, each (h, w)."""
    h, w = erp.height, erp.width
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    theta = (xs - w / 2) / (w / 2) * math.pi + math.pi / 2
    phi = (ys - (h - 1) / 2) / ((h - 1) / 2) * math.radians(erp.phi_max_deg)
    return theta, phi


def lonlat_to_ray(theta: Array, phi: Array) -> Array:
    """(theta, phi) -> unit ray in the rig frame (x right, y down, z forward)."""
    xp = ops(theta)
    return xp.stack([-xp.cos(phi) * xp.cos(theta), xp.sin(phi), xp.cos(phi) * xp.sin(theta)], -1)


def erp_rays(erp: ErpConfig) -> np.ndarray:
    """Unit rays (h, w, 3) in the rig frame for every ERP pixel (DESIGN.md section 2)."""
    theta, phi = erp_lonlat(erp)
    return lonlat_to_ray(theta, phi)


def erp_pixel_of_ray(rays: np.ndarray, erp: ErpConfig) -> np.ndarray:
    """Continuous ERP pixel (x, y) of rig-frame rays (..., 3); inverse of :func:`erp_rays`."""
    rays = np.asarray(rays, dtype=np.float64)
    norm = np.linalg.norm(rays, axis=-1)
    x, y, z = rays[..., 0], rays[..., 1], rays[..., 2]
    phi = np.arcsin(np.clip(y / np.where(norm > 0, norm, 1), -1, 1))
    theta = np.arctan2(z, -x)  # in (-pi, pi]
    w, h = erp.width, erp.height
    col = ((theta - math.pi / 2) / math.pi) * (w / 2) + w / 2
    col = np.mod(col, w)
    row = phi / math.radians(erp.phi_max_deg) * ((h - 1) / 2) + (h - 1) / 2
    return np.stack([col, row], -1)


def rig_to_ros(points: Array) -> Array:
    """Rig frame (x right, y down, z forward) -> REP 103 (x forward, y left, z up)."""
    xp = ops(points)
    return xp.stack([points[..., 2], -points[..., 0], -points[..., 1]], -1)


class InvDepthHypotheses:
    """``num`` values evenly spaced in inverse depth from 1/max_depth to 1/min_depth.

    Index ``i`` in [0, num-1] <-> inverse depth ``min_invdepth + i * step``.
    """

    def __init__(self, num: int, min_depth: float, max_depth: float = math.inf) -> None:
        if num < 2:
            raise ValueError(f"need at least 2 hypotheses, got {num}")
        if not (min_depth > 0 and max_depth > min_depth):
            raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
        self.num = int(num)
        self.min_depth = float(min_depth)
        self.max_depth = float(max_depth)
        self.min_invdepth = 0.0 if math.isinf(max_depth) else 1.0 / max_depth
        self.max_invdepth = 1.0 / min_depth
        self.step = (self.max_invdepth - self.min_invdepth) / (self.num - 1)

    def invdepths(self) -> np.ndarray:
        return self.min_invdepth + np.arange(self.num, dtype=np.float64) * self.step

    def index_to_invdepth(self, index: Array) -> Array:
        return index * self.step + self.min_invdepth

    def invdepth_to_index(self, invdepth: Array) -> Array:
        return (invdepth - self.min_invdepth) / self.step

    def depth_to_index(self, depth: Array) -> Array:
        """Depth in metres -> index; +inf depth -> the index of inverse depth 0."""
        return self.invdepth_to_index(1.0 / depth)

    def index_to_depth(self, index: Array) -> Array:
        """Index -> depth in metres; +inf where the inverse depth is <= 0."""
        inv = self.index_to_invdepth(index)
        if is_torch(inv):
            import torch

            return torch.where(inv > 0, 1.0 / inv.clamp_min(1e-30), torch.full_like(inv, math.inf))
        inv = np.asarray(inv, dtype=np.float64)
        with np.errstate(divide="ignore"):
            return np.where(inv > 0, 1.0 / np.where(inv > 0, inv, 1.0), np.inf)

    def __repr__(self) -> str:
        return f"InvDepthHypotheses(num={self.num}, min_depth={self.min_depth}, max_depth={self.max_depth})"
