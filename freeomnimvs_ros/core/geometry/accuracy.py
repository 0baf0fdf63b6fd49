"""How accurate a rig's calibration must be, and how far two calibrations of one camera disagree.

The unit is the *depth step*: one step of the 192-bin inverse-depth index (DESIGN.md section 5).
Two cameras a baseline ``b`` apart see a point at inverse depth ``q`` under directions that differ
by up to ``b q`` rad (a point square to the baseline), and the index spans 0 .. 1 / min_depth in
191 steps. A calibration error of that angle in one camera's direction (a turned camera, a
principal point off by that angle's pixels) moves the pair's depth by about one step;
``benchmarks/check_calibration_error.py`` measures what that costs the network (docs/bringup.md).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from ..metrics import NUM_BINS
from .camera import CameraModel, aspect_matches, reprojection_distances
from .rig import RigCalibration, RigCamera

SAME_PLACE_M = 0.01  # two cameras closer than this have no baseline to speak of


def depth_step_parallax(rig: RigCalibration) -> tuple[float, tuple[RigCamera, RigCamera] | None]:
    """The parallax (degrees) of one depth step on the rig's shortest pair, and that pair;
    (nan, None) when no two cameras are ``SAME_PLACE_M`` apart."""
    shortest, pair = math.inf, None
    for a, b in itertools.combinations(rig.cameras, 2):
        baseline = float(np.linalg.norm(a.translation - b.translation))
        if SAME_PLACE_M <= baseline < shortest:
            shortest, pair = baseline, (a, b)
    if pair is None:
        return math.nan, None
    return math.degrees(shortest / rig.min_depth / (NUM_BINS - 1)), pair


def pixels_per_degree_at_centre(camera: CameraModel) -> float:
    """How far (px) a ray one degree off the optical axis (+z) lands from the axis' pixel."""
    one_degree = math.radians(1.0)
    rays = np.array([[0.0, 0.0, 1.0], [math.sin(one_degree), 0.0, math.cos(one_degree)],
                     [0.0, math.sin(one_degree), math.cos(one_degree)]])
    px, _ = camera.project(rays)
    return float(np.mean([np.linalg.norm(px[1] - px[0]), np.linalg.norm(px[2] - px[0])]))


def projection_offset_px(reference: CameraModel, other: CameraModel, stride: int = 8) -> float:
    """Mean distance (px at ``reference``'s size) between where ``reference`` and ``other`` (scaled
    to that size) put the same rays: those of every ``stride``-th pixel of ``reference`` inside both
    fields of view. inf when the two share no ray."""
    if (other.height, other.width) != (reference.height, reference.width):
        other = other.scaled(reference.height, reference.width)
    dists = reprojection_distances(reference, other, stride)
    return float(dists.mean()) if dists.size else math.inf


@dataclass(frozen=True)
class IntrinsicsOffset:
    """How far other intrinsics (a CameraInfo's) put a rig camera's pixels from the rig's own."""

    cam_id: int
    offset_px: float  # mean, at the images' size (:func:`projection_offset_px`)
    step_px: float  # one depth step of the rig near that camera's image centre; nan without a baseline

    @property
    def over_a_step(self) -> bool:
        return self.offset_px > self.step_px  # False for a nan step

    def text(self) -> str:
        if math.isinf(self.offset_px):
            return f"camera {self.cam_id}'s CameraInfo intrinsics and the rig YAML's share no field of view"
        step = "the rig has no baseline" if math.isnan(self.step_px) else f"one depth step is {self.step_px:.2f} px"
        return (f"camera {self.cam_id}'s CameraInfo intrinsics put its pixels {self.offset_px:.2f} px (mean) from "
                f"where the rig YAML's do; {step}")


def intrinsics_offset(rig: RigCalibration, index: int, camera: CameraModel) -> IntrinsicsOffset | None:
    """:class:`IntrinsicsOffset` of ``camera`` replacing the intrinsics of ``rig``'s camera ``index``,
    in pixels at ``camera``'s image size. None when the rig's camera is not a uniform scaling of
    that size (:func:`aspect_matches`): then the rig YAML describes another camera (the packaged
    rig's), and there is nothing to compare."""
    rig_camera = rig.cameras[index].camera
    if not aspect_matches(camera.height, camera.width, rig_camera.height, rig_camera.width):
        return None
    rig_camera = rig_camera.scaled(camera.height, camera.width)
    step_deg, _ = depth_step_parallax(rig)
    return IntrinsicsOffset(rig.cameras[index].cam_id, projection_offset_px(rig_camera, camera),
                            step_deg * pixels_per_degree_at_centre(rig_camera))
