"""View-independent shading: textured Lambertian surfaces under one directional light, plus sky.

Radiance depends only on the hit point (texture, normal, light), never on the
viewing camera, apart from the texture's prefilter level, which follows the
pixel footprint so that distant or grazing surfaces do not alias.
"""

from __future__ import annotations

import numpy as np

from .primitives import Scene
from .raycast import Hits
from .textures import TextureBank

SKY_TILE = 0.5  # sky texture tiles per unit of the cube-face coordinate


def material_table(scene: Scene) -> dict[str, np.ndarray]:
    """Per-primitive material arrays, indexed by primitive id."""
    mats = [p.material for p in scene.primitives]
    return {
        "texture": np.array([m.texture for m in mats], np.int64),
        "tile": np.array([m.tile_m for m in mats], np.float32),
        "brightness": np.array([m.brightness for m in mats], np.float32),
        "contrast": np.array([m.contrast for m in mats], np.float32),
        "offset": np.array([m.offset for m in mats], np.float32).reshape(-1, 2),
    }


def shade(scene: Scene, bank: TextureBank, dirs: np.ndarray, hits: Hits, pixel_angle: np.ndarray) -> np.ndarray:
    """Linear radiance (N, C) of unit rays ``dirs`` (N, 3) with closest ``hits``.

    ``pixel_angle`` (N,) is the angular footprint of each ray in radians.
    """
    n = len(dirs)
    out = np.zeros((n, bank.channels), np.float32)
    hit = np.flatnonzero(hits.prim >= 0)
    if len(hit):
        out[hit] = _shade_surfaces(scene, bank, dirs[hit], hits, hit, pixel_angle[hit])
    if scene.sky:
        miss = np.flatnonzero(hits.prim < 0)
        if len(miss):
            out[miss] = sky_radiance(scene, bank, dirs[miss], pixel_angle[miss])
    return out


def _shade_surfaces(
    scene: Scene, bank: TextureBank, dirs: np.ndarray, hits: Hits, idx: np.ndarray, pixel_angle: np.ndarray
) -> np.ndarray:
    mat = material_table(scene)
    prim = hits.prim[idx]
    t = hits.t[idx]
    normal = hits.normal[idx]
    tile = mat["tile"][prim]
    uv = hits.uv[idx] / tile[:, None] + mat["offset"][prim]
    cos_view = np.abs((normal * dirs).sum(1))
    footprint = pixel_angle * t / np.sqrt(np.maximum(cos_view, 0.05))  # metres per pixel
    lod = np.log2(np.maximum(footprint / tile * bank.size, 1e-6))
    tex = bank.sample(mat["texture"][prim], uv[:, 0], uv[:, 1], lod)
    albedo = mat["brightness"][prim, None] + mat["contrast"][prim, None] * (tex - 0.5)
    albedo = np.clip(albedo, 0.02, 1.0)
    lambert = normal @ scene.light_dir.astype(np.float32)
    lambert = np.where(hits.two_sided[idx], np.abs(lambert), np.maximum(lambert, 0.0))
    light = scene.ambient + (1.0 - scene.ambient) * lambert
    return albedo * light[:, None]


def sky_radiance(scene: Scene, bank: TextureBank, dirs: np.ndarray, pixel_angle: np.ndarray) -> np.ndarray:
    """Sky colour as a function of direction only (it is infinitely far away), (N, C)."""
    up = -dirs[:, 1]  # rig y points down
    axis = np.abs(dirs).argmax(1)
    other = np.array([[1, 2], [2, 0], [0, 1]])[axis]
    major = np.take_along_axis(np.abs(dirs), axis[:, None], 1)
    uv = np.take_along_axis(dirs, other, 1) / major * SKY_TILE
    lod = np.log2(np.maximum(pixel_angle * SKY_TILE * bank.size, 1e-6))
    clouds = bank.sample(np.full(len(dirs), scene.sky_texture), uv[:, 0], uv[:, 1], lod)
    weight = np.clip(up * 2.0, 0.0, 1.0)[:, None] * 0.45  # clouds fade out towards the horizon
    base = scene.sky_brightness * (1.0 - 0.25 * np.clip(up, 0.0, 1.0))[:, None]
    return (base * (1 - weight) + clouds * weight).astype(np.float32)
