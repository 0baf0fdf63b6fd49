"""omni_rig: a rig calibration's cameras, baselines and two-view coverage, and warnings on likely mistakes."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from freeomnimvs_ros.core.config import ErpConfig
from freeomnimvs_ros.core.geometry import default_rig_path, load_rig, rig_from_dict
from freeomnimvs_ros.core.geometry.rig import rodrigues, rotation_to_rodrigues
from freeomnimvs_ros.core.rig_tool import check_rig, main

ERP = ErpConfig(24, 96, 45.0)
H, W = 96, 100


def _rig(scale: float = 1.0, frame: np.ndarray | None = None, min_depth: float = 1.0, same_place: bool = False):
    """Four equidistant 220 deg fisheyes facing front, right, back and left, 0.3 m out (times ``scale``);
    ``frame`` turns the whole rig (a rig frame defined another way)."""
    frame = np.eye(3) if frame is None else frame
    f = (W / 2) / math.radians(110)
    cams = []
    for i, yaw in enumerate((0.0, math.pi / 2, math.pi, -math.pi / 2)):
        rotation = frame @ rodrigues([0.0, yaw, 0.0])
        centre = frame @ (rodrigues([0.0, yaw, 0.0]) @ np.array([0.0, 0.0, 0.3 * scale]))
        if same_place and i == 1:
            centre = cams[0]["pose"][3:]
        cams.append({"cam_id": i + 1, "model": "equidistant", "K": [f, 0, W / 2 - 0.5, 0, f, H / 2 - 0.5, 0, 0, 1],
                     "D": [0.02, -0.003, 0.001, -0.0002], "image_size": [H, W], "max_fov": 220.0,
                     "pose": [*rotation_to_rodrigues(rotation), *np.asarray(centre, float)]})
    return rig_from_dict({"config": {"omnimvs_sweep_min_depth": min_depth}, "cameras": cams})


def test_the_packaged_rig_is_fully_covered_and_draws_no_warning(tmp_path, capsys):
    report = check_rig(load_rig(default_rig_path()), ERP)
    assert report.warnings == []
    far, middle, near = report.coverage
    assert math.isinf(far.depth_m) and near.depth_m == pytest.approx(1.65)
    assert far.share(2) == near.share(2) == 1.0  # every direction seen by two cameras or more
    assert far.share(3) > middle.share(3) > near.share(3)  # three views only where fields of view overlap far
    assert len(report.pairs) == 6 and "baseline 1.200 m, axes 180 deg apart" in report.pairs[1]
    out = tmp_path / "coverage.png"
    assert main(["check", str(default_rig_path()), "--erp", "24x96", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "4 cameras, min depth 1.65 m" in printed and "warning" not in printed
    picture = cv2.imread(str(out))
    assert picture is not None and picture.shape[1] == 2 * 96


def test_likely_mistakes_are_named():
    assert check_rig(_rig(), ERP).warnings == []
    mm = check_rig(_rig(scale=1000.0, min_depth=1000.0), ERP).warnings
    assert any("millimetres" in w for w in mm)
    same = check_rig(_rig(same_place=True), ERP).warnings
    assert any("cameras 1 and 2 are 0.0 mm apart" in w for w in same)
    z_up = rodrigues([-math.pi / 2, 0.0, 0.0])  # the rig frame of a ROS habit: z up instead of y down
    assert any("'down'" in w and "90 deg" in w for w in check_rig(_rig(frame=z_up), ERP).warnings)
    rolled = _rig()
    for cam in rolled.cameras:  # each camera turned 90 deg about its optical axis (portrait mounts)
        cam.rotation[:] = cam.rotation @ rodrigues([0.0, 0.0, math.pi / 2])
    assert any("agree on no 'down'" in w for w in check_rig(rolled, ERP).warnings)
    inside = check_rig(_rig(min_depth=0.2), ERP).warnings
    assert any("min depth 0.2 m" in w and "inside the rig" in w for w in inside)
    narrow = _rig()
    for cam in narrow.cameras:
        cam.camera.max_fov_deg = 90.0  # four 90 deg cameras barely overlap
    assert any("seen by two cameras or more" in w for w in check_rig(narrow, ERP).warnings)


def test_a_rig_that_does_not_load_is_one_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "rig.yaml"
    bad.write_text("cameras: [1]\n")
    assert main(["check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("omni_rig: error: ") and "Traceback" not in err
    assert main(["check", str(default_rig_path()), "--phi-max", "120"]) == 2


def _camchain(rig, turn: np.ndarray, roll: float = 0.0) -> dict:
    """The Kalibr camchain of ``rig``'s equidistant cameras, with cam0's frame turned by ``turn``
    (Kalibr knows the cameras relative to each other only), each camera rolled by ``roll`` about
    its optical axis."""
    chain, previous = {}, None
    for n, cam in enumerate(rig.cameras):
        world_from_cam = np.eye(4)
        rotation = turn @ cam.rotation @ rodrigues([0.0, 0.0, roll])
        world_from_cam[:3, :3], world_from_cam[:3, 3] = rotation, turn @ cam.translation + [5.0, -2.0, 1.0]
        cam_from_world = np.linalg.inv(world_from_cam)
        k = cam.camera
        entry = {"camera_model": "pinhole", "distortion_model": "equidistant",
                 "intrinsics": [k.fx, k.fy, k.cx, k.cy], "distortion_coeffs": list(k.k),
                 "resolution": [k.width, k.height], "rostopic": f"/robot/fisheye_{n}/image_raw"}
        if previous is not None:
            entry["T_cn_cnm1"] = (cam_from_world @ np.linalg.inv(previous)).tolist()
        previous = cam_from_world
        chain[f"cam{n}"] = entry
    return chain


def test_a_kalibr_camchain_becomes_the_rig_it_was_made_from(tmp_path, capsys):
    """Kalibr's chain of relative transforms, anywhere in the world: the rig frame chosen from it
    (centroid origin, the cameras' mean down as +y, cam0 forward as +z) gives back the rig."""
    import yaml

    from freeomnimvs_ros.core.geometry.kalibr import rig_from_kalibr

    original = _rig()
    chain = _camchain(original, rodrigues([0.3, -1.1, 0.4]))
    rig, topics = rig_from_kalibr(chain, 220.0, 1.0)
    assert topics == [f"/robot/fisheye_{n}/image_raw" for n in range(4)]
    for a, b in zip(original.cameras, rig.cameras):
        np.testing.assert_allclose(b.rotation, a.rotation, atol=1e-9)
        np.testing.assert_allclose(b.translation, a.translation, atol=1e-9)
        assert (b.camera.fx, b.camera.cx, b.camera.height, b.camera.max_fov_deg) == (
            a.camera.fx, a.camera.cx, a.camera.height, 220.0)
    # the command: writes a YAML the node loads, checks it, prints the topics to give the node
    (tmp_path / "camchain.yaml").write_text(yaml.safe_dump(chain))
    out = tmp_path / "rig.yaml"
    assert main(["from-kalibr", str(tmp_path / "camchain.yaml"), "--max-fov", "220", "--min-depth", "1.0",
                 "--out", str(out), "--erp", "24x96"]) == 0
    printed = capsys.readouterr().out
    assert "image_topics: [/robot/fisheye_0/image_raw, " in printed and "warning" not in printed
    assert load_rig(out).fingerprint() == rig.fingerprint()
    # cameras mounted rolled (portrait): their image y axes agree on no "down" to build the rig on
    with pytest.raises(Exception, match="do not agree on a 'down'"):
        rig_from_kalibr(_camchain(original, np.eye(3), roll=math.pi / 2), 220.0, 1.0)
    # what does not convert is named
    chain["cam2"]["camera_model"] = "omni"
    with pytest.raises(Exception, match=r"cam2: camera_model 'omni'.*only pinhole \+ equidistant"):
        rig_from_kalibr(chain, 220.0, 1.0)
    del chain["cam1"]
    with pytest.raises(Exception, match="need cameras cam0, cam1"):
        rig_from_kalibr(chain, 220.0, 1.0)


def test_a_kalibr_double_sphere_chain_converts_and_its_rig_is_covered(tmp_path):
    """Kalibr's ds model (double sphere, common for lenses over 180 deg) becomes double_sphere
    cameras that the sweep projects through: the rig is seen twice all around."""
    from freeomnimvs_ros.core.geometry.camera import DoubleSphereCamera
    from freeomnimvs_ros.core.geometry.kalibr import rig_from_kalibr

    chain = _camchain(_rig(), np.eye(3))
    for entry in chain.values():
        entry.update(camera_model="ds", distortion_model="none", distortion_coeffs=[],
                     intrinsics=[-0.2, 0.59, 20.0, 20.0, W / 2 - 0.5, H / 2 - 0.5])
    rig, _ = rig_from_kalibr(chain, 220.0, 1.0)
    assert all(isinstance(c.camera, DoubleSphereCamera) for c in rig.cameras)
    assert rig.cameras[2].camera.to_dict()["intrinsics"] == [-0.2, 0.59, 20.0, 20.0, W / 2 - 0.5, H / 2 - 0.5]
    report = check_rig(rig, ERP)
    assert report.warnings == [] and report.coverage[0].share(2) == 1.0
    chain["cam1"]["intrinsics"] = [0.59, 20.0, 20.0, 49.5, 47.5]
    with pytest.raises(Exception, match=r"ds intrinsics are \[xi, alpha, fu, fv, pu, pv\], got 5"):
        rig_from_kalibr(chain, 220.0, 1.0)


def test_the_depth_step_parallax_scales_with_baseline_and_min_depth(capsys):
    """``omni_rig check``'s calibration line: one step of the 192-bin index is baseline / min depth / 191
    rad of parallax on the shortest pair, in degrees and in pixels near that camera's image centre."""
    sunny = check_rig(load_rig(default_rig_path()), ERP)
    assert sunny.depth_step_pair == (1, 2)
    assert sunny.depth_step_deg == pytest.approx(math.degrees(0.6 * math.sqrt(2) / 1.65 / 191), rel=1e-6)
    assert 0.4 < sunny.depth_step_px < 0.7  # 768 x 800 images, 220 deg
    small = check_rig(_rig(), ERP)  # 0.3 m out, min depth 1 m
    assert small.depth_step_deg == pytest.approx(math.degrees(0.3 * math.sqrt(2) / 1.0 / 191), rel=1e-6)
    f = (W / 2) / math.radians(110)  # equidistant: r = f theta near the axis
    assert small.depth_step_px == pytest.approx(f * math.radians(small.depth_step_deg), rel=0.01)
    assert check_rig(_rig(scale=2.0, min_depth=2.0), ERP).depth_step_deg == pytest.approx(small.depth_step_deg)
    assert check_rig(_rig(min_depth=2.0), ERP).depth_step_deg == pytest.approx(small.depth_step_deg / 2)
    # camera 2 moved onto camera 1: their pair has no baseline and is passed over
    same = check_rig(_rig(same_place=True), ERP)
    assert same.depth_step_pair == (1, 4) and same.depth_step_deg == pytest.approx(small.depth_step_deg)
    assert main(["check", str(default_rig_path()), "--erp", "24x96"]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("calibration accuracy"))
    assert "0.154 deg of parallax on the shortest pair, cameras 1-2" in line and "px near camera 1's" in line
