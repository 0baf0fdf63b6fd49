"""core.geometry.accuracy: the depth step of a rig, and how far two calibrations of one camera disagree."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from freeomnimvs_ros.core.geometry import default_rig_path, load_rig
from freeomnimvs_ros.core.geometry.accuracy import (
    depth_step_parallax, intrinsics_offset, pixels_per_degree_at_centre, projection_offset_px,
)
from freeomnimvs_ros.core.geometry.camera import EquidistantCamera

K = [0.05, -0.01, 0.002, -0.0003]


def _fisheye(cx: float = 99.5, cy: float = 95.5, f: float = 48.0, size=(192, 200)) -> EquidistantCamera:
    return EquidistantCamera(f, f, cx, cy, K, size, 220.0)


def test_the_same_intrinsics_are_zero_pixels_apart_and_a_moved_centre_is_its_shift():
    cam = _fisheye()
    assert projection_offset_px(cam, cam) == pytest.approx(0.0, abs=1e-9)  # up to the model's round trip
    assert projection_offset_px(cam, _fisheye(cx=100.5)) == pytest.approx(1.0, abs=1e-9)
    assert projection_offset_px(cam, _fisheye(cx=99.5 + 0.6, cy=95.5 - 0.8)) == pytest.approx(1.0, abs=1e-9)
    # a focal length 1 % longer: rays land 1 % further out, on average a fraction of the image radius
    longer = projection_offset_px(cam, _fisheye(f=48.48))
    assert 0.2 < longer < 1.5
    # compared at the reference's size: the same camera at twice the size is the same camera, and a
    # 2 px shift there is 1 px here
    double = cam.scaled(384, 400)
    assert projection_offset_px(cam, double) == pytest.approx(0.0, abs=1e-9)
    shifted = EquidistantCamera(double.fx, double.fy, double.cx + 2.0, double.cy, K, (384, 400), 220.0)
    assert projection_offset_px(cam, shifted) == pytest.approx(1.0, abs=1e-6)


def test_no_shared_ray_is_infinitely_far():
    cam = _fisheye()
    narrow = EquidistantCamera(48.0, 48.0, 99.5, 95.5, K, (192, 200), 220.0)
    narrow.max_fov_deg = 0.001  # sees (almost) nothing of the reference's pixel grid
    assert math.isinf(projection_offset_px(cam, narrow))


def test_pixels_per_degree_at_the_centre_of_an_equidistant_camera_is_its_focal_length_per_degree():
    cam = EquidistantCamera(48.0, 48.0, 99.5, 95.5, [0.0] * 4, (192, 200), 220.0)  # r = f theta exactly
    assert pixels_per_degree_at_centre(cam) == pytest.approx(48.0 * math.radians(1.0), rel=1e-9)
    sunny = load_rig(default_rig_path()).cameras[0].camera  # ocam, 768 x 800
    assert pixels_per_degree_at_centre(sunny.scaled(384, 400)) == pytest.approx(
        pixels_per_degree_at_centre(sunny) / 2, rel=1e-3)


def test_the_depth_step_is_the_shortest_baseline_over_min_depth_in_191_steps():
    rig = load_rig(default_rig_path())
    step, pair = depth_step_parallax(rig)
    assert [c.cam_id for c in pair] == [1, 2] and step == pytest.approx(math.degrees(0.6 * math.sqrt(2) / 1.65 / 191))
    nearer = dataclasses.replace(rig, min_depth=rig.min_depth / 2)
    assert depth_step_parallax(nearer)[0] == pytest.approx(2 * step)
    one_place = dataclasses.replace(rig, cameras=[dataclasses.replace(c, translation=np.zeros(3)) for c in rig.cameras])
    step, pair = depth_step_parallax(one_place)
    assert math.isnan(step) and pair is None


def test_a_camera_info_is_compared_with_the_rig_camera_at_the_images_size():
    rig = load_rig(default_rig_path())  # ocam 768 x 800
    rig_camera = rig.cameras[1].camera.scaled(192, 200)
    same = intrinsics_offset(rig, 1, rig_camera)
    assert same.cam_id == 2 and same.offset_px < 1e-3 and not same.over_a_step  # ocam's round trip
    step_px = same.step_px
    assert step_px == pytest.approx(depth_step_parallax(rig)[0] * pixels_per_degree_at_centre(rig_camera))
    assert same.text().endswith(f"from where the rig YAML's do; one depth step is {step_px:.2f} px")
    # an equidistant CameraInfo of another lens at the images' size: pixels apart, over a step
    other = intrinsics_offset(rig, 1, _fisheye())
    assert other.offset_px > 0.5 and other.over_a_step
    assert other.text() == (f"camera 2's CameraInfo intrinsics put its pixels {other.offset_px:.2f} px (mean) from "
                            f"where the rig YAML's do; one depth step is {step_px:.2f} px")
    # 4:3 images: the rig YAML's camera is another camera, nothing to compare
    assert intrinsics_offset(rig, 1, _fisheye(size=(480, 640))) is None
    # a rig without a baseline has no step: nothing is ever over it
    one_place = dataclasses.replace(rig, cameras=[dataclasses.replace(c, translation=np.zeros(3)) for c in rig.cameras])
    no_baseline = intrinsics_offset(one_place, 1, _fisheye())
    assert not no_baseline.over_a_step and no_baseline.text().endswith("; the rig has no baseline")
    # no shared field of view: over any step, and said so
    blind = dataclasses.replace(no_baseline, offset_px=math.inf, step_px=0.5)
    assert blind.over_a_step and blind.text() == "camera 2's CameraInfo intrinsics and the rig YAML's share no field of view"


def test_a_large_image_is_compared_on_its_strided_pixels_only():
    """4000 x 3000 px: the offset of a 1 px shift is still 1 px, from every 8th pixel's ray."""
    big = EquidistantCamera(900.0, 900.0, 1999.5, 1499.5, K, (3000, 4000), 220.0)
    moved = EquidistantCamera(900.0, 900.0, 2000.5, 1499.5, K, (3000, 4000), 220.0)
    assert projection_offset_px(big, moved) == pytest.approx(1.0, abs=1e-6)
