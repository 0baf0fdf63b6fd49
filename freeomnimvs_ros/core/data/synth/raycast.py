"""Vectorised closest-hit ray casting of a :class:`Scene` for rays sharing one origin.

All rays of one camera (or of the ERP ground truth) start at the same point,
so each bounded primitive is culled with one dot product per ray (its bounding
cone seen from the origin) before the exact intersection runs on the survivors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .primitives import Kind, Primitive, Scene

T_MIN = 1e-4  # metres: ignore hits at the origin itself


@dataclass
class Hits:
    """Closest hits of N rays. ``prim`` is -1 (and ``t`` inf) where nothing was hit."""

    t: np.ndarray  # (N,) float32 distance along the unit ray
    prim: np.ndarray  # (N,) int32 primitive index
    normal: np.ndarray  # (N, 3) float32 world-frame shading normal (facing the side that is lit)
    uv: np.ndarray  # (N, 2) float32 surface coordinates in metres
    two_sided: np.ndarray  # (N,) bool


def _interval_t(t_near: np.ndarray, t_far: np.ndarray) -> np.ndarray:
    """Entry distance of [t_near, t_far] (the exit where the origin is inside), inf if missed."""
    t = np.where(t_near > T_MIN, t_near, t_far)
    return np.where((t_far >= t_near) & (t > T_MIN), t, np.inf)


def _slab(o: np.ndarray, d: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry/exit distances of the box |x_i| <= half_i; o (3,), d (n, 3) (any number of axes)."""
    lo = hi = None
    for k in range(d.shape[1]):
        dk = d[:, k]
        inv = 1.0 / np.where(dk == 0, np.float32(1e-30), dk)  # parallel: +-huge, sign-correct
        t1 = (-half[k] - o[k]) * inv
        t2 = (half[k] - o[k]) * inv
        near, far = np.minimum(t1, t2), np.maximum(t1, t2)
        lo = near if lo is None else np.maximum(lo, near)
        hi = far if hi is None else np.minimum(hi, far)
    return lo, hi


