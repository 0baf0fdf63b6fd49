"""ERP depth -> REP 103 points -> ``sensor_msgs/PointCloud2`` (and back, for tests).

Point layout (every cloud this module packs): fields ``x``, ``y``, ``z``,
``intensity``, all ``FLOAT32`` (count 1) at byte offsets 0, 4, 8, 12;
``point_step = 16``, ``row_step = 16 * width``, ``is_bigendian = False``
(little-endian data; packed explicitly as ``<f4`` whatever the host).

Axes: REP 103 (x forward, y left, z up) from the rig frame (x right, y
down, z forward): ``x = z_rig, y = -x_rig, z = -y_rig`` (DESIGN.md section
2). ERP pixel ``(col x, row y)`` looks along the ray of DESIGN.md section 2,
so the centre column ``x = w/2`` looks forward (+x), ``x = w/4`` left (+y),
``x = 3w/4`` right (-y), ``x = 0`` backward, and row 0 up (+z).

Valid points: depth finite, > 0 and <= ``max_range``. Everything else -
NaN (no estimate), +inf (sky / infinitely far), 0 or negative, beyond
``max_range`` - is invalid:

* organised cloud (``organized=True``): ``height x width`` is the ERP grid
  after striding, invalid points are NaN in x, y, z (intensity kept), and
  ``is_dense`` is False whenever any point is invalid;
* dense cloud (``organized=False``): ``1 x N`` with the invalid points
  removed (row-major ERP order), ``is_dense = True``.
"""

from __future__ import annotations

import array
import math
from functools import lru_cache

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from freeomnimvs_ros.core.config import ErpConfig
from freeomnimvs_ros.core.geometry.erp import erp_rays, rig_to_ros

__all__ = [
    "POINT_DTYPE",
    "PointCloudError",
    "erp_depth_to_pointcloud2",
    "erp_depth_to_points",
    "erp_rays_ros",
    "pack_pointcloud2",
    "unpack_pointcloud2",
]


class PointCloudError(ValueError):
    """Depth, points or a PointCloud2 message have the wrong shape, type or layout."""


POINT_DTYPE = np.dtype({"names": ["x", "y", "z", "intensity"], "formats": ["<f4"] * 4,
                        "offsets": [0, 4, 8, 12], "itemsize": 16})
"""Packed point record: x, y, z, intensity (little-endian float32), 16 bytes."""

_FIELDS = tuple(
    (name, offset) for name, offset in zip(POINT_DTYPE.names, (0, 4, 8, 12))
)

# PointField datatype -> numpy type (sensor_msgs/PointField constants).
_POINTFIELD_DTYPES = {
    PointField.INT8: "i1", PointField.UINT8: "u1", PointField.INT16: "i2",
    PointField.UINT16: "u2", PointField.INT32: "i4", PointField.UINT32: "u4",
    PointField.FLOAT32: "f4", PointField.FLOAT64: "f8",
}


@lru_cache(maxsize=8)
def _rays_ros_cached(erp: ErpConfig) -> np.ndarray:
    ros = np.asarray(rig_to_ros(erp_rays(erp)), dtype=np.float32)
    ros.setflags(write=False)
    return ros


def erp_rays_ros(erp: ErpConfig) -> np.ndarray:
    """Read-only, cached ``(h, w, 3)`` float32 unit rays of the ERP grid in REP 103 axes."""
    return _rays_ros_cached(erp)


def _valid_depth(depth: np.ndarray, max_range: float) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth) & (depth > 0) & (depth <= max_range)


def _float32(depth: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):  # beyond float32's range is inf: no point, as intended
        return depth.astype(np.float32, copy=False)


