"""``sensor_msgs/Image`` (and ``CompressedImage``) <-> numpy, without cv_bridge.

Conventions
-----------
* Single-channel encodings (``mono8``, ``8UC1``, ``mono16``, ``16UC1``,
  ``32FC1``) come out as ``(H, W)`` arrays of ``uint8`` / ``uint16`` /
  ``float32``.
* **Colour always comes out as RGB**: ``rgb8``, ``bgr8``, ``rgba8`` and
  ``bgra8`` give an ``(H, W, 3)`` ``uint8`` array in R, G, B order (alpha is
  dropped; ``keep_alpha=True`` gives ``(H, W, 4)`` RGBA). Symmetrically,
  :func:`array_to_image` takes RGB(A) arrays and writes them in the channel
  order of the requested encoding.
* **Bayer mosaics** (``bayer_rggb8``, ``bayer_bggr8``, ``bayer_gbrg8``,
  ``bayer_grbg8`` and their 16-bit forms), as machine-vision camera drivers
  publish on ``image_raw``, come out demosaiced to ``(H, W)`` grey of the same
  dtype: OpenCV's Bayer-to-grey, BT.601 weights, what ``image_proc`` publishes
  as ``image_mono``. They are read only (:func:`array_to_image` refuses them),
  and the result is a decoded copy.
* :func:`image_to_array` is zero-copy whenever it can be: the result is a
  (possibly strided, possibly read-write) view of ``msg.data``, also for
  padded rows (``step > width * bytes_per_pixel``), for ``bgr8`` (a view with
  a negative channel stride) and for alpha dropping. A copy is made only
  to byte-swap multi-byte data whose ``is_bigendian`` differs from the host,
  and for ``bgra8`` with ``keep_alpha=True``. Pass ``copy=True`` to get an
  owned, C-contiguous array (e.g. to keep it after the message is gone or to
  modify it without touching the message).
* :func:`array_to_image` writes a compact message (``step = width * bpp``),
  in host byte order (``is_bigendian = 0`` on little-endian hosts), with one
  copy of the pixels into ``msg.data``.

* :func:`compressed_to_array` decodes a ``sensor_msgs/CompressedImage``
  (JPEG/PNG, as image_transport's ``compressed`` plugin publishes it) to the
  same layouts (a decoded, owned array); :func:`encode_compressed` / :func:`array_to_compressed` encode.
  :func:`preview_jpeg` checks a JPEG and gives a 1/4-size preview, its full decode deferred
  (:class:`DeferredJpeg`).

Bad input raises :class:`ImageConversionError` (a ``ValueError``) whose
message names the problem (encoding, size, step, data length) and the
topic when one is given.
"""

from __future__ import annotations

import array
import sys
from dataclasses import dataclass

from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # rclpy messages are imported lazily: raw_to_array serves rosbags messages too
    from sensor_msgs.msg import CompressedImage, Image
    from std_msgs.msg import Header

__all__ = [
    "BAYER_ENCODINGS",
    "DeferredJpeg",
    "ENCODINGS",
    "JPEG_PREVIEW_SCALE",
    "ImageConversionError",
    "array_to_compressed",
    "array_to_image",
    "compressed_to_array",
    "encode_compressed",
    "image_to_array",
    "image_to_gray",
    "preview_jpeg",
    "raw_to_array",
    "scale_to_white_level",
    "to_gray",
]

_HOST_BIG_ENDIAN = sys.byteorder == "big"


class ImageConversionError(ValueError):
    """An image message or array cannot be converted (encoding, size, step, data)."""


@dataclass(frozen=True)
class _Encoding:
    dtype: np.dtype  # native-order element type
    channels: int
    order: str  # "gray" or a permutation of "rgb"/"rgba"
    bayer_code: str | None = None  # a Bayer mosaic: the cv2 constant that demosaics it to grey

    @property
    def bytes_per_pixel(self) -> int:
        return self.dtype.itemsize * self.channels