def _quadric(a: np.ndarray, b: np.ndarray, c: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interval where a t^2 + 2 b t + c <= 0 (a >= 0) as (near, far); (inf, -inf) where empty.

    a = 0 (a ray parallel to a cylinder's axis): everything if c <= 0, else nothing.
    """
    disc = b * b - a * c
    ok = (disc >= 0) & (a > 0)
    sq = np.sqrt(np.where(ok, disc, 0.0))
    a_safe = np.where(a > 0, a, 1.0)
    near = np.where(ok, (-b - sq) / a_safe, np.inf)
    far = np.where(ok, (-b + sq) / a_safe, -np.inf)
    parallel = (a <= 0) & (np.asarray(c) <= 0)
    near = np.where(parallel, -np.inf, near)
    far = np.where(parallel, np.inf, far)
    return near, far


def intersect_local(prim: Primitive, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Distance to ``prim`` for local-frame rays o (3,), d (n, 3); inf where missed."""
    s = prim.size
    if prim.kind == Kind.SPHERE:
        near, far = _quadric(np.ones(len(d), d.dtype), d @ o, float(o @ o - s[0] ** 2))
    elif prim.kind == Kind.BOX:
        near, far = _slab(o, d, s.astype(d.dtype))
    elif prim.kind == Kind.CYLINDER:
        dxy = d[:, :2]
        c_near, c_far = _quadric((dxy * dxy).sum(1), dxy @ o[:2], float(o[:2] @ o[:2] - s[0] ** 2))
        a_near, a_far = _slab(o[2:], d[:, 2:], np.array([s[1]], d.dtype))
        near, far = np.maximum(c_near, a_near), np.minimum(c_far, a_far)
    else:  # RECT, PLANE: z = 0
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[2] / d[:, 2]
        t = np.where(np.isfinite(t) & (t > T_MIN), t, np.inf)
        if prim.kind == Kind.RECT:
            p = o[:2] + t[:, None] * d[:, :2]
            t = np.where((np.abs(p) <= s[:2]).all(1), t, np.inf)
        return t
    if prim.inside:
        return np.where((far >= near) & (far > T_MIN), far, np.inf)
    return _interval_t(near, far)


def surface_local(prim: Primitive, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outward normal (n, 3) and surface coordinates in metres (n, 2) at local points p (n, 3)."""
    s = prim.size.astype(p.dtype)
    n = np.zeros_like(p)
    if prim.kind in (Kind.RECT, Kind.PLANE):
        n[:, 2] = 1.0
        return n, p[:, :2]
    if prim.kind == Kind.SPHERE:
        n = p / s[0]
        axis = np.abs(n).argmax(1)
    elif prim.kind == Kind.BOX:
        axis = (np.abs(p) / s).argmax(1)
        rows = np.arange(len(p))
        n[rows, axis] = np.sign(p[rows, axis])
    else:  # CYLINDER: side or cap, whichever surface the point lies closer to
        radial = np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2)
        cap = np.abs(np.abs(p[:, 2]) - s[1]) < np.abs(radial - s[0])
        n[:, :2] = np.where(cap[:, None], 0.0, p[:, :2] / np.maximum(radial, 1e-9)[:, None])
        n[:, 2] = np.where(cap, np.sign(p[:, 2]), 0.0)
        side_uv = np.stack([s[0] * np.arctan2(p[:, 1], p[:, 0]), p[:, 2]], 1)
        return n, np.where(cap[:, None], p[:, :2], side_uv)
    # dominant-axis (cube) projection: the two coordinates across the face normal
    other = np.array([[1, 2], [2, 0], [0, 1]])[axis]
    uv = np.take_along_axis(p, other, axis=1)
    return n, uv


def _cull(prim: Primitive, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray | None:
    """Indices of rays that may hit a bounded primitive (None: test every ray)."""
    if not prim.bounded:
        return None
    to_c = prim.center - origin
    dist = float(np.linalg.norm(to_c))
    r = prim.bounding_radius * 1.001 + 1e-6
    if dist <= r:
        return None
    cos_max = np.sqrt(1.0 - (r / dist) ** 2)
    return np.flatnonzero(dirs @ (to_c / dist).astype(dirs.dtype) >= cos_max)


def cast(scene: Scene, origin: np.ndarray, dirs: np.ndarray) -> Hits:
    """Closest hits of unit rays ``dirs`` (N, 3) from ``origin`` (3,), world frame."""
    dirs = np.ascontiguousarray(dirs, dtype=np.float32)
    origin = np.asarray(origin, dtype=np.float64)
    n = len(dirs)
    t_best = np.full(n, np.inf, np.float32)
    prim_best = np.full(n, -1, np.int32)
    for k, prim in enumerate(scene.primitives):
        idx = _cull(prim, origin, dirs)
        d_world = dirs if idx is None else dirs[idx]
        if len(d_world) == 0:
            continue
        o_local = ((origin - prim.center) @ prim.rotation).astype(np.float32)
        t = intersect_local(prim, o_local, d_world @ prim.rotation.astype(np.float32))
        if idx is None:
            closer = t < t_best
            t_best[closer] = t[closer]
            prim_best[closer] = k
        else:
            closer = t < t_best[idx]
            sel = idx[closer]
            t_best[sel] = t[closer]
            prim_best[sel] = k
    return _surface(scene, origin, dirs, t_best, prim_best)


def _surface(scene: Scene, origin: np.ndarray, dirs: np.ndarray, t: np.ndarray, prim: np.ndarray) -> Hits:
    n = len(dirs)
    normal = np.zeros((n, 3), np.float32)
    uv = np.zeros((n, 2), np.float32)
    two_sided = np.zeros(n, bool)
    order = np.argsort(prim, kind="stable")
    bounds = np.searchsorted(prim[order], np.arange(len(scene.primitives) + 1))
    for k, p in enumerate(scene.primitives):
        idx = order[bounds[k] : bounds[k + 1]]
        if len(idx) == 0:
            continue
        rot = p.rotation.astype(np.float32)
        o_local = ((origin - p.center) @ p.rotation).astype(np.float32)
        pts = o_local + t[idx, None] * (dirs[idx] @ rot)
        n_local, uv_k = surface_local(p, pts)
        n_world = n_local @ rot.T
        if p.inside:
            n_world = -n_world
        if p.kind in (Kind.RECT, Kind.PLANE):  # two-sided: face the viewer
            facing = (n_world * dirs[idx]).sum(1) > 0
            n_world = np.where(facing[:, None], -n_world, n_world)
        normal[idx] = n_world
        uv[idx] = uv_k
        two_sided[idx] = p.kind in (Kind.RECT, Kind.PLANE)
    return Hits(t=t, prim=prim, normal=normal, uv=uv, two_sided=two_sided)