def _check_depth(depth: np.ndarray, erp: ErpConfig, stride: int, max_range: float) -> np.ndarray:
    d = np.asarray(depth)
    if d.shape != (erp.height, erp.width):
        raise PointCloudError(
            f"depth shape {d.shape} does not match the ERP grid ({erp.height}, {erp.width})"
        )
    if not np.issubdtype(d.dtype, np.floating):
        raise PointCloudError(f"depth must be floating point metres, got dtype {d.dtype}")
    if not isinstance(stride, (int, np.integer)) or stride < 1:
        raise PointCloudError(f"stride must be a positive integer, got {stride!r}")
    if not max_range > 0:  # also rejects NaN
        raise PointCloudError(f"max_range must be > 0, got {max_range}")
    return d


def erp_depth_to_points(
    depth: np.ndarray,
    erp: ErpConfig,
    stride: int = 1,
    max_range: float = math.inf,
    *,
    organized: bool = False,
) -> np.ndarray:
    """ERP depth (metres, ``(h, w)``) -> float32 points in REP 103 axes.

    ``organized=False``: ``(N, 3)`` valid points only, row-major ERP order.
    ``organized=True``: ``(ceil(h/stride), ceil(w/stride), 3)`` with NaN for
    invalid pixels. Pixels ``[::stride, ::stride]`` are used.
    """
    # float32 first: a float64 depth beyond float32's range is inf there, not a valid point
    d = _float32(_check_depth(depth, erp, stride, max_range)[::stride, ::stride])
    rays = erp_rays_ros(erp)[::stride, ::stride]
    valid = _valid_depth(d, max_range)
    if organized:
        pts = rays * np.where(valid, d, np.float32(np.nan))[..., None]
        return pts
    return rays[valid] * d[valid][:, None]


def pack_pointcloud2(
    points_xyz: np.ndarray,
    intensity: np.ndarray | None = None,
    header: Header | None = None,
    organized: bool = True,
) -> PointCloud2:
    """Pack ``(h, w, 3)`` or ``(N, 3)`` points (+ intensity of the same leading shape).

    ``organized=True`` keeps the grid (``(N, 3)`` gives ``1 x N``) and a point
    with any non-finite coordinate (NaN, or +-inf, also one beyond float32's
    range) becomes NaN in all three, as PCL and RViz expect of an invalid
    point; ``organized=False`` removes those points and gives ``1 x M``,
    ``is_dense = True``. ``intensity=None`` packs 0.
    """
    pts = np.asarray(points_xyz)
    if pts.ndim not in (2, 3) or pts.shape[-1] != 3:
        raise PointCloudError(f"points must be (h, w, 3) or (N, 3), got shape {pts.shape}")
    if not np.issubdtype(pts.dtype, np.floating):
        raise PointCloudError(f"points must be floating point, got dtype {pts.dtype}")
    lead = pts.shape[:-1]
    if intensity is not None:
        inten = np.asarray(intensity)
        if inten.shape != lead:
            raise PointCloudError(
                f"intensity shape {inten.shape} does not match points {lead}"
            )
    else:
        inten = None
    height, width = lead if len(lead) == 2 else (1, lead[0])
    with np.errstate(over="ignore"):  # a float64 beyond float32's range: inf, then invalid below
        pts32 = pts.reshape(-1, 3).astype(np.float32)
    finite = np.isfinite(pts32).all(axis=-1)
    if organized:
        pts32[~finite] = np.nan
        keep = slice(None)
    else:
        keep = finite
        height, width = 1, int(np.count_nonzero(finite))
    cols = _new_cloud(height, width)
    cols[:, :3] = pts32[keep]
    if inten is None:
        cols[:, 3] = 0.0
    else:
        cols[:, 3] = inten.reshape(-1)[keep]
    is_dense = bool(finite[keep].all())
    return _cloud_msg(cols, height, width, header, is_dense)


def _new_cloud(height: int, width: int) -> np.ndarray:
    """``(height * width, 4)`` little-endian float32 buffer laid out as :data:`POINT_DTYPE`."""
    return np.empty((height * width, 4), dtype="<f4")


