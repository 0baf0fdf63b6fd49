"""ERP depth -> REP 103 points -> PointCloud2: layout, hand-checked axes, invalid points."""

from __future__ import annotations

import math

import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from freeomnimvs_ros.core.config import ErpConfig
from freeomnimvs_ros.ros.pointcloud import (
    PointCloudError,
    erp_depth_to_pointcloud2,
    erp_depth_to_points,
    erp_rays_ros,
    pack_pointcloud2,
    unpack_pointcloud2,
)

# Odd height so that row (h-1)/2 = 2 is the equator (phi = 0).
ERP = ErpConfig(height=5, width=8, phi_max_deg=45.0)
S = math.sqrt(0.5)


def _xyz(cloud: np.ndarray) -> np.ndarray:
    return np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=-1)


@pytest.mark.parametrize(
    "col, row, expected",
    [
        # theta = pi/2, phi = 0 -> ray_rig (0, 0, 1) -> REP 103 forward (+x)
        (4, 2, (1.0, 0.0, 0.0)),
        # x = w/4: theta = 0 -> ray_rig (-1, 0, 0) (rig left) -> REP 103 (0, +1, 0)
        (2, 2, (0.0, 1.0, 0.0)),
        # x = 3w/4: theta = pi -> ray_rig (1, 0, 0) (rig right) -> REP 103 (0, -1, 0)
        (6, 2, (0.0, -1.0, 0.0)),
        # x = 0: theta = -pi/2 -> ray_rig (0, 0, -1) -> REP 103 backward (-1, 0, 0)
        (0, 2, (-1.0, 0.0, 0.0)),
        # row 0: phi = -45 deg -> ray_rig (0, -S, S) (up and forward) -> REP 103 (S, 0, S)
        (4, 0, (S, 0.0, S)),
        # last row: phi = +45 deg -> ray_rig (0, S, S) (down) -> REP 103 (S, 0, -S)
        (4, 4, (S, 0.0, -S)),
        # x = w/4, row 0: theta = 0, phi = -45 -> ray_rig (-S, -S, 0) -> REP 103 (0, S, S)
        (2, 0, (0.0, S, S)),
    ],
)
def test_hand_checked_pixels(col: int, row: int, expected: tuple[float, float, float]) -> None:
    depth = np.full((ERP.height, ERP.width), 3.0, np.float32)
    depth[row, col] = 2.5
    pts = erp_depth_to_points(depth, ERP, organized=True)
    assert pts.shape == (5, 8, 3) and pts.dtype == np.float32
    np.testing.assert_allclose(pts[row, col], 2.5 * np.array(expected), atol=1e-6)
    msg = erp_depth_to_pointcloud2(depth, ERP, organized=True)
    cloud = unpack_pointcloud2(msg)
    np.testing.assert_allclose(_xyz(cloud)[row, col], 2.5 * np.array(expected), atol=1e-6)


def test_rays_are_unit_and_cached() -> None:
    rays = erp_rays_ros(ERP)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-6)
    assert erp_rays_ros(ERP) is rays and not rays.flags.writeable


def test_layout_fields_offsets_steps() -> None:
    depth = np.full((ERP.height, ERP.width), 2.0, np.float32)
    header = Header(frame_id="omni_rig")
    header.stamp.sec, header.stamp.nanosec = 5, 7
    msg = erp_depth_to_pointcloud2(depth, ERP, header, intensity=np.ones_like(depth))
    assert isinstance(msg, PointCloud2)
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ("x", 0, PointField.FLOAT32, 1),
        ("y", 4, PointField.FLOAT32, 1),
        ("z", 8, PointField.FLOAT32, 1),
        ("intensity", 12, PointField.FLOAT32, 1),
    ]
    assert (msg.height, msg.width) == (5, 8)
    assert msg.point_step == 16 and msg.row_step == 16 * 8
    assert len(msg.data) == 16 * 8 * 5
    assert msg.is_bigendian is False and msg.is_dense is True
    assert msg.header.frame_id == "omni_rig" and msg.header.stamp.nanosec == 7
    # raw little-endian bytes of point (row 2, col 4): (2, 0, 0, 1)
    raw = np.frombuffer(msg.data, "<f4").reshape(5, 8, 4)
    np.testing.assert_allclose(raw[2, 4], [2.0, 0.0, 0.0, 1.0], atol=1e-6)