ENCODINGS: dict[str, _Encoding] = {
    "mono8": _Encoding(np.dtype(np.uint8), 1, "gray"),
    "8UC1": _Encoding(np.dtype(np.uint8), 1, "gray"),
    "mono16": _Encoding(np.dtype(np.uint16), 1, "gray"),
    "16UC1": _Encoding(np.dtype(np.uint16), 1, "gray"),
    "32FC1": _Encoding(np.dtype(np.float32), 1, "gray"),
    "rgb8": _Encoding(np.dtype(np.uint8), 3, "rgb"),
    "bgr8": _Encoding(np.dtype(np.uint8), 3, "bgr"),
    "rgba8": _Encoding(np.dtype(np.uint8), 4, "rgba"),
    "bgra8": _Encoding(np.dtype(np.uint8), 4, "bgra"),
}
"""Supported encodings (names as in ``sensor_msgs/image_encodings``), read and written."""


def _bayer(dtype: type, code: str) -> _Encoding:
    return _Encoding(np.dtype(dtype), 1, "gray", code)


# ROS names a Bayer pattern by its top-left 2x2 block in row order (rggb: R G / G B); OpenCV names
# the same mosaic by the second row's second and third pixels, so ROS rggb is OpenCV's BayerBG.
# (test_image_conversion checks each against a mosaic built from its ROS definition.)
BAYER_ENCODINGS: dict[str, _Encoding] = {
    f"bayer_{pattern}{bits}": _bayer(np.uint8 if bits == 8 else np.uint16, f"COLOR_Bayer{code}2GRAY")
    for pattern, code in (("rggb", "BG"), ("bggr", "RG"), ("gbrg", "GR"), ("grbg", "GB"))
    for bits in (8, 16)
}
"""Bayer mosaics: read only, demosaiced to grey."""

# Index of R, G, B (and A) inside the stored pixel, per channel order.
_RGB_INDEX = {"rgb": (0, 1, 2), "bgr": (2, 1, 0), "rgba": (0, 1, 2, 3), "bgra": (2, 1, 0, 3)}


def _where(topic: str | None) -> str:
    return f"{topic}: " if topic else ""


def _encoding(name: str, topic: str | None) -> _Encoding:
    enc = ENCODINGS.get(name) or BAYER_ENCODINGS.get(name)
    if enc is None:
        raise ImageConversionError(
            f"{_where(topic)}unsupported image encoding {name!r}; "
            f"supported: {', '.join([*ENCODINGS, *BAYER_ENCODINGS])}"
        )
    return enc


def image_to_array(
    msg: Image, *, topic: str | None = None, copy: bool = False, keep_alpha: bool = False
) -> np.ndarray:
    """Pixels of ``msg`` as numpy: ``(H, W)`` mono/depth/demosaiced Bayer, ``(H, W, 3)`` RGB.

    Zero-copy view of ``msg.data`` where possible (see the module docstring);
    ``copy=True`` returns an owned C-contiguous array. ``keep_alpha=True``
    returns ``(H, W, 4)`` RGBA for ``rgba8``/``bgra8``.
    """
    return raw_to_array(
        msg.encoding, msg.height, msg.width, msg.step, msg.is_bigendian, msg.data,
        topic=topic, copy=copy, keep_alpha=keep_alpha,
    )


