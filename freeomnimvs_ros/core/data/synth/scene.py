"""Random scenes around the rig: ``things``, ``indoor``, ``outdoor`` (and ``mixed``).

Every surface keeps at least ``free_radius`` metres from the rig centre (the
rig's minimum depth plus a margin, and beyond every camera centre), so no
object touches a camera and the ground truth never falls below the sweep's
minimum depth. World frame = rig frame (x right, y down, z forward).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from ...config import SynthConfig
from .primitives import Z_TO_Y, Kind, Material, Primitive, Scene, random_rotation, rotation_y

SCENE_KINDS = ("things", "indoor", "outdoor")
ORIGIN = np.zeros(3)


class _Palette:
    """Draws materials from a texture bank: ``num_procedural`` procedural ids first, then photos."""

    def __init__(self, rng: np.random.Generator, num_procedural: int, num_textures: int) -> None:
        self.rng = rng
        self.num_procedural = num_procedural
        self.num_textures = num_textures

    def texture(self, photo_prob: float = 0.4) -> int:
        photos = self.num_textures - self.num_procedural
        if photos > 0 and self.rng.random() < photo_prob:
            return self.num_procedural + int(self.rng.integers(photos))
        return int(self.rng.integers(self.num_procedural))

    def material(self, scale_m: float, photo_prob: float = 0.4, low_contrast_prob: float = 0.1) -> Material:
        rng = self.rng
        contrast = rng.uniform(0.05, 0.2) if rng.random() < low_contrast_prob else rng.uniform(0.5, 1.3)
        return Material(
            texture=self.texture(photo_prob),
            tile_m=float(scale_m * math.exp(rng.uniform(-1.0, 0.7))),
            brightness=float(rng.uniform(0.15, 0.65)),
            contrast=float(contrast),
            offset=(float(rng.random()), float(rng.random())),
        )


def free_radius(min_depth: float, camera_centres: np.ndarray, margin: float) -> float:
    """Radius of the empty ball around the rig centre."""
    cam = float(np.linalg.norm(camera_centres, axis=1).max()) if len(camera_centres) else 0.0
    return max(min_depth, cam + 0.2) + margin


def _direction(rng: np.random.Generator, band_prob: float = 0.7, band_deg: float = 50.0) -> np.ndarray:
    """Random unit vector, with probability ``band_prob`` within +-band of the horizon."""
    while True:
        v = rng.standard_normal(3)
        v /= np.linalg.norm(v)
        if rng.random() > band_prob or abs(v[1]) <= math.sin(math.radians(band_deg)):
            return v


def _push_out(prim: Primitive, direction: np.ndarray, free: float) -> Primitive:
    """Move ``prim`` along ``direction`` until its surface is at least ``free`` from the rig centre."""
    for _ in range(50):
        gap = free - prim.distance_from(ORIGIN)
        inside_solid = prim.kind in (Kind.SPHERE, Kind.BOX, Kind.CYLINDER) and _contains_origin(prim)
        if gap <= 0 and not inside_solid:
            break
        prim.center = prim.center + direction * (max(gap, 0.0) + 0.05 + (prim.bounding_radius if inside_solid else 0))
    return prim


def _contains_origin(prim: Primitive) -> bool:
    p = (ORIGIN - prim.center) @ prim.rotation
    s = prim.size
    if prim.kind == Kind.SPHERE:
        return float(np.linalg.norm(p)) < s[0]
    if prim.kind == Kind.BOX:
        return bool((np.abs(p) < s).all())
    return math.hypot(p[0], p[1]) < s[0] and abs(p[2]) < s[1]


def _light(rng: np.random.Generator, from_above: bool) -> np.ndarray:
    v = rng.standard_normal(3)
    if from_above:
        v[1] = -abs(v[1]) - 0.3
    return v / np.linalg.norm(v)


# ------------------------------------------------------------------ things


def _random_object(rng: np.random.Generator, pal: _Palette, free: float, max_dist: float) -> Primitive:
    surface = 1.0 / rng.uniform(1.0 / max_dist, 1.0 / free)  # uniform in inverse depth
    r = surface * rng.uniform(0.06, 0.45)  # bounding radius ~ angular size
    direction = _direction(rng)
    kind = rng.choice(["sphere", "box", "cylinder", "pole", "rect"], p=[0.2, 0.3, 0.2, 0.12, 0.18])
    rot = random_rotation(rng)
    if kind == "sphere":
        prim = Primitive(Kind.SPHERE, ORIGIN, rot, np.array([r, 0, 0]))
    elif kind == "box":
        w = rng.uniform(0.15, 1.0, 3)
        prim = Primitive(Kind.BOX, ORIGIN, rot, r * w / np.linalg.norm(w))
    elif kind == "cylinder":
        a = rng.uniform(0.25, 1.3)
        prim = Primitive(Kind.CYLINDER, ORIGIN, rot, np.array([r * math.cos(a), r * math.sin(a), 0]))
    elif kind == "pole":
        if rng.random() < 0.6:  # mostly upright
            rot = rotation_y(rng.uniform(0, 2 * np.pi)) @ Z_TO_Y
        radius = rng.uniform(0.02, 0.12) * max(1.0, surface / 5)
        prim = Primitive(Kind.CYLINDER, ORIGIN, rot, np.array([radius, rng.uniform(1.0, 6.0), 0]))
    else:
        w = rng.uniform(0.2, 1.0, 2)
        half = r * w / np.linalg.norm(w)
        prim = Primitive(Kind.RECT, ORIGIN, rot, np.array([half[0], half[1], 0]))
    prim.center = direction * (surface + prim.bounding_radius * rng.uniform(0.3, 1.0))
    prim.material = pal.material(scale_m=max(2 * prim.bounding_radius, 0.3) * rng.uniform(0.3, 1.0))
    return _push_out(prim, direction, free)


def things_scene(rng: np.random.Generator, cfg: SynthConfig, free: float, pal: _Palette) -> Scene:
    """10-40 random objects inside a textured sphere or box enclosure."""
    prims = []
    far = max(cfg.max_distance, free + 3.0)
    if rng.random() < 0.5:
        radius = math.exp(rng.uniform(math.log(max(10.0, free + 4)), math.log(max(60.0, free + 8))))
        offset = _direction(rng, 0.0) * rng.uniform(0, 0.3) * (radius - free)
        prims.append(Primitive(Kind.SPHERE, offset, np.eye(3), np.array([radius, 0, 0]), inside=True))
    else:
        half = np.exp(rng.uniform(math.log(max(6.0, free + 2)), math.log(max(50.0, free + 6)), 3))
        shift_box = rng.uniform(-0.4, 0.4, 3) * (half - free)  # per box axis: each wall stays >= free away
        rot = rotation_y(rng.uniform(0, 2 * np.pi))
        # The shift is along the box's own axes, so it turns with the box (a world-axis shift of a long,
        # yawed box can cross its short half-width and bring a wall to the rig).
        prims.append(Primitive(Kind.BOX, rot @ shift_box, rot, half, inside=True))
    prims[0].material = pal.material(scale_m=rng.uniform(2.0, 10.0), low_contrast_prob=0.05)
    count = int(rng.integers(cfg.min_objects, cfg.max_objects + 1))
    prims += [_random_object(rng, pal, free, far) for _ in range(count)]
    return Scene(prims, _light(rng, from_above=False), ambient=float(rng.uniform(0.25, 0.5)), name="things")


# ------------------------------------------------------------------ indoor


def _slab(lo: np.ndarray, hi: np.ndarray, yaw: np.ndarray, mat: Material) -> Primitive:
    """Axis-aligned box [lo, hi] in the room frame (rotated by ``yaw`` about the rig)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return Primitive(Kind.BOX, yaw @ ((lo + hi) / 2), yaw, (hi - lo) / 2, mat)


