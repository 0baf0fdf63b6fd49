"""ERP depth map -> ``sensor_msgs/Image`` (REP 118 depth conventions).

* ``32FC1`` (default): metres; NaN = no estimate, +inf = infinitely far
  (sky), exactly as the estimator produced them.
* ``16UC1``: millimetres, rounded; 0 = no estimate / out of range (NaN,
  +inf, <= 0, or beyond 65.535 m), the usual convention of 16-bit depth.
"""

from __future__ import annotations

import numpy as np
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from freeomnimvs_ros.ros.image_conversion import ImageConversionError, array_to_image

__all__ = ["depth_to_image", "image_to_depth"]

_MM_MAX = np.iinfo(np.uint16).max


def depth_to_image(
    depth_m: np.ndarray, header: Header | None = None, encoding: str = "32FC1"
) -> Image:
    """Depth in metres ``(h, w)`` -> depth Image (``32FC1`` metres or ``16UC1`` mm)."""
    d = np.asarray(depth_m)
    if d.ndim != 2 or not np.issubdtype(d.dtype, np.floating):
        raise ImageConversionError(
            f"depth must be a 2-D floating point array (metres), got {d.dtype} {d.shape}"
        )
    if encoding == "32FC1":
        return array_to_image(d.astype(np.float32, copy=False), "32FC1", header)
    if encoding == "16UC1":
        with np.errstate(invalid="ignore"):
            mm = np.rint(d * 1000.0)
            ok = np.isfinite(mm) & (mm > 0) & (mm <= _MM_MAX)
        out = np.where(ok, mm, 0).astype(np.uint16)
        return array_to_image(out, "16UC1", header)
    raise ImageConversionError(f"depth encoding must be 32FC1 or 16UC1, got {encoding!r}")


def image_to_depth(msg: Image, *, topic: str | None = None) -> np.ndarray:
    """Depth Image -> float32 metres (``16UC1`` 0 -> NaN)."""
    from freeomnimvs_ros.ros.image_conversion import image_to_array

    if msg.encoding == "32FC1":
        return np.array(image_to_array(msg, topic=topic), dtype=np.float32)
    if msg.encoding in ("16UC1", "mono16"):
        mm = image_to_array(msg, topic=topic)
        return np.where(mm > 0, mm.astype(np.float32) * 1e-3, np.float32(np.nan))
    where = f"{topic}: " if topic else ""
    raise ImageConversionError(f"{where}not a depth encoding: {msg.encoding!r}")