def raw_to_array(
    encoding: str,
    height: int,
    width: int,
    step: int,
    is_bigendian: int | bool,
    data: Any,
    *,
    topic: str | None = None,
    copy: bool = False,
    keep_alpha: bool = False,
) -> np.ndarray:
    """:func:`image_to_array` on the raw ``sensor_msgs/Image`` fields (any message class).

    ``data`` is anything with the buffer protocol (``array('B')``, ``bytes``, a
    ``uint8`` numpy array as in ``rosbags`` messages). Same checks, same views.
    """
    enc = _encoding(encoding, topic)
    height, width, step = int(height), int(width), int(step)
    where = _where(topic)
    if height <= 0 or width <= 0:
        raise ImageConversionError(f"{where}{encoding} image has zero size {width}x{height}")
    bpp = enc.bytes_per_pixel
    if step < width * bpp:
        raise ImageConversionError(
            f"{where}{encoding} image {width}x{height}: step {step} < width * {bpp} bytes "
            f"per pixel = {width * bpp}"
        )
    try:
        nbytes = memoryview(data).nbytes  # bytes, array('B'), numpy: the byte count, whatever the item size
    except TypeError:
        raise ImageConversionError(f"{where}{encoding} image data is not a byte buffer "
                                   f"({type(data).__name__})") from None
    if nbytes == 0:
        raise ImageConversionError(f"{where}{encoding} image {width}x{height} has empty data")
    if nbytes != step * height:
        raise ImageConversionError(
            f"{where}{encoding} image {width}x{height}, step {step}: data has {nbytes} bytes, "
            f"expected step * height = {step * height}"
        )
    dtype = enc.dtype
    swap = dtype.itemsize > 1 and bool(is_bigendian) != _HOST_BIG_ENDIAN
    if swap:
        dtype = dtype.newbyteorder()
    item = dtype.itemsize
    # A strided view straight onto the message buffer: rows are `step` bytes
    # apart, the padding at the end of each row is simply never addressed.
    shape: tuple[int, ...] = (height, width, enc.channels)
    out = np.ndarray(shape, dtype=dtype, buffer=data, strides=(step, bpp, item))
    if enc.bayer_code is not None:
        return _demosaic_to_gray(out[:, :, 0], enc, f"{where}{encoding}")
    if enc.order == "gray":
        out = out[:, :, 0]
    else:
        index = _RGB_INDEX[enc.order]
        if not keep_alpha:
            index = index[:3]
        if index == (2, 1, 0):
            out = out[:, :, 2::-1]  # a view with a negative channel stride
        elif index == tuple(range(len(index))):
            out = out[:, :, : len(index)]  # a view (drops alpha if asked)
        else:
            out = out[:, :, list(index)]  # fancy index: a copy (bgra8 + keep_alpha)
    if swap:
        return out.astype(enc.dtype, order="C")  # the only byte-swapping copy
    if copy and out.base is not None:
        return np.array(out, order="C", copy=True)
    return out


def _demosaic_to_gray(mosaic: np.ndarray, enc: _Encoding, what: str) -> np.ndarray:
    """A Bayer mosaic view (any byte order, any row stride) -> owned native ``(H, W)`` grey."""
    if min(mosaic.shape) < 2:
        raise ImageConversionError(f"{what} image {mosaic.shape[1]}x{mosaic.shape[0]}: a Bayer mosaic "
                                   "needs at least 2x2 pixels")
    import cv2

    return cv2.cvtColor(mosaic.astype(enc.dtype, order="C"), getattr(cv2, enc.bayer_code))


def scale_to_white_level(image: np.ndarray, white_level: int) -> np.ndarray:
    """A ``uint16`` image whose full white is ``white_level`` (4095 for 12-bit data) on the full 16-bit
    range, clipped there; other dtypes, and ``white_level`` 0, unchanged."""
    if not white_level or image.dtype != np.uint16:
        return image
    scaled = np.minimum(image, white_level).astype(np.uint32) * 65535 // white_level
    return scaled.astype(np.uint16)


