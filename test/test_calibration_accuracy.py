"""core.geometry.accuracy: the depth step of a rig, and how far two calibrations of one camera disagree."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from freeomnimvs_ros.core.geometry import default_rig_path, load_rig
from freeomnimvs_ros.core.geometry.accuracy import (
    depth_step_parallax, intrinsics_offset, pixels_per_degree_at_centre,
)
from freeomnimvs_ros.core.geometry.camera import EquidistantCamera

K = [0.05, -0.01, 0.002, -0.0003]


def _fisheye(cx: float = 99.5, cy: float = 95.5, f: float = 48.0, size=(192, 200)) -> EquidistantCamera:
    return EquidistantCamera(f, f, cx, cy, K, size, 220.0)


def projection_offset_px(cam: EquidistantCamera, other: EquidistantCamera) -> float:
    """The mean px of a CameraInfo ``other`` against a rig YAML whose camera 2 is ``cam``."""
    rig = load_rig(default_rig_path()).with_camera(1, cam)
    return intrinsics_offset(rig, 1, other).offset_px


def test_the_same_intrinsics_are_zero_pixels_apart_and_a_moved_centre_is_its_shift():
    cam = _fisheye()
    assert projection_offset_px(cam, cam) == pytest.approx(0.0, abs=1e-9)  # up to the model's round trip
    assert projection_offset_px(cam, _fisheye(cx=100.5)) == pytest.approx(1.0, abs=1e-9)
    assert projection_offset_px(cam, _fisheye(cx=99.5 + 0.6, cy=95.5 - 0.8)) == pytest.approx(1.0, abs=1e-9)
    # a focal length 1 % longer: rays land 1 % further out, on average a fraction of the image radius
    longer = projection_offset_px(cam, _fisheye(f=48.48))
    assert 0.2 < longer < 1.5
    # reported at the CameraInfo's size: the same camera at twice the size is the same camera, and a
    # 2 px shift there is 2 px there (1 px at the rig YAML's size)
    double = cam.scaled(384, 400)
    assert projection_offset_px(cam, double) == pytest.approx(0.0, abs=1e-9)
    shifted = EquidistantCamera(double.fx, double.fy, double.cx + 2.0, double.cy, K, (384, 400), 220.0)
    assert projection_offset_px(cam, shifted) == pytest.approx(2.0, abs=1e-6)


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
    assert same.shares_view
    step_px = same.step_px
    assert step_px == pytest.approx(depth_step_parallax(rig)[0] * pixels_per_degree_at_centre(rig_camera))
    assert same.step_deg == depth_step_parallax(rig)[0] and same.direction_deg < 1e-3
    assert same.text().endswith(f"from where the rig YAML's do, and turn the rays of 90 % of the image by up to "
                                f"{same.direction_deg:.3f} deg: 0.0 depth steps (one step is {step_px:.2f} px near "
                                "the image centre)")
    # an equidistant CameraInfo of another lens at the images' size: pixels apart, over a step
    other = intrinsics_offset(rig, 1, _fisheye())
    assert other.offset_px > 0.5 and other.over_a_step and other.direction_steps > 1
    assert other.text() == (f"camera 2's CameraInfo intrinsics put its pixels {other.offset_px:.2f} px (mean) from "
                            f"where the rig YAML's do, and turn the rays of 90 % of the image by up to "
                            f"{other.direction_deg:.3f} deg: {other.direction_steps:.1f} depth steps (one step is "
                            f"{step_px:.2f} px near the image centre)")
    # 4:3 images: the rig YAML's camera is another camera, nothing to compare
    assert intrinsics_offset(rig, 1, _fisheye(size=(480, 640))) is None
    # a rig without a baseline has no step: nothing is ever over it
    one_place = dataclasses.replace(rig, cameras=[dataclasses.replace(c, translation=np.zeros(3)) for c in rig.cameras])
    no_baseline = intrinsics_offset(one_place, 1, _fisheye())
    assert not no_baseline.over_a_step and no_baseline.text().endswith("; the rig has no baseline")
    # no shared field of view: over any step, and said so
    blind = dataclasses.replace(no_baseline, offset_px=math.inf, direction_deg=math.inf, step_deg=0.02, step_px=0.5)
    assert blind.over_a_step and blind.text() == "camera 2's CameraInfo intrinsics and the rig YAML's share no field of view"
    # that also without a baseline: omni_rig compare --strict fails it too
    assert dataclasses.replace(blind, step_deg=math.nan).over_a_step
    # a rig camera masked everywhere gives no depth: nothing to compare (compare goes by its rotation)
    blank = dataclasses.replace(rig, cameras=[dataclasses.replace(c, invalid_pixels=np.ones((96, 100), bool))
                                              if i == 1 else c for i, c in enumerate(rig.cameras)])
    assert intrinsics_offset(blank, 1, _fisheye()) is None


def test_a_large_image_is_compared_on_its_strided_pixels_only():
    """4000 x 3000 px: the offset of a 1 px shift is still 1 px, from every 8th pixel's ray."""
    big = EquidistantCamera(900.0, 900.0, 1999.5, 1499.5, K, (3000, 4000), 220.0)
    moved = EquidistantCamera(900.0, 900.0, 2000.5, 1499.5, K, (3000, 4000), 220.0)
    assert projection_offset_px(big, moved) == pytest.approx(1.0, abs=1e-6)