def _wall_with_doors(
    axis: int, level: float, span: tuple[float, float], y_range: tuple[float, float],
    doors: list[tuple[float, float, float]], thick: float, yaw: np.ndarray, mat: Material,
) -> list[Primitive]:
    """A wall perpendicular to room axis ``axis`` (0: x, 2: z) at ``level``, with door holes.

    ``doors``: (start, end, top_y) along the wall's span; y grows downwards, the floor is y_range[1].
    """
    along = 2 - axis
    pieces = []
    cuts = sorted(doors)
    cursor = span[0]
    for start, end, top in cuts + [(span[1], span[1], y_range[1])]:
        if start > cursor:
            pieces.append((cursor, start, y_range[0], y_range[1]))
        if end > start:
            pieces.append((start, end, y_range[0], top))  # lintel above the door
        cursor = max(cursor, end)
    out = []
    for a, b, y0, y1 in pieces:
        lo, hi = np.zeros(3), np.zeros(3)
        lo[axis], hi[axis] = level - thick / 2, level + thick / 2
        lo[along], hi[along] = a, b
        lo[1], hi[1] = y0, y1
        out.append(_slab(lo, hi, yaw, mat))
    return out


def indoor_scene(rng: np.random.Generator, cfg: SynthConfig, free: float, pal: _Palette) -> Scene:
    """A room (walls, floor, ceiling, furniture) with doorways into a second room or corridor."""
    yaw = rotation_y(rng.uniform(0, 2 * np.pi))
    thick = 0.2
    # room extent in the room frame, rig at the origin: [x0, x1] x [ceil, floor] x [z0, z1]
    ext = {a: sorted([-rng.uniform(free + 0.2, free + 5.0), rng.uniform(free + 0.2, free + 5.0)]) for a in (0, 2)}
    ceil, floor = -rng.uniform(free + 0.05, free + 1.5), rng.uniform(free + 0.05, free + 0.8)
    wall_mat = pal.material(scale_m=rng.uniform(0.8, 3.0), photo_prob=0.35, low_contrast_prob=0.35)
    floor_mat = pal.material(scale_m=rng.uniform(0.5, 2.5), photo_prob=0.35)
    ceil_mat = pal.material(scale_m=rng.uniform(1.0, 4.0), low_contrast_prob=0.5)
    prims: list[Primitive] = []
    (x0, x1), (z0, z1) = ext[0], ext[2]
    pad = thick
    prims.append(_slab([x0 - pad, floor, z0 - pad], [x1 + pad, floor + thick, z1 + pad], yaw, floor_mat))
    prims.append(_slab([x0 - pad, ceil - thick, z0 - pad], [x1 + pad, ceil, z1 + pad], yaw, ceil_mat))
    walls = [(0, x0, -1), (0, x1, 1), (2, z0, -1), (2, z1, 1)]  # (axis, level, outward sign)
    door_walls = set(rng.choice(4, size=int(rng.integers(1, 3)), replace=False).tolist())
    for w, (axis, level, sign) in enumerate(walls):
        span = tuple(ext[2 - axis])
        span = (span[0] - pad, span[1] + pad)
        doors = []
        if w in door_walls:
            length = ext[2 - axis][1] - ext[2 - axis][0]
            width = min(rng.uniform(1.0, 3.5), length - 0.6)
            start = ext[2 - axis][0] + rng.uniform(0.3, length - width - 0.3)
            top = floor - min(rng.uniform(2.0, 3.0), floor - ceil - 0.3)
            doors.append((start, start + width, top))
            prims.append(_annex(rng, axis, level + sign * thick / 2, sign, (start, start + width), (ceil, floor),
                                top, yaw, pal))
        prims += _wall_with_doors(axis, level + sign * thick / 2, span, (ceil - thick, floor + thick), doors,
                                  thick, yaw, wall_mat)
    prims += _furniture(rng, ext, floor, ceil, free, yaw, pal)
    catch_all = Primitive(Kind.SPHERE, ORIGIN, np.eye(3), np.array([200.0, 0, 0]),
                          pal.material(scale_m=20.0), inside=True)  # nothing may leak to infinity
    prims.append(catch_all)
    return Scene(prims, _light(rng, from_above=True), ambient=float(rng.uniform(0.3, 0.55)), name="indoor")