def array_to_image(
    array_: np.ndarray,
    encoding: str,
    header: Header | None = None,
    *,
    frame_id: str | None = None,
) -> Image:
    """Build an ``Image`` from ``array_`` (``(H, W)`` or ``(H, W, 1)`` mono, RGB(A) colour).

    The dtype must match the encoding exactly (``uint8`` for ``mono8``/
    ``8UC1``/colour, ``uint16`` for ``mono16``/``16UC1``, ``float32`` for
    ``32FC1``): nothing is cast silently. Colour input is RGB (``rgb8``,
    ``bgr8``) or RGBA (``rgba8``, ``bgra8``). The message is compact
    (``step = width * bpp``) and in host byte order.
    """
    enc = _encoding(encoding, None)
    if enc.bayer_code is not None:
        raise ImageConversionError(
            f"encoding {encoding}: Bayer mosaics are read (demosaiced to grey), not written; "
            "write mono8/mono16 or rgb8")
    a = np.asarray(array_)
    if a.dtype.newbyteorder("=") != enc.dtype:
        raise ImageConversionError(f"encoding {encoding} needs dtype {enc.dtype}, got {a.dtype}")
    if not a.dtype.isnative:
        a = a.astype(enc.dtype)  # foreign byte order -> host order
    if enc.channels == 1 and a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    expected = "(H, W)" if enc.channels == 1 else f"(H, W, {enc.channels})"
    if (enc.channels == 1 and a.ndim != 2) or (
        enc.channels > 1 and (a.ndim != 3 or a.shape[2] != enc.channels)
    ):
        raise ImageConversionError(f"encoding {encoding} needs shape {expected}, got {a.shape}")
    height, width = a.shape[:2]
    if height == 0 or width == 0:
        raise ImageConversionError(f"encoding {encoding}: zero-size array {a.shape}")
    if enc.order not in ("gray", "rgb", "rgba"):
        a = a[:, :, list(_RGB_INDEX[enc.order])]  # RGB(A) -> stored order (gather == inverse)
    a = np.ascontiguousarray(a)
    from sensor_msgs.msg import Image

    msg = Image(check_fields=True)  # a checked message keeps an array('B') as-is (no 2nd copy)
    if header is not None:
        msg.header = header
    if frame_id is not None:  # a new header: the caller's, shared between messages, stays as it was
        msg.header = type(msg.header)(stamp=msg.header.stamp, frame_id=frame_id)
    msg.height = height
    msg.width = width
    msg.encoding = encoding
    msg.is_bigendian = int(_HOST_BIG_ENDIAN and enc.dtype.itemsize > 1)
    msg.step = width * enc.bytes_per_pixel
    msg.data = _as_byte_array(a)
    return msg


MAX_COMPRESSED_PIXELS = 1 << 26  # 64 Mpx (8192 x 8192): far above any fisheye, far below what would exhaust RAM


def compressed_image_size(buf: np.ndarray) -> tuple[int, int] | None:
    """(height, width) from a PNG's IHDR, a JPEG's frame header or a TIFF's first image directory,
    without decoding; None if not found.

    Read before decoding so that a corrupt or hostile header (a PNG claiming 60000 x 60000 pixels)
    is refused instead of allocating gigabytes.
    """
    return _header_size(_head(buf))


def _head(buf: np.ndarray) -> memoryview:
    """The payload as bytes without a copy: a JPEG's frame header may come after any amount of EXIF
    thumbnail or ICC profile, so the search for it may not stop at a fixed number of bytes."""
    return memoryview(np.ascontiguousarray(buf)).cast("B")


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_TIFF_SIGNATURES = {b"II*\x00": "little", b"MM\x00*": "big"}  # classic TIFF; BigTIFF is not image_transport's


def _codec(head: bytes | memoryview) -> str | None:
    """``"jpeg"``, ``"png"`` or ``"tiff"`` from a payload's signature (image_transport's compressed
    formats), or None for anything else."""
    if head[:2] == b"\xff\xd8":
        return "jpeg"
    if head[:8] == _PNG_SIGNATURE:
        return "png"
    return "tiff" if bytes(head[:4]) in _TIFF_SIGNATURES else None


def _header_size(head: bytes | memoryview) -> tuple[int, int] | None:
    """:func:`compressed_image_size` of a payload's first bytes."""
    codec = _codec(head)
    if codec == "png":
        if len(head) >= 24 and head[12:16] == b"IHDR":
            return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")
        return None
    if codec == "tiff":
        return _tiff_size(head)
    frame = _jpeg_frame_header(head)
    return None if frame is None else frame[1:]