def test_a_camera_info_is_judged_as_omni_rig_compare_judges_the_same_intrinsics():
    """A longer focal length moves the rim's rays most: the mean pixel shift stays under a step
    while 10 % of the image is off by more. The node's CameraInfo warning and ``omni_rig compare``
    go by the same angle, so they say the same of one calibration, and by the rig's unmasked
    pixels only."""
    from freeomnimvs_ros.core.geometry.accuracy import compare_rigs

    rig = load_rig(default_rig_path())
    cam = rig.cameras[1]
    base = EquidistantCamera(96.0, 96.0, 199.5, 191.5, K, (384, 400), 220.0)
    rig = rig.with_camera(1, base)
    step_deg = depth_step_parallax(rig)[0]
    # the shortest growth of the focal length that puts the 90th-percentile ray 1.1 steps off
    longer = None
    for grow in np.linspace(1e-4, 0.02, 400):
        candidate = EquidistantCamera(96.0 * (1 + grow), 96.0 * (1 + grow), 199.5, 191.5, K, (384, 400), 220.0)
        offset = intrinsics_offset(rig, 1, candidate)
        if offset.direction_steps > 1.1:
            longer = candidate
            break
    assert longer is not None
    offset = intrinsics_offset(rig, 1, longer)
    assert offset.over_a_step and offset.offset_px < offset.step_px  # the mean alone would have passed it
    compared = compare_rigs(rig, rig.with_camera(1, longer)).cameras[1]
    assert compared.over_a_step and compared.cam_id == cam.cam_id
    assert offset.direction_deg == pytest.approx(compared.direction_deg, rel=1e-9)
    assert offset.offset_px == pytest.approx(compared.intrinsics_px, rel=1e-9)
    assert offset.direction_steps == pytest.approx(compared.direction_steps, rel=1e-9)
    assert step_deg == offset.step_deg
    # the rim masked in the rig (a robot's body there): only the centre, which moved less, counts
    yy, xx = np.mgrid[0:384, 0:400]
    rim = np.hypot(xx - 199.5, yy - 191.5) > 120
    masked = dataclasses.replace(rig, cameras=[dataclasses.replace(c, invalid_pixels=rim) if i == 1 else c
                                               for i, c in enumerate(rig.cameras)])
    centre = intrinsics_offset(masked, 1, longer)
    assert centre.direction_deg < 0.8 * offset.direction_deg and centre.offset_px < offset.offset_px
    assert centre.direction_deg == pytest.approx(
        compare_rigs(masked, masked.with_camera(1, longer)).cameras[1].direction_deg, rel=1e-9)
    # a CameraInfo at half the rig YAML's size, the mask at yet another: the same angle as compare's,
    # the pixels at the CameraInfo's size
    small_mask = dataclasses.replace(masked, cameras=[
        dataclasses.replace(c, invalid_pixels=rim[::4, ::4]) if i == 1 else c for i, c in enumerate(masked.cameras)])
    half = intrinsics_offset(small_mask, 1, longer.scaled(192, 200))
    compared = compare_rigs(small_mask, small_mask.with_camera(1, longer)).cameras[1]
    assert half.direction_deg == pytest.approx(compared.direction_deg, rel=1e-6)
    assert half.offset_px == pytest.approx(compared.intrinsics_px / 2, rel=1e-6)
    assert half.direction_deg == pytest.approx(centre.direction_deg, rel=0.02)  # the mask a little coarser
    assert half.step_px == pytest.approx(offset.step_px / 2, rel=1e-6)