def test_invalid_points_organized_nan_dense_dropped() -> None:
    depth = np.full((ERP.height, ERP.width), 4.0, np.float32)
    depth[0, 0] = np.inf  # sky
    depth[1, 1] = np.nan  # no estimate
    depth[2, 2] = 0.0
    depth[3, 3] = -1.0
    depth[4, 4] = 50.0  # beyond max_range
    inten = np.arange(40, dtype=np.float32).reshape(5, 8)
    bad = [(0, 0), (1, 1), (2, 2), (3, 3), (4, 4)]

    org = unpack_pointcloud2(erp_depth_to_pointcloud2(depth, ERP, intensity=inten, max_range=10.0))
    assert org.shape == (5, 8)
    for r, c in bad:
        assert np.isnan(_xyz(org)[r, c]).all()
    assert np.isfinite(_xyz(org)).all(axis=-1).sum() == 40 - len(bad)
    np.testing.assert_array_equal(org["intensity"], inten)
    msg = erp_depth_to_pointcloud2(depth, ERP, max_range=10.0, organized=True)
    assert msg.is_dense is False

    msg = erp_depth_to_pointcloud2(depth, ERP, intensity=inten, max_range=10.0, organized=False)
    assert (msg.height, msg.width, msg.is_dense, msg.row_step) == (1, 35, True, 35 * 16)
    dense = unpack_pointcloud2(msg)
    assert np.isfinite(_xyz(dense)).all()
    keep = np.ones((5, 8), bool)
    for r, c in bad:
        keep[r, c] = False
    np.testing.assert_array_equal(dense["intensity"][0], inten[keep])  # row-major order kept
    np.testing.assert_allclose(np.linalg.norm(_xyz(dense)[0], axis=-1), 4.0, rtol=1e-6)
    # erp_depth_to_points dense form agrees
    pts = erp_depth_to_points(depth, ERP, max_range=10.0)
    np.testing.assert_allclose(pts, _xyz(dense)[0])


def test_stride_keeps_grid_pixels() -> None:
    erp = ErpConfig(9, 16)
    depth = np.random.default_rng(1).uniform(1, 5, (9, 16)).astype(np.float32)
    full = erp_depth_to_points(depth, erp, organized=True)
    sub = erp_depth_to_points(depth, erp, stride=4, organized=True)
    assert sub.shape == (3, 4, 3)
    np.testing.assert_allclose(sub, full[::4, ::4])
    msg = erp_depth_to_pointcloud2(depth, erp, stride=4, intensity=depth)
    assert (msg.height, msg.width, msg.row_step) == (3, 4, 64)
    np.testing.assert_allclose(unpack_pointcloud2(msg)["intensity"], depth[::4, ::4])


def test_points_match_documented_formula_on_full_grid() -> None:
    erp = ErpConfig(16, 64, 60.0)
    depth = np.random.default_rng(2).uniform(0.5, 30, (16, 64))
    h, w = 16, 64
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    theta = (xs - w / 2) / (w / 2) * np.pi + np.pi / 2
    phi = (ys - (h - 1) / 2) / ((h - 1) / 2) * np.radians(60.0)
    rig = np.stack([-np.cos(phi) * np.cos(theta), np.sin(phi), np.cos(phi) * np.sin(theta)], -1)
    expected = np.stack([rig[..., 2], -rig[..., 0], -rig[..., 1]], -1) * depth[..., None]
    np.testing.assert_allclose(erp_depth_to_points(depth, erp, organized=True), expected,
                               rtol=1e-5, atol=1e-5)