_TIFF_SHORT, _TIFF_LONG = 3, 4  # the two field types TIFF allows for ImageWidth (256) and ImageLength (257)


def _tiff_size(data: bytes | memoryview) -> tuple[int, int] | None:
    """(height, width) from the ImageLength and ImageWidth fields of a TIFF's first image file
    directory (the page OpenCV decodes); None if the directory or either field is not there."""
    order = _TIFF_SIGNATURES[bytes(data[:4])]
    if len(data) < 8:
        return None
    ifd = int.from_bytes(data[4:8], order)
    if ifd < 8 or ifd + 2 > len(data):
        return None
    fields: dict[int, int] = {}
    count = int.from_bytes(data[ifd:ifd + 2], order)
    for entry in range(ifd + 2, min(ifd + 2 + 12 * count, len(data) - 11), 12):  # 12-byte entries
        tag, kind = int.from_bytes(data[entry:entry + 2], order), int.from_bytes(data[entry + 2:entry + 4], order)
        if tag in (256, 257) and kind in (_TIFF_SHORT, _TIFF_LONG):
            # one value, held in the entry itself (a SHORT in the first two of its four bytes)
            nbytes = 2 if kind == _TIFF_SHORT else 4
            fields[tag] = int.from_bytes(data[entry + 8:entry + 8 + nbytes], order)
    return (fields[257], fields[256]) if 256 in fields and 257 in fields else None


_JPEG_MAX_SEGMENTS = 4096  # before the frame header; real files have tens (a hostile one: not searched on)


def _jpeg_frame_header(data: bytes | memoryview) -> tuple[int, int, int] | None:
    """(sample precision in bits, height, width) from a JPEG's start-of-frame segment; None if not found."""
    if data[:2] != b"\xff\xd8":
        return None
    pos, segments = 2, 0
    while pos + 4 <= len(data) and segments < _JPEG_MAX_SEGMENTS:  # FF <marker> <length, 2 bytes big-endian> ...
        segments += 1
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # no length
            pos += 2
            continue
        length = int.from_bytes(data[pos + 2:pos + 4], "big")
        # start of frame: SOF0..SOF15 except DHT (C4), JPG (C8) and DAC (CC)
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC) and pos + 9 <= len(data):
            return (data[pos + 4], int.from_bytes(data[pos + 5:pos + 7], "big"),
                    int.from_bytes(data[pos + 7:pos + 9], "big"))
        if marker == 0xDA:  # start of scan before any frame header
            return None
        pos += 2 + length
    return None


def _checked_payload(fmt: str, data: Any, topic: str | None) -> tuple[np.ndarray, memoryview]:
    """A CompressedImage payload as ``uint8`` (no copy) and its first bytes (the headers), refused
    when it is no camera image or its header claims more than :data:`MAX_COMPRESSED_PIXELS`."""
    if "compresseddepth" in str(fmt).lower():
        raise ImageConversionError(
            f"{_where(topic)}format {fmt!r} is a compressedDepth image, not a camera image"
        )
    try:
        buf = np.frombuffer(data, dtype=np.uint8)  # array('B') (rclpy), bytes, ndarray (rosbags): no copy
    except TypeError:
        buf = np.asarray(data, dtype=np.uint8).reshape(-1)
    if buf.size == 0:
        raise ImageConversionError(f"{_where(topic)}empty data in a CompressedImage (format {fmt!r})")
    head = _head(buf)
    codec = _codec(head)
    if codec is None:  # OpenCV would decode BMP, WebP, ... too, beyond the size cap's reach
        raise ImageConversionError(
            f"{_where(topic)}cannot decode {buf.size} bytes of CompressedImage data (format {fmt!r}): "
            f"not a JPEG, PNG or TIFF image (it starts with {bytes(head[:4])!r})"
        )
    size = _header_size(head)
    if size is None and codec == "jpeg":  # unreadable, or hiding its size from the cap below
        raise ImageConversionError(
            f"{_where(topic)}cannot decode CompressedImage data (format {fmt!r}): a JPEG without a readable frame "
            f"header in its first {_JPEG_MAX_SEGMENTS} segments, not decoded"
        )
    if size is None and codec == "tiff":
        raise ImageConversionError(
            f"{_where(topic)}cannot decode CompressedImage data (format {fmt!r}): a TIFF without a readable "
            "ImageWidth and ImageLength in its first image directory, not decoded"
        )
    if size is not None and size[0] * size[1] > MAX_COMPRESSED_PIXELS:
        raise ImageConversionError(
            f"{_where(topic)}CompressedImage header claims {size[1]} x {size[0]} pixels (format {fmt!r}): "
            f"over {MAX_COMPRESSED_PIXELS} pixels, not decoded"
        )
    return buf, head