def _cloud_msg(
    cols: np.ndarray, height: int, width: int, header: Header | None, is_dense: bool
) -> PointCloud2:
    msg = PointCloud2(check_fields=True)  # a checked message keeps array('B') as-is (one copy)
    if header is not None:
        msg.header = header
    msg.height = height
    msg.width = width
    msg.fields = [
        PointField(name=name, offset=offset, datatype=PointField.FLOAT32, count=1)
        for name, offset in _FIELDS
    ]
    msg.is_bigendian = False
    msg.point_step = POINT_DTYPE.itemsize
    msg.row_step = POINT_DTYPE.itemsize * width
    msg.is_dense = is_dense
    data = array.array("B")
    data.frombytes(cols.view(np.uint8))
    msg.data = data
    return msg


def erp_depth_to_pointcloud2(
    depth: np.ndarray,
    erp: ErpConfig,
    header: Header | None = None,
    intensity: np.ndarray | None = None,
    stride: int = 1,
    max_range: float = math.inf,
    organized: bool = True,
) -> PointCloud2:
    """ERP depth (+ optional full-resolution ``(h, w)`` intensity) straight to a PointCloud2.

    Same result as ``pack_pointcloud2(erp_depth_to_points(..., organized=True)
    , intensity[::stride, ::stride], header, organized)``, computed straight
    into the message buffer.
    """
    d = _check_depth(depth, erp, stride, max_range)[::stride, ::stride]
    inten = None
    if intensity is not None:
        inten = np.asarray(intensity)
        if inten.shape != (erp.height, erp.width):
            raise PointCloudError(
                f"intensity shape {inten.shape} does not match the ERP grid "
                f"({erp.height}, {erp.width})"
            )
        inten = inten[::stride, ::stride]
    rays = erp_rays_ros(erp)[::stride, ::stride]
    d = _float32(d)  # float32 arithmetic (and validity), like erp_depth_to_points
    valid = _valid_depth(d, max_range)
    if organized:
        height, width = d.shape
        cols = _new_cloud(height, width)
        xyz = cols[:, :3].reshape(height, width, 3)
        np.multiply(rays, np.where(valid, d, np.float32(np.nan))[..., None], out=xyz)
        cols[:, 3] = 0.0 if inten is None else inten.reshape(-1)
        return _cloud_msg(cols, height, width, header, bool(valid.all()))
    n = int(np.count_nonzero(valid))
    cols = _new_cloud(1, n)
    np.multiply(rays[valid], d[valid][:, None], out=cols[:, :3])
    cols[:, 3] = 0.0 if inten is None else inten[valid]
    return _cloud_msg(cols, 1, n, header, True)


def unpack_pointcloud2(msg: PointCloud2) -> np.ndarray:
    """Structured ``(height, width)`` array of a PointCloud2 (a view of ``msg.data``).

    Field names, offsets and types come from ``msg.fields`` (scalar fields,
    ``count == 1`` becomes a scalar, larger counts a sub-array).
    """
    height, width, step = int(msg.height), int(msg.width), int(msg.point_step)
    if not msg.fields:
        raise PointCloudError("PointCloud2 has no fields")
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _POINTFIELD_DTYPES:
            raise PointCloudError(f"field {f.name!r}: unknown PointField datatype {f.datatype}")
        base = np.dtype(order + _POINTFIELD_DTYPES[f.datatype])
        fmt = base if f.count <= 1 else np.dtype((base, (int(f.count),)))
        if f.offset + fmt.itemsize > step:
            raise PointCloudError(
                f"field {f.name!r} at offset {f.offset} does not fit point_step {step}"
            )
        names.append(f.name)
        formats.append(fmt)
        offsets.append(int(f.offset))
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    if int(msg.row_step) < step * width:
        raise PointCloudError(f"row_step {msg.row_step} < point_step {step} * width {width}")
    if len(msg.data) != int(msg.row_step) * height:
        raise PointCloudError(
            f"PointCloud2 data has {len(msg.data)} bytes, expected row_step * height = "
            f"{int(msg.row_step) * height}"
        )
    if height == 0 or width == 0:
        return np.empty((height, width), dtype=dtype)
    return np.ndarray((height, width), dtype=dtype, buffer=msg.data,
                      strides=(int(msg.row_step), step))