def test_pack_unorganized_input_and_errors() -> None:
    pts = np.array([[1, 2, 3], [np.nan, 0, 0], [4, 5, 6]], np.float32)
    msg = pack_pointcloud2(pts, organized=True)
    assert (msg.height, msg.width, msg.is_dense) == (1, 3, False)
    assert np.isnan(unpack_pointcloud2(msg)["x"][0, 1])
    msg = pack_pointcloud2(pts, np.array([7, 8, 9], np.float32), organized=False)
    cloud = unpack_pointcloud2(msg)
    assert (msg.width, cloud["intensity"].tolist()) == (2, [[7.0, 9.0]])
    assert cloud["z"].tolist() == [[3.0, 6.0]]
    # +-inf (or a float64 beyond float32's range) is no point either: NaN in all three, as PCL expects
    odd = np.array([[np.inf, 0, 0], [1, 2, 3], [0, -np.inf, 1], [1e39, 0, 0]], np.float64)
    cloud = unpack_pointcloud2(pack_pointcloud2(odd, organized=True))
    for i in (0, 2, 3):
        assert all(np.isnan(cloud[c][0, i]) for c in "xyz"), i
    assert [cloud[c][0, 1] for c in "xyz"] == [1.0, 2.0, 3.0]
    dense = pack_pointcloud2(odd, np.arange(4.0), organized=False)
    assert (dense.width, dense.is_dense, unpack_pointcloud2(dense)["intensity"].tolist()) == (1, True, [[1.0]])
    empty = pack_pointcloud2(np.full((4, 3), np.nan, np.float32), organized=False)
    assert (empty.height, empty.width, len(empty.data)) == (1, 0, 0)
    with pytest.raises(PointCloudError, match="shape"):
        pack_pointcloud2(np.zeros((4, 2), np.float32))
    with pytest.raises(PointCloudError, match="intensity"):
        pack_pointcloud2(np.zeros((4, 3), np.float32), np.zeros(3, np.float32))
    with pytest.raises(PointCloudError, match=r"\(5, 8\)"):
        erp_depth_to_points(np.zeros((8, 5), np.float32), ERP)
    with pytest.raises(PointCloudError, match="stride"):
        erp_depth_to_points(np.zeros((5, 8), np.float32), ERP, stride=0)
    with pytest.raises(PointCloudError, match="dtype"):
        erp_depth_to_points(np.zeros((5, 8), np.uint16), ERP)


def test_unpack_validates_and_handles_big_endian() -> None:
    msg = pack_pointcloud2(np.ones((2, 3), np.float32))
    msg.data = msg.data[:-1]
    with pytest.raises(PointCloudError, match="bytes"):
        unpack_pointcloud2(msg)
    be = PointCloud2(height=1, width=1, point_step=4, row_step=4, is_bigendian=True,
                     fields=[PointField(name="x", offset=0, datatype=PointField.FLOAT32, count=1)],
                     data=np.array([1.5], ">f4").tobytes())
    assert unpack_pointcloud2(be)["x"].tolist() == [[1.5]]


@pytest.mark.parametrize("organized", [True, False])
@pytest.mark.parametrize("stride", [1, 3])
def test_fast_path_equals_pack_of_points(organized: bool, stride: int) -> None:
    erp = ErpConfig(10, 24)
    rng = np.random.default_rng(4)
    depth = rng.uniform(0.5, 20, (10, 24))  # float64 input is fine
    depth[rng.random((10, 24)) < 0.2] = np.inf
    depth[0, :5] = np.nan
    inten = rng.random((10, 24)).astype(np.float32)
    fast = erp_depth_to_pointcloud2(depth, erp, intensity=inten, stride=stride, max_range=15.0,
                                    organized=organized)
    pts = erp_depth_to_points(depth, erp, stride, 15.0, organized=True)
    ref = pack_pointcloud2(pts, inten[::stride, ::stride], organized=organized)
    assert (fast.height, fast.width, fast.row_step, fast.is_dense) == (
        ref.height, ref.width, ref.row_step, ref.is_dense)
    assert bytes(fast.data) == bytes(ref.data)


def test_float64_depth_beyond_float32_is_no_point() -> None:
    """1e39 m is finite in float64 but inf in the float32 cloud: it is invalid (NaN / dropped), and
    both the organised and the dense cloud say so the same way."""
    depth = np.full((ERP.height, ERP.width), 2.0)
    depth[1, 2] = 1e39
    depth[3, 4] = -1e39
    organized = erp_depth_to_points(depth, ERP, organized=True)
    assert np.isnan(organized[1, 2]).all() and np.isnan(organized[3, 4]).all()
    dense = erp_depth_to_points(depth, ERP)
    assert dense.shape == (ERP.height * ERP.width - 2, 3) and np.isfinite(dense).all()
    msg = erp_depth_to_pointcloud2(depth, ERP, organized=False)
    assert msg.width == dense.shape[0] and msg.is_dense
    xyz = unpack_pointcloud2(msg)
    assert np.isfinite(np.stack([xyz["x"], xyz["y"], xyz["z"]])).all()
    assert not erp_depth_to_pointcloud2(depth, ERP, organized=True).is_dense