def _source_encoding(fmt: str) -> str:
    """The encoding image_transport compressed from (``"bayer_rggb8; png compressed "`` -> ``bayer_rggb8``)."""
    return str(fmt).partition(";")[0].strip().lower() if ";" in str(fmt) else ""


def compressed_to_array(fmt: str, data: Any, *, topic: str | None = None) -> np.ndarray:
    """Decode a ``sensor_msgs/CompressedImage`` payload (JPEG, PNG or TIFF: image_transport's
    ``compressed`` formats), same layout as :func:`image_to_array`.

    Grey images come out as ``(H, W)`` ``uint8`` (or ``uint16`` for 16-bit PNG or TIFF),
    colour as ``(H, W, 3)`` ``uint8`` **RGB** (alpha dropped). ``fmt`` is the
    message's ``format`` (image_transport writes e.g. ``"bgr8; jpeg compressed
    bgr8"``); the codec is recognised from the data itself. A Bayer mosaic
    (``"bayer_rggb8; png compressed "``: image_transport compresses a Bayer
    ``image_raw`` as a grey image) is demosaiced to grey, as the raw transport
    does. ``compressedDepth`` payloads (a depth image with its own header) are
    refused: they are not camera images.
    """
    buf, head = _checked_payload(fmt, data, topic)
    import cv2

    try:
        decoded = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    except cv2.error as exc:  # not a ValueError: OpenCV refuses some headers by raising
        raise ImageConversionError(
            f"{_where(topic)}cannot decode CompressedImage data (format {fmt!r}): {str(exc).strip()[-200:]}"
        ) from None
    if decoded is None:
        raise ImageConversionError(
            f"{_where(topic)}cannot decode {buf.size} bytes of CompressedImage data (format {fmt!r}): "
            f"not a readable {_codec(head).upper()} image"
        )
    if decoded.dtype not in (np.uint8, np.uint16):
        raise ImageConversionError(f"{_where(topic)}decoded image has unsupported dtype {decoded.dtype}")
    if decoded.ndim == 3 and decoded.shape[2] == 1:
        decoded = decoded[:, :, 0]
    source_encoding = _source_encoding(fmt)
    if source_encoding.startswith("bayer_") and decoded.ndim == 2:
        bits = 8 if decoded.dtype == np.uint8 else 16
        enc = BAYER_ENCODINGS.get(f"{source_encoding.rstrip('0123456789')}{bits}")
        if enc is None:
            raise ImageConversionError(f"{_where(topic)}unknown Bayer pattern in format {fmt!r}")
        return _demosaic_to_gray(decoded, enc, f"{_where(topic)}{source_encoding}")
    if decoded.ndim == 3:  # OpenCV decodes colour as BGR(A)
        if decoded.dtype != np.uint8:
            raise ImageConversionError(f"{_where(topic)}16-bit colour images are not supported")
        decoded = np.ascontiguousarray(decoded[:, :, 2::-1])
    return decoded


# libjpeg decodes at 1/4 size with a scaled inverse DCT and colour conversion: as many pixels as the
# health checks sample from a full image, and a saturated fisheye circle still reads as
# saturated (at 1/8, its edge's part-lit blocks are 4 % of the lit ones for a 768-pixel circle)
JPEG_PREVIEW_SCALE = 4