def _annex(
    rng: np.random.Generator, axis: int, face: float, sign: int, door: tuple[float, float],
    room_y: tuple[float, float], door_top: float, yaw: np.ndarray, pal: _Palette,
) -> Primitive:
    """Second room or corridor behind a doorway: an enclosure box starting at the wall's outer face."""
    along = 2 - axis
    depth = rng.uniform(1.5, 12.0)
    width_extra = rng.uniform(0.3, 4.0, 2)
    lo, hi = np.zeros(3), np.zeros(3)
    lo[axis], hi[axis] = sorted([face, face + sign * depth])
    lo[along], hi[along] = door[0] - width_extra[0], door[1] + width_extra[1]
    ceil, floor = room_y
    lo[1], hi[1] = min(door_top - 0.1, ceil + rng.uniform(-0.5, 0.8)), floor
    prim = _slab(lo, hi, yaw, pal.material(scale_m=rng.uniform(0.8, 3.0), low_contrast_prob=0.15))
    prim.inside = True
    return prim


def _furniture(
    rng: np.random.Generator, ext: dict[int, list[float]], floor: float, ceil: float, free: float,
    yaw: np.ndarray, pal: _Palette,
) -> list[Primitive]:
    """Tables, cabinets, shelves and clutter standing on the floor, kept out of the free ball."""
    out: list[Primitive] = []
    for _ in range(int(rng.integers(3, 10))):
        kind = rng.choice(["table", "cabinet", "shelf", "clutter"], p=[0.3, 0.3, 0.2, 0.2])
        for _attempt in range(20):
            x = rng.uniform(ext[0][0] + 0.3, ext[0][1] - 0.3)
            z = rng.uniform(ext[2][0] + 0.3, ext[2][1] - 0.3)
            if kind == "table":
                sx, sz, h = rng.uniform(0.4, 1.0), rng.uniform(0.3, 0.8), rng.uniform(0.6, 1.1)
                mat = pal.material(scale_m=1.0)
                parts = [_slab([x - sx, floor - h - 0.04, z - sz], [x + sx, floor - h, z + sz], yaw, mat)]
                for dx in (-1, 1):
                    for dz in (-1, 1):
                        lx, lz = x + dx * (sx - 0.05), z + dz * (sz - 0.05)
                        parts.append(_slab([lx - 0.03, floor - h, lz - 0.03], [lx + 0.03, floor, lz + 0.03], yaw, mat))
            elif kind == "cabinet":
                sx, sz, h = rng.uniform(0.3, 1.2), rng.uniform(0.25, 0.6), rng.uniform(0.5, 2.0)
                parts = [_slab([x - sx, floor - h, z - sz], [x + sx, floor, z + sz], yaw, pal.material(1.0))]
            elif kind == "shelf":
                sx, sz, h = rng.uniform(0.4, 1.0), rng.uniform(0.15, 0.3), min(rng.uniform(1.5, 2.5), floor - ceil)
                mat = pal.material(scale_m=1.0)
                parts = [_slab([x - sx, floor - (k + 1) * h / 4, z - sz], [x + sx, floor - (k + 1) * h / 4 + 0.03, z + sz],
                               yaw, mat) for k in range(4)]
                parts += [_slab([x + s * sx - 0.02, floor - h, z - sz], [x + s * sx + 0.02, floor, z + sz], yaw, mat)
                          for s in (-1, 1)]
            else:
                r = rng.uniform(0.1, 0.4)
                center = yaw @ np.array([x, floor - r, z])
                parts = [Primitive(Kind.SPHERE, center, np.eye(3), np.array([r, 0, 0]), pal.material(0.5))]
            if all(p.distance_from(ORIGIN) >= free and not _contains_origin(p) for p in parts):
                out += parts
                break
    return out


