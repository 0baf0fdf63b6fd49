"""Calibration errors of a known size: what ``benchmarks/check_calibration_error.py`` hands the
network, and what ``omni_train --calibration-jitter`` sweeps with, so that the network learns to
tolerate the few tenths of a pixel a real rig's calibration is off.

Four kinds, each along a unit 3-vector ``direction`` (:data:`UNITS`):

- ``rotation``: the camera turned about ``direction`` in its own frame, by ``size`` degrees;
- ``translation``: its centre moved along ``direction`` by ``size`` mm;
- ``center``: its principal point moved by ``size`` px (at the calibration's image size) along
  the image part (x, y) of ``direction``;
- ``focal``: its image radius scaled by 1 +- ``size`` %, the sign of ``direction[0]``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .camera import CameraModel, DoubleSphereCamera, EquidistantCamera, OcamCamera
from .rig import RigCalibration, RigCamera, rodrigues

__all__ = ["JITTER_SIZES", "JITTER_WIDTH_PX", "KINDS", "UNITS", "jittered_rig", "moved_intrinsics", "perturbed_camera",
           "perturbed_rig"]

KINDS = ("rotation", "translation", "center", "focal")
UNITS = {"rotation": "deg", "translation": "mm", "center": "px", "focal": "%"}
# the largest error of each kind that --calibration-jitter draws at scale 1: about what a good
# calibration of a 384x400 fisheye leaves, and each alone costs the shipped weights 0-0.5 MAE
# (docs/bringup.md, "How accurate the calibration must be"); "center" in px of a 400 px wide image,
# scaled with the camera's width (the same error in the scene at any resolution)
JITTER_SIZES = {"rotation": 0.2, "translation": 2.0, "center": 0.25, "focal": 0.25}
JITTER_WIDTH_PX = 400


def moved_intrinsics(camera: CameraModel, shift_xy: np.ndarray, radius_scale: float) -> CameraModel:
    """``camera`` with its principal point moved by ``shift_xy`` px and its image radius scaled by
    ``radius_scale`` (the same ray lands that much farther from the centre)."""
    dx, dy = float(shift_xy[0]), float(shift_xy[1])
    if isinstance(camera, OcamCamera):
        return OcamCamera(
            # the same ray at s times the radius: rho'(t) = s rho(t), and z'(r) = s z(r / s) keeps
            # the ray (v, u, -z) in proportion
            poly=[a * radius_scale ** (1 - k) for k, a in enumerate(camera.poly)],
            inv_poly=[b * radius_scale for b in camera.inv_poly],
            center_rowcol=[camera.xc + dy, camera.yc + dx],
            affine=[camera.c, camera.d, camera.e],
            image_size_hw=[camera.height, camera.width],
            max_fov_deg=camera.max_fov_deg,
        )
    if isinstance(camera, EquidistantCamera):  # u = fx * d(theta) x / r + cx: the radius is linear in f
        return EquidistantCamera(camera.fx * radius_scale, camera.fy * radius_scale, camera.cx + dx, camera.cy + dy,
                                 camera.k, (camera.height, camera.width), camera.max_fov_deg)
    if isinstance(camera, DoubleSphereCamera):  # likewise linear in fx, fy
        return DoubleSphereCamera(camera.xi, camera.alpha, camera.fx * radius_scale, camera.fy * radius_scale,
                                  camera.cx + dx, camera.cy + dy, (camera.height, camera.width),
                                  camera.max_fov_deg)
    raise ValueError(f"principal point and focal errors are not written for {camera.model_name} cameras")


def perturbed_camera(cam: RigCamera, kind: str, size: float, direction: np.ndarray) -> RigCamera:
    """``cam`` with an error of ``kind`` and ``size`` (in :data:`UNITS`) along the unit 3-vector
    ``direction``."""
    if kind == "rotation":  # about an axis of the camera's own frame: X_rig = R (R_err X_cam) + t
        return dataclasses.replace(cam, rotation=cam.rotation @ rodrigues(direction * math.radians(size)))
    if kind == "translation":
        return dataclasses.replace(cam, translation=cam.translation + direction * size / 1000.0)
    if kind == "center":
        shift_xy = direction[:2] / np.linalg.norm(direction[:2]) * size
        return dataclasses.replace(cam, camera=moved_intrinsics(cam.camera, shift_xy, 1.0))
    if kind == "focal":
        scale = 1.0 + math.copysign(size / 100.0, direction[0])
        return dataclasses.replace(cam, camera=moved_intrinsics(cam.camera, np.zeros(2), scale))
    raise ValueError(f"unknown kind {kind!r}; choose one of {KINDS}")


def perturbed_rig(rig: RigCalibration, kind: str, size: float, directions: np.ndarray,
                  cameras: list[int]) -> RigCalibration:
    """``rig`` with the error on the camera indices ``cameras``; ``directions``: (V, 3) unit vectors."""
    cams = [perturbed_camera(c, kind, size, directions[v]) if v in cameras else c for v, c in enumerate(rig.cameras)]
    return dataclasses.replace(rig, cameras=cams)


def jittered_rig(rig: RigCalibration, scale: float, rng: np.random.Generator) -> RigCalibration:
    """``rig`` with every camera off by all four kinds at once, each of a size drawn uniformly up to
    ``scale`` x :data:`JITTER_SIZES` (the principal point's in px at :data:`JITTER_WIDTH_PX`, scaled
    to the camera's width) and along its own random direction: one calibration a real rig could
    have. The images stay those of ``rig``; only the sweep is computed from this."""
    cams = []
    for cam in rig.cameras:
        for kind in KINDS:
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            largest = scale * JITTER_SIZES[kind] * (cam.camera.width / JITTER_WIDTH_PX if kind == "center" else 1.0)
            cam = perturbed_camera(cam, kind, float(rng.uniform(0.0, largest)), direction)
        cams.append(cam)
    return dataclasses.replace(rig, cameras=cams)