@dataclass(frozen=True, eq=False)  # identity, not the payload's bytes, tells two frames apart
class DeferredJpeg:
    """An 8-bit JPEG ``CompressedImage`` payload whose full-size decode waits until it is needed.

    The node judges every frame on a :func:`preview_jpeg` preview and decodes in full only the frames
    of the sets it runs the network on: at camera rates far above the output rate, most are never
    decoded.
    """

    fmt: str
    data: np.ndarray  # the payload, uint8 (a view of the message's buffer)
    height: int
    width: int
    topic: str | None = None

    def decode(self) -> np.ndarray:
        """The full image, exactly as :func:`compressed_to_array` gives it."""
        return compressed_to_array(self.fmt, self.data, topic=self.topic)


def preview_jpeg(fmt: str, data: Any, *, topic: str | None = None) -> tuple[DeferredJpeg, np.ndarray] | None:
    """For an 8-bit JPEG payload: its :class:`DeferredJpeg` and a preview at 1/:data:`JPEG_PREVIEW_SCALE`
    size (``(ceil(H/4), ceil(W/4), 3)`` ``uint8``, OpenCV's BGR order; each pixel about the mean of a
    4 x 4 block), for brightness checks: about a quarter of a colour image's full decode, 80 % of a
    grey one's (``benchmarks/bench_ros_overhead.py``).

    None for any other payload (PNG, a Bayer mosaic, 12-bit JPEG, a header not found), which
    :func:`compressed_to_array` decodes. Bad input raises :class:`ImageConversionError` as
    :func:`compressed_to_array` does: an undecodable payload is refused here, not when its set runs.
    """
    buf, head = _checked_payload(fmt, data, topic)
    frame = _jpeg_frame_header(head)
    # 12-bit JPEG: the preview would be 8-bit; a Bayer mosaic is demosaiced from the full image
    if frame is None or frame[0] != 8 or _source_encoding(fmt).startswith("bayer_"):
        return None
    import cv2

    try:
        # the flag that goes with JPEG_PREVIEW_SCALE; EXIF orientation ignored, as the full decode does
        preview = cv2.imdecode(buf, cv2.IMREAD_REDUCED_COLOR_4 | cv2.IMREAD_IGNORE_ORIENTATION)
    except cv2.error as exc:
        raise ImageConversionError(
            f"{_where(topic)}cannot decode CompressedImage data (format {fmt!r}): {str(exc).strip()[-200:]}"
        ) from None
    if preview is None:
        raise ImageConversionError(
            f"{_where(topic)}cannot decode {buf.size} bytes of CompressedImage data (format {fmt!r}): "
            "not a JPEG image"
        )
    _, height, width = frame
    scaled = (-(-height // JPEG_PREVIEW_SCALE), -(-width // JPEG_PREVIEW_SCALE))
    if preview.dtype != np.uint8 or preview.shape[:2] != scaled:
        return None  # not the 8-bit baseline case the preview stands for: decoded in full instead
    return DeferredJpeg(str(fmt), buf, height, width, topic), preview


def encode_compressed(array_: np.ndarray, codec: str = "png", *, jpeg_quality: int = 95) -> tuple[str, np.ndarray]:
    """Encode ``(H, W)`` grey or ``(H, W, 3)`` RGB ``uint8`` (grey ``uint16`` for PNG) as JPEG/PNG.

    Returns ``(format, data)``: image_transport's ``format`` string (e.g.
    ``"mono8; png compressed mono8"``) and the encoded bytes as ``uint8``.
    ``codec`` is ``png`` (lossless) or ``jpeg``. The inverse of :func:`compressed_to_array`.
    """
    if codec not in ("png", "jpeg"):
        raise ImageConversionError(f"codec must be png or jpeg, got {codec!r}")
    a = np.asarray(array_)
    if a.ndim == 2 and a.dtype in (np.uint8, np.uint16):
        encoding = "mono8" if a.dtype == np.uint8 else "mono16"
        if codec == "jpeg" and a.dtype != np.uint8:
            raise ImageConversionError("jpeg needs 8-bit images; use png for uint16")
        pixels = a
    elif a.ndim == 3 and a.shape[2] == 3 and a.dtype == np.uint8:
        encoding, pixels = "bgr8", a[:, :, ::-1]  # OpenCV encodes BGR
    else:
        raise ImageConversionError(
            f"compressed images need (H, W) uint8/uint16 or (H, W, 3) uint8, got {a.shape} {a.dtype}")
    import cv2

    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if codec == "jpeg" else []
    ok, encoded = cv2.imencode(".png" if codec == "png" else ".jpg", np.ascontiguousarray(pixels), params)
    if not ok:
        raise ImageConversionError(f"OpenCV could not encode a {a.shape} {a.dtype} image as {codec}")
    return f"{encoding}; {codec} compressed {encoding}", encoded.reshape(-1)


def array_to_compressed(
    array_: np.ndarray, codec: str = "png", header: Header | None = None, *, jpeg_quality: int = 95
) -> CompressedImage:
    """A ``sensor_msgs/CompressedImage`` of ``array_`` (see :func:`encode_compressed`)."""
    fmt, data = encode_compressed(array_, codec, jpeg_quality=jpeg_quality)
    from sensor_msgs.msg import CompressedImage

    msg = CompressedImage()
    if header is not None:
        msg.header = header
    msg.format = fmt
    msg.data = _as_byte_array(data)
    return msg


def _as_byte_array(a: np.ndarray) -> array.array:
    """One memcpy of a C-contiguous array into the ``array('B')`` rclpy stores."""
    out = array.array("B")
    out.frombytes(a.reshape(-1).view(np.uint8))
    return out


def to_gray(image: np.ndarray) -> np.ndarray:
    """Luminance of an RGB ``(H, W, 3)`` (or RGBA) image; ``(H, W)`` is returned as is.

    BT.601 weights (0.299, 0.587, 0.114), like OpenCV. The result keeps the
    input dtype: integers are rounded (8-bit uses exact fixed-point
    arithmetic), floats stay float.
    """
    a = np.asarray(image)
    if a.ndim == 2:
        return a
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ImageConversionError(f"to_gray needs (H, W) or (H, W, 3|4) RGB(A), got {a.shape}")
    r, g, b = a[..., 0], a[..., 1], a[..., 2]
    if a.dtype == np.uint8:
        # 77 + 150 + 29 = 256: exact in uint16, max 255 * 256 + 128 < 2**16.
        acc = np.multiply(r, 77, dtype=np.uint16)
        acc += np.multiply(g, 150, dtype=np.uint16)
        acc += np.multiply(b, 29, dtype=np.uint16)
        acc += 128
        acc >>= 8
        return acc.astype(np.uint8)
    if np.issubdtype(a.dtype, np.floating):
        out = np.multiply(r, 0.299, dtype=np.float32 if a.dtype.itemsize <= 4 else a.dtype)
        out += 0.587 * g
        out += 0.114 * b
        return out.astype(a.dtype, copy=False)
    if np.issubdtype(a.dtype, np.unsignedinteger):
        acc = np.multiply(r, 19595, dtype=np.uint64)  # 16.16 fixed point
        acc += np.multiply(g, 38470, dtype=np.uint64)
        acc += np.multiply(b, 7471, dtype=np.uint64)
        acc += 1 << 15
        acc >>= 16
        return acc.astype(a.dtype)
    raise ImageConversionError(f"to_gray: unsupported dtype {a.dtype}")


def image_to_gray(msg: Image, *, topic: str | None = None) -> np.ndarray:
    """``(H, W)`` grayscale of any supported image (mono as is, colour via :func:`to_gray`, Bayer
    demosaiced)."""
    return to_gray(image_to_array(msg, topic=topic))
