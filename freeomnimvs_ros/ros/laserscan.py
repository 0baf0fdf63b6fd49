"""``sensor_msgs/LaserScan`` of the ERP depth (``/omni/scan``): the ROS side of :mod:`core.scan`."""

from __future__ import annotations

import array
import math

import numpy as np
from sensor_msgs.msg import LaserScan
from std_msgs.msg import Header

from freeomnimvs_ros.core.config import ErpConfig
from freeomnimvs_ros.core.scan import erp_depth_to_scan


def depth_to_laserscan(depth: np.ndarray, erp: ErpConfig, header: Header, min_height: float, max_height: float,
                       range_max: float) -> LaserScan:
    """The scan of ``depth`` (:func:`~freeomnimvs_ros.core.scan.erp_depth_to_scan`) as a LaserScan in
    ``header.frame_id``; beams beyond ``range_max`` read +inf (REP 117: no return). ``range_max``
    inf: the message's range_max is the largest float32 below 3.402823466e38 (the field's own bound)."""
    if math.isnan(range_max) or range_max <= 0:
        raise ValueError(f"range_max must be > 0 metres (inf: no limit), got {range_max}")
    scan = erp_depth_to_scan(depth, erp, min_height, max_height)
    ranges = np.where(scan.ranges > range_max, np.float32(np.inf), scan.ranges)
    msg = LaserScan(header=header)
    msg.angle_min, msg.angle_max, msg.angle_increment = scan.angle_min, scan.angle_max, scan.angle_increment
    msg.time_increment = 0.0  # every beam of one set at once: the set's stamp
    msg.scan_time = 0.0
    msg.range_min = 0.0
    msg.range_max = float(range_max) if math.isfinite(range_max) else _FLOAT32_FIELD_MAX
    msg.ranges = _float_array(ranges)
    return msg


# float32's largest value rounds to 3.4028234663852886e38, just above the bound rosidl checks a
# float32 field against (3.402823466e38): the largest float32 under that bound
_FLOAT32_FIELD_MAX = float(np.nextafter(np.float32(3.402823466e38), np.float32(0)))


def _float_array(values: np.ndarray) -> array.array:
    """float32 values as the array('f') rclpy stores (an ndarray fails ROS_PYTHON_CHECK_FIELDS)."""
    out = array.array("f")
    out.frombytes(np.ascontiguousarray(values, dtype=np.float32).tobytes())
    return out
