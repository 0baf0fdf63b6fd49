"""Calibration errors of a known size (core/geometry/perturb.py): the benchmark's and the training jitter's."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from freeomnimvs_ros.core.geometry import default_rig_path, load_rig
from freeomnimvs_ros.core.geometry.camera import DoubleSphereCamera, EquidistantCamera
from freeomnimvs_ros.core.geometry.perturb import JITTER_SIZES, jittered_rig, moved_intrinsics
from freeomnimvs_ros.core.geometry.accuracy import rotation_angle_deg

AXIS = np.array([0.0, 0.0, 1.0])
OFF_AXIS = np.array([np.sin(np.radians(60)), 0.0, np.cos(np.radians(60))])


@pytest.mark.parametrize("camera", [
    EquidistantCamera(60.0, 61.0, 49.5, 47.5, [0.01, -0.002, 0.0, 0.0], (96, 100), 220.0),
    DoubleSphereCamera(-0.2, 0.6, 40.0, 41.0, 49.5, 47.5, (96, 100), 220.0),
], ids=["equidistant", "double_sphere"])
def test_the_principal_point_and_the_radius_move_by_what_is_asked(camera):
    centre = camera.project(AXIS)[0]
    shifted = moved_intrinsics(camera, np.array([0.3, -0.4]), 1.0)
    np.testing.assert_allclose(shifted.project(AXIS)[0] - centre, [0.3, -0.4], atol=1e-9)
    longer = moved_intrinsics(camera, np.zeros(2), 1.01)
    radius = np.linalg.norm(camera.project(OFF_AXIS)[0] - centre)
    assert np.linalg.norm(longer.project(OFF_AXIS)[0] - centre) == pytest.approx(1.01 * radius, rel=1e-9)


def test_a_jittered_rig_is_off_by_at_most_the_sizes_drawn_and_repeats_by_seed():
    rig = load_rig(default_rig_path()).scaled(96, 100)
    wrong = jittered_rig(rig, 2.0, np.random.default_rng(3))
    again = jittered_rig(rig, 2.0, np.random.default_rng(3))
    assert wrong.fingerprint() == again.fingerprint() != rig.fingerprint()
    assert jittered_rig(rig, 1.0, np.random.default_rng(4)).fingerprint() != wrong.fingerprint()
    for true, off in zip(rig.cameras, wrong.cameras):
        turned = rotation_angle_deg(true.rotation, off.rotation)
        assert 0 < turned <= 2.0 * JITTER_SIZES["rotation"] + 1e-9
        moved_mm = 1000 * np.linalg.norm(off.translation - true.translation)
        assert 0 < moved_mm <= 2.0 * JITTER_SIZES["translation"] + 1e-9
        # the optical axis' image: the principal point's shift, and the focal change moves it not at all
        shift = np.linalg.norm(off.camera.project(AXIS)[0] - true.camera.project(AXIS)[0])
        assert 0 < shift <= 2.0 * JITTER_SIZES["center"] + 1e-6
        centre_true, centre_off = true.camera.project(AXIS)[0], off.camera.project(AXIS)[0]
        ratio = (np.linalg.norm(off.camera.project(OFF_AXIS)[0] - centre_off)
                 / np.linalg.norm(true.camera.project(OFF_AXIS)[0] - centre_true))
        assert 0 < abs(ratio - 1) <= 2.0 * JITTER_SIZES["focal"] / 100 + 1e-6
    # the principal point's error is the same in the scene at any resolution: px scale with the width
    big = load_rig(default_rig_path())  # 768x800: 0.25 px at 400 wide is 0.5 px here
    shifts = [np.linalg.norm(off.camera.project(AXIS)[0] - true.camera.project(AXIS)[0])
              for k in range(20) for true, off in zip(big.cameras, jittered_rig(big, 1.0,
                                                                               np.random.default_rng(k)).cameras)]
    assert JITTER_SIZES["center"] < max(shifts) <= 2 * JITTER_SIZES["center"] + 1e-6
    # a camera's mask is the rig's own: the body is where it was
    body = np.zeros((96, 100), bool)
    body[80:] = True
    masked = dataclasses.replace(rig, cameras=[dataclasses.replace(rig.cameras[0], invalid_mask="body.png",
                                                                   invalid_pixels=body), *rig.cameras[1:]])
    kept = jittered_rig(masked, 1.0, np.random.default_rng(3)).cameras[0]
    assert kept.invalid_mask == "body.png" and kept.invalid_pixels is body
    untouched = jittered_rig(rig, 0.0, np.random.default_rng(3))  # scale 0: no error at all
    for true, off in zip(rig.cameras, untouched.cameras):
        np.testing.assert_allclose(off.rotation, true.rotation, atol=1e-15)
        np.testing.assert_allclose(off.camera.project(OFF_AXIS)[0], true.camera.project(OFF_AXIS)[0], atol=1e-9)
