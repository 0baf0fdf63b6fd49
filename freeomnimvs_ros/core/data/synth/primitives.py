"""Scene description: analytic primitives with a pose, a size and a material.

Every primitive lives in its own local frame (X_world = R X_local + c):

* ``SPHERE``   radius ``size[0]``, centred at the origin
* ``BOX``      half extents ``size`` along the local axes
* ``CYLINDER`` radius ``size[0]``, half height ``size[1]`` along local z, capped
* ``RECT``     the rectangle |x| <= size[0], |y| <= size[1] in the plane z = 0 (two-sided)
* ``PLANE``    the whole plane z = 0 (two-sided, unbounded)

``inside=True`` marks an enclosure (sphere or box) seen from within: the ray
takes the exit root and the shading normal points inwards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np


class Kind(IntEnum):
    SPHERE = 0
    BOX = 1
    CYLINDER = 2
    RECT = 3
    PLANE = 4


@dataclass
class Material:
    """Albedo = brightness + contrast * (texture - 0.5), texture coordinates in tiles."""

    texture: int = 0
    tile_m: float = 1.0  # metres per texture tile
    brightness: float = 0.5
    contrast: float = 0.8
    offset: tuple[float, float] = (0.0, 0.0)  # in tiles


@dataclass
class Primitive:
    kind: Kind
    center: np.ndarray  # (3,) world
    rotation: np.ndarray  # (3, 3) local -> world
    size: np.ndarray  # (3,) see module docstring
    material: Material = field(default_factory=Material)
    inside: bool = False

    @property
    def bounded(self) -> bool:
        return self.kind != Kind.PLANE and not self.inside

    @property
    def bounding_radius(self) -> float:
        s = self.size
        if self.kind == Kind.SPHERE:
            return float(s[0])
        if self.kind == Kind.BOX:
            return float(np.linalg.norm(s))
        if self.kind == Kind.CYLINDER:
            return float(math.hypot(s[0], s[1]))
        if self.kind == Kind.RECT:
            return float(math.hypot(s[0], s[1]))
        return math.inf

    def distance_from(self, point: np.ndarray) -> float:
        """Exact (box, sphere, plane) or conservative (others) distance of ``point`` to the surface."""
        p = (np.asarray(point, float) - self.center) @ self.rotation
        s = self.size
        if self.kind == Kind.SPHERE:
            return abs(float(np.linalg.norm(p)) - float(s[0]))
        if self.kind == Kind.BOX:
            q = np.abs(p) - s
            outside = float(np.linalg.norm(np.maximum(q, 0)))
            return outside if outside > 0 else float(-q.max())
        if self.kind == Kind.CYLINDER:
            radial = math.hypot(p[0], p[1]) - s[0]
            q = np.array([radial, abs(p[2]) - s[1]])
            outside = float(np.linalg.norm(np.maximum(q, 0)))
            return outside if outside > 0 else float(-q.max())
        if self.kind == Kind.RECT:
            q = np.maximum(np.abs(p[:2]) - s[:2], 0)
            return float(math.sqrt(q @ q + p[2] ** 2))
        return abs(float(p[2]))


@dataclass
class Scene:
    """Primitives, lighting and the sky (``sky=True``: rays that hit nothing are infinitely far)."""

    primitives: list[Primitive]
    light_dir: np.ndarray  # (3,) unit, towards the light, world frame
    ambient: float = 0.35
    sky: bool = False
    sky_texture: int = 0
    sky_brightness: float = 0.85
    name: str = ""


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly random 3x3 rotation (QR of a Gaussian matrix, sign-fixed)."""
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def rotation_y(angle: float) -> np.ndarray:
    """Rotation about the (vertical, downward) y axis."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# local z -> world y (vertical): used for upright cylinders and horizontal planes
Z_TO_Y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