# ------------------------------------------------------------------ outdoor


def outdoor_scene(rng: np.random.Generator, cfg: SynthConfig, free: float, pal: _Palette) -> Scene:
    """Ground plane, building blocks, poles, clutter, far hills and an infinitely far sky."""
    ground = rng.uniform(free + 0.02, free + 0.8)  # the ground is below the rig: +y
    prims = [Primitive(Kind.PLANE, np.array([0.0, ground, 0.0]), Z_TO_Y, np.zeros(3),
                       pal.material(scale_m=rng.uniform(1.0, 5.0), photo_prob=0.5, low_contrast_prob=0.0))]
    if rng.random() < 0.6:  # a road: a textured strip slightly above the ground
        yaw = rotation_y(rng.uniform(0, 2 * np.pi))
        road = Primitive(Kind.RECT, yaw @ np.array([rng.uniform(-4, 4), 0, 0]) + np.array([0, ground - 0.01, 0]),
                         yaw @ Z_TO_Y, np.array([rng.uniform(2.5, 6.0), 150.0, 0]), pal.material(3.0))
        prims.append(road)

    def on_ground(dist_range: tuple[float, float], size: Callable[[], np.ndarray], kind: Kind, scale: float) -> None:
        for _ in range(20):
            angle = rng.uniform(0, 2 * np.pi)
            dist = math.exp(rng.uniform(*np.log(dist_range)))
            half = size()
            yaw = rotation_y(rng.uniform(0, 2 * np.pi))
            if kind == Kind.CYLINDER:
                rot, height = yaw @ Z_TO_Y, half[1]
            elif kind == Kind.SPHERE:
                rot, height = np.eye(3), half[0] * rng.uniform(0.3, 1.0)
            else:
                rot, height = yaw, half[1]
            centre = np.array([dist * math.cos(angle), ground - height, dist * math.sin(angle)])
            prim = Primitive(kind, centre, rot, half, pal.material(scale_m=scale))
            if prim.distance_from(ORIGIN) >= free and not _contains_origin(prim):
                prims.append(prim)
                return

    for _ in range(int(rng.integers(4, 16))):  # buildings
        on_ground((6.0, 150.0), lambda: np.array([rng.uniform(2, 15), rng.uniform(2, 20), rng.uniform(2, 15)]),
                  Kind.BOX, rng.uniform(1.5, 6.0))
    for _ in range(int(rng.integers(2, 10))):  # poles
        on_ground((free + 0.5, 40.0), lambda: np.array([rng.uniform(0.04, 0.2), rng.uniform(1.5, 5.0), 0]),
                  Kind.CYLINDER, 0.5)
    for _ in range(int(rng.integers(3, 12))):  # cars, bins, bushes
        if rng.random() < 0.6:
            on_ground((free + 0.5, 40.0), lambda: np.array([rng.uniform(0.3, 1.0), rng.uniform(0.3, 0.8),
                                                            rng.uniform(0.3, 2.3)]), Kind.BOX, 1.0)
        else:
            on_ground((free + 0.5, 40.0), lambda: np.array([rng.uniform(0.3, 1.5), 0, 0]), Kind.SPHERE, 0.8)
    for _ in range(int(rng.integers(0, 5))):  # far hills: huge spheres sunk into the ground
        angle = rng.uniform(0, 2 * np.pi)
        radius = rng.uniform(80, 500)
        dist = rng.uniform(300, 1500) + radius
        centre = np.array([dist * math.cos(angle), ground + radius * rng.uniform(0.5, 0.9), dist * math.sin(angle)])
        prims.append(Primitive(Kind.SPHERE, centre, np.eye(3), np.array([radius, 0, 0]), pal.material(60.0)))
    return Scene(prims, _light(rng, from_above=True), ambient=float(rng.uniform(0.3, 0.5)), sky=True,
                 sky_texture=0, sky_brightness=float(rng.uniform(0.7, 0.95)),  # texture 0: spectral noise
                 name="outdoor")


GENERATORS = {"things": things_scene, "indoor": indoor_scene, "outdoor": outdoor_scene}


def random_scene(
    rng: np.random.Generator, cfg: SynthConfig, free: float, num_textures: int, kind: str | None = None
) -> Scene:
    """One random scene; ``kind`` defaults to ``cfg.scene`` (``mixed`` draws one per call)."""
    kind = kind or cfg.scene
    if kind == "mixed":
        kind = SCENE_KINDS[int(rng.integers(len(SCENE_KINDS)))]
    pal = _Palette(rng, min(cfg.num_procedural, num_textures), num_textures)
    return GENERATORS[kind](rng, cfg, free, pal)
