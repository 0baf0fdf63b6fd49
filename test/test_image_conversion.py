"""sensor_msgs/Image (and CompressedImage) <-> numpy: round trips, padding, endianness, errors, zero-copy."""

from __future__ import annotations

import array
import sys

import numpy as np
import pytest
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from freeomnimvs_ros.ros.depth_io import depth_to_image, image_to_depth
from freeomnimvs_ros.ros.image_conversion import (
    BAYER_ENCODINGS,
    ENCODINGS,
    ImageConversionError,
    array_to_compressed,
    array_to_image,
    compressed_to_array,
    image_to_array,
    image_to_gray,
    preview_jpeg,
    to_gray,
)

RNG = np.random.default_rng(0)
H, W = 5, 7


def _sample(encoding: str) -> np.ndarray:
    """An RGB(A)/mono array suitable for ``encoding``."""
    enc = ENCODINGS[encoding]
    shape = (H, W) if enc.channels == 1 else (H, W, enc.channels)
    if enc.dtype == np.float32:
        return RNG.standard_normal(shape).astype(np.float32)
    return RNG.integers(0, np.iinfo(enc.dtype).max, shape, endpoint=True).astype(enc.dtype)


def _raw(encoding: str, stored: np.ndarray, step: int, bigendian: bool) -> Image:
    """Build an Image by hand from an array in *stored* channel order, rows padded to ``step``."""
    dt = stored.dtype.newbyteorder(">" if bigendian else "<")
    rows = np.ascontiguousarray(stored.astype(dt)).reshape(stored.shape[0], -1).view(np.uint8)
    buf = np.full((stored.shape[0], step), 0xAB, np.uint8)  # padding bytes are garbage on purpose
    buf[:, : rows.shape[1]] = rows
    return Image(height=stored.shape[0], width=stored.shape[1], encoding=encoding,
                 is_bigendian=int(bigendian), step=step, data=buf.tobytes())


@pytest.mark.parametrize("encoding", sorted(ENCODINGS))
def test_round_trip_every_encoding(encoding: str) -> None:
    a = _sample(encoding)
    header = Header(frame_id="cam0")
    header.stamp.sec = 12
    msg = array_to_image(a, encoding, header)
    enc = ENCODINGS[encoding]
    assert isinstance(msg, Image)
    assert (msg.height, msg.width, msg.encoding) == (H, W, encoding)
    assert msg.step == W * enc.bytes_per_pixel
    assert len(msg.data) == msg.step * H
    assert msg.is_bigendian == int(sys.byteorder == "big" and enc.dtype.itemsize > 1)
    assert msg.header.frame_id == "cam0" and msg.header.stamp.sec == 12
    other = array_to_image(a, encoding, header, frame_id="cam9")
    assert (other.header.frame_id, other.header.stamp.sec) == ("cam9", 12)
    assert header.frame_id == "cam0" and msg.header.frame_id == "cam0"  # a shared header stays as it was
    back = image_to_array(msg)
    expected = a[..., :3] if enc.channels == 4 else a
    assert back.dtype == enc.dtype and back.shape == expected.shape
    np.testing.assert_array_equal(back, expected)
    if enc.channels == 4:
        np.testing.assert_array_equal(image_to_array(msg, keep_alpha=True), a)


def test_channel_order_in_the_message_bytes() -> None:
    rgb = np.zeros((1, 2, 3), np.uint8)
    rgb[0, 0] = (10, 20, 30)
    rgb[0, 1] = (40, 50, 60)
    assert list(array_to_image(rgb, "rgb8").data) == [10, 20, 30, 40, 50, 60]
    assert list(array_to_image(rgb, "bgr8").data) == [30, 20, 10, 60, 50, 40]
    rgba = np.concatenate([rgb, np.full((1, 2, 1), 99, np.uint8)], axis=2)
    assert list(array_to_image(rgba, "bgra8").data) == [30, 20, 10, 99, 60, 50, 40, 99]
    # and decoding a hand-made bgr8 message gives RGB
    msg = Image(height=1, width=1, encoding="bgr8", step=3, data=bytes([1, 2, 3]))
    assert image_to_array(msg).tolist() == [[[3, 2, 1]]]


@pytest.mark.parametrize("encoding", sorted(ENCODINGS))
def test_padded_step_is_a_zero_copy_view(encoding: str) -> None:
    a = _sample(encoding)
    enc = ENCODINGS[encoding]
    stored = a if enc.order in ("gray", "rgb", "rgba") else a[..., list((2, 1, 0, 3)[: enc.channels])]
    step = W * enc.bytes_per_pixel + 13  # odd padding: rows are not even aligned
    msg = _raw(encoding, stored, step, bigendian=sys.byteorder == "big")
    out = image_to_array(msg)
    expected = a[..., :3] if enc.channels == 4 else a
    np.testing.assert_array_equal(out, expected)
    assert np.shares_memory(out, np.frombuffer(msg.data, np.uint8))
    owned = image_to_array(msg, copy=True)
    np.testing.assert_array_equal(owned, expected)
    assert owned.flags.c_contiguous and not np.shares_memory(owned, np.frombuffer(msg.data, np.uint8))


@pytest.mark.parametrize("encoding", ["mono16", "16UC1", "32FC1"])
def test_foreign_byte_order_is_swapped(encoding: str) -> None:
    a = _sample(encoding)
    foreign_big = sys.byteorder == "little"
    msg = _raw(encoding, a, W * a.itemsize + 2, bigendian=foreign_big)
    out = image_to_array(msg)
    assert out.dtype == ENCODINGS[encoding].dtype and out.dtype.isnative
    np.testing.assert_array_equal(out, a)


def test_big_endian_mono16_known_bytes() -> None:
    msg = Image(height=1, width=2, encoding="mono16", is_bigendian=1, step=4,
                data=bytes([0x01, 0x02, 0xFF, 0x00]))
    assert image_to_array(msg).tolist() == [[0x0102, 0xFF00]]
    msg.is_bigendian = 0
    assert image_to_array(msg).tolist() == [[0x0201, 0x00FF]]


def test_mono8_ignores_is_bigendian_and_is_zero_copy() -> None:
    a = _sample("mono8")
    msg = array_to_image(a, "mono8")
    msg.is_bigendian = 1
    out = image_to_array(msg)
    np.testing.assert_array_equal(out, a)
    assert np.shares_memory(out, np.frombuffer(msg.data, np.uint8))


def test_array_to_image_is_compact_copy_and_accepts_views() -> None:
    big = _sample("rgb8")
    view = big[:, ::2]  # non-contiguous input
    msg = array_to_image(view, "rgb8")
    assert isinstance(msg.data, array.array) and msg.data.typecode == "B"
    assert msg.step == view.shape[1] * 3
    np.testing.assert_array_equal(image_to_array(msg), view)
    assert not np.shares_memory(np.frombuffer(msg.data, np.uint8), big)
    # (H, W, 1) mono and foreign-order input are accepted
    m = _sample("mono16")
    msg = array_to_image(m.astype(m.dtype.newbyteorder())[:, :, None], "mono16")
    np.testing.assert_array_equal(image_to_array(msg), m)


def _bad(**overrides) -> Image:
    fields = dict(height=2, width=3, encoding="mono16", is_bigendian=0, step=6, data=bytes(12))
    fields.update(overrides)
    return Image(**fields)


@pytest.mark.parametrize(
    "overrides, words",
    [
        (dict(encoding="yuv422"), ["yuv422", "unsupported"]),
        (dict(encoding=""), ["unsupported"]),
        (dict(data=b""), ["empty"]),
        (dict(data=bytes(11)), ["11 bytes", "12"]),
        (dict(data=bytes(13)), ["13 bytes", "12"]),
        (dict(step=5, data=bytes(10)), ["step 5", "6"]),
        (dict(width=0, step=0, data=b""), ["zero size", "0x2"]),
        (dict(height=0, data=b""), ["zero size", "3x0"]),
    ],
)
def test_bad_messages_raise_named_errors(overrides: dict, words: list[str]) -> None:
    with pytest.raises(ImageConversionError) as info:
        image_to_array(_bad(**overrides), topic="/cam1/image_raw")
    text = str(info.value)
    assert text.startswith("/cam1/image_raw: ")
    for word in words:
        assert word in text
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    "arr, encoding, word",
    [
        (np.zeros((2, 3), np.float64), "32FC1", "float32"),
        (np.zeros((2, 3), np.uint16), "mono8", "uint8"),
        (np.zeros((2, 3, 3), np.uint8), "mono8", "shape"),
        (np.zeros((2, 3), np.uint8), "rgb8", "shape"),
        (np.zeros((2, 3, 3), np.uint8), "rgba8", "shape"),
        (np.zeros((0, 3), np.uint8), "mono8", "zero-size"),
        (np.zeros((2, 3), np.uint8), "jpeg", "jpeg"),
    ],
)
def test_bad_arrays_raise_named_errors(arr: np.ndarray, encoding: str, word: str) -> None:
    with pytest.raises(ImageConversionError, match=word):
        array_to_image(arr, encoding)


def test_to_gray() -> None:
    rgb = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255], [10, 20, 30]]],
                   np.uint8)
    expected = np.rint(rgb.astype(np.float64) @ [0.299, 0.587, 0.114])
    gray = to_gray(rgb)
    assert gray.dtype == np.uint8 and gray.shape == (1, 5)
    assert np.abs(gray.astype(int) - expected).max() <= 1
    assert gray[0, 3] == 255  # white stays white exactly
    f = to_gray(rgb.astype(np.float32) / 255)
    assert f.dtype == np.float32
    np.testing.assert_allclose(f * 255, expected, atol=0.51)
    mono = _sample("mono8")
    assert to_gray(mono) is mono
    # image_to_gray on a bgr8 message equals the gray of its RGB
    msg = array_to_image(rgb, "bgr8")
    np.testing.assert_array_equal(image_to_gray(msg), gray)
    with pytest.raises(ImageConversionError):
        to_gray(np.zeros((2, 2, 2), np.uint8))


def _smooth_rgb(h: int, w: int, dtype: type) -> np.ndarray:
    """A smooth colour image whose channels differ (red across, blue down): a wrong Bayer pattern shows."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    unit = np.stack([0.1 + 0.8 * xx / w, np.full_like(xx, 0.5), 0.9 - 0.8 * yy / h], -1)
    return np.round(unit * np.iinfo(dtype).max).astype(dtype)


def _mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """A Bayer mosaic by the ROS definition: ``pattern`` is the top-left 2x2 block in row order."""
    out = np.empty(rgb.shape[:2], rgb.dtype)
    for (dy, dx), colour in zip([(0, 0), (0, 1), (1, 0), (1, 1)], pattern):
        out[dy::2, dx::2] = rgb[dy::2, dx::2, "rgb".index(colour)]
    return out


@pytest.mark.parametrize("encoding", sorted(BAYER_ENCODINGS))
def test_bayer_mosaic_is_demosaiced_to_gray(encoding: str) -> None:
    """Each pattern against its ROS definition, 8 and 16 bit, padded rows, either byte order."""
    pattern = encoding.split("_")[1][:4]
    dtype = BAYER_ENCODINGS[encoding].dtype
    rgb = _smooth_rgb(32, 40, dtype.type)
    truth = to_gray(rgb).astype(np.float64)
    scale = np.iinfo(dtype).max / 255.0
    for bigendian in ((False, True) if dtype.itemsize > 1 else (False,)):
        msg = _raw(encoding, _mosaic(rgb, pattern), 40 * dtype.itemsize + 6, bigendian=bigendian)
        gray = image_to_array(msg)
        assert gray.shape == (32, 40) and gray.dtype == dtype and gray.dtype.isnative
        error = np.abs(gray.astype(np.float64) - truth)[2:-2, 2:-2] / scale  # in 8-bit grey levels
        assert error.mean() < 0.6, (encoding, bigendian, error.mean())
        np.testing.assert_array_equal(image_to_gray(msg), gray)
    # the other patterns' reading of this mosaic is visibly wrong: the test tells them apart
    for other in ("rggb", "bggr", "gbrg", "grbg"):
        if other != pattern:
            wrong = image_to_array(_raw(encoding.replace(pattern, other), _mosaic(rgb, pattern), 40 * dtype.itemsize,
                                        bigendian=False))
            assert (np.abs(wrong.astype(np.float64) - truth)[2:-2, 2:-2] / scale).mean() > 5


def test_bayer_is_read_only_and_needs_2x2() -> None:
    with pytest.raises(ImageConversionError, match="Bayer mosaics are read .* not written"):
        array_to_image(np.zeros((4, 4), np.uint8), "bayer_rggb8")
    with pytest.raises(ImageConversionError, match="needs at least 2x2"):
        image_to_array(Image(height=1, width=4, encoding="bayer_grbg8", step=4, data=bytes(4)))
    with pytest.raises(ImageConversionError, match="bayer_rggb16"):  # listed among the supported ones
        image_to_array(Image(height=1, width=1, encoding="bayer_rggb12", step=2, data=bytes(2)))


def test_depth_image_32fc1_and_16uc1() -> None:
    d = np.array([[1.0, np.nan, np.inf], [0.0015, 70.0, 2.5]], np.float32)
    msg = depth_to_image(d, Header(frame_id="rig"))
    assert msg.encoding == "32FC1" and msg.step == 12
    back = image_to_depth(msg)
    np.testing.assert_array_equal(back, d)  # NaN/inf preserved (assert_array_equal: NaN == NaN)
    msg16 = depth_to_image(d, encoding="16UC1")
    assert image_to_array(msg16).tolist() == [[1000, 0, 0], [2, 0, 2500]]
    mm = image_to_depth(msg16)
    assert np.isnan(mm[0, 1]) and mm[1, 2] == pytest.approx(2.5)
    with pytest.raises(ImageConversionError):
        depth_to_image(d, encoding="mono8")
    with pytest.raises(ImageConversionError):
        depth_to_image(np.zeros((2, 2), np.uint16))


# ------------------------------------------------------------ CompressedImage


@pytest.mark.parametrize("kind", ["mono8", "mono16", "rgb"])
def test_compressed_png_round_trip_is_lossless(kind: str) -> None:
    rng = np.random.default_rng(3)
    if kind == "mono8":
        a = rng.integers(0, 256, (7, 9), dtype=np.uint8)
    elif kind == "mono16":
        a = rng.integers(0, 65536, (7, 9), dtype=np.uint16)
    else:
        a = rng.integers(0, 256, (7, 9, 3), dtype=np.uint8)
        a[0, 0] = (255, 0, 0)  # pure red: catches a BGR/RGB swap
    msg = array_to_compressed(a, "png")
    encoding = {"mono8": "mono8", "mono16": "mono16", "rgb": "bgr8"}[kind]  # OpenCV decodes colour as BGR
    assert msg.format == f"{encoding}; png compressed {encoding}"
    out = compressed_to_array(msg.format, msg.data)
    assert out.dtype == a.dtype and out.shape == a.shape
    np.testing.assert_array_equal(out, a)
    if kind == "rgb":
        assert tuple(out[0, 0]) == (255, 0, 0)


def test_compressed_jpeg_decodes_close_and_in_rgb_order() -> None:
    a = np.zeros((16, 16, 3), dtype=np.uint8)
    a[..., 0] = 200  # red
    a[..., 2] = 30
    msg = array_to_compressed(a, "jpeg", jpeg_quality=95)
    assert msg.format == "bgr8; jpeg compressed bgr8"
    out = compressed_to_array(msg.format, bytes(msg.data))  # bytes, as well as array('B')
    assert out.shape == (16, 16, 3)
    assert np.abs(out.astype(int) - a.astype(int)).max() <= 4
    grey = compressed_to_array("mono8; jpeg compressed mono8", array_to_compressed(a[..., 0], "jpeg").data)
    assert grey.shape == (16, 16) and abs(int(grey.mean()) - 200) <= 2


@pytest.mark.parametrize(
    ("fmt", "data", "words"),
    [
        ("jpeg", b"", ["empty data", "/cam1"]),
        ("jpeg", b"\xff\xd8 not really a jpeg", ["cannot decode", "a JPEG without a readable frame header", "/cam1"]),
        ("jpeg", b"\x00\x01 not an image", ["cannot decode", "not a JPEG, PNG or TIFF image", "/cam1"]),
        ("tiff", b"II*\x00\x08\x00\x00\x00\x00\x00", ["a TIFF without a readable ImageWidth", "/cam1"]),
        ("png", b"\x89PNG\r\n\x1a\n truncated", ["cannot decode", "not a readable PNG image", "/cam1"]),
        ("16UC1; compressedDepth png", b"\x00" * 20, ["compressedDepth", "/cam1"]),
    ],
)
def test_bad_compressed_payloads_raise_named_errors(fmt: str, data: bytes, words: list[str]) -> None:
    with pytest.raises(ImageConversionError) as err:
        compressed_to_array(fmt, data, topic="/cam1")
    for word in words:
        assert word in str(err.value)


def _tiff(image: np.ndarray, order: str, size_type: int) -> bytes:
    """An uncompressed one-strip grey TIFF written by hand: byte ``order`` "little" (II) or "big"
    (MM), ImageWidth and ImageLength as SHORT (3) or LONG (4) fields."""
    height, width = image.shape
    bits = image.dtype.itemsize * 8
    pixels = image.astype(image.dtype.newbyteorder("<" if order == "little" else ">")).tobytes()
    entries = [(256, size_type, width), (257, size_type, height), (258, 3, bits), (259, 3, 1), (262, 3, 1),
               (273, 4, 0), (277, 3, 1), (278, 4, height), (279, 4, len(pixels))]  # 273: offset, set below
    ifd_size = 2 + 12 * len(entries) + 4
    entries[5] = (273, 4, 8 + ifd_size)  # the pixels follow the directory

    def value(kind: int, v: int) -> bytes:  # a SHORT fills the first two of the entry's four value bytes
        return v.to_bytes(2, order) + b"\x00\x00" if kind == 3 else v.to_bytes(4, order)

    out = (b"II*\x00" if order == "little" else b"MM\x00*") + (8).to_bytes(4, order) + len(entries).to_bytes(2, order)
    for tag, kind, v in entries:
        out += tag.to_bytes(2, order) + kind.to_bytes(2, order) + (1).to_bytes(4, order) + value(kind, v)
    return out + bytes(4) + pixels


@pytest.mark.parametrize(("order", "size_type", "dtype"),
                         [("little", 3, np.uint8), ("big", 4, np.uint8), ("big", 3, np.uint16), ("little", 4, np.uint16)])
def test_tiff_payloads_decode_and_a_huge_claim_is_refused(order: str, size_type: int, dtype, monkeypatch) -> None:
    """image_transport's compressed plugin also writes TIFF: decoded (8- and 16-bit grey, either byte
    order), its size read from the first image directory, a huge claim refused before decoding."""
    from freeomnimvs_ros.ros.image_conversion import compressed_image_size

    image = (np.arange(7 * 11).reshape(7, 11) * (700 if dtype == np.uint16 else 3)).astype(dtype)
    data = _tiff(image, order, size_type)
    assert compressed_image_size(np.frombuffer(data, np.uint8)) == (7, 11)
    out = compressed_to_array(f"mono{image.dtype.itemsize * 8}; tiff compressed", data, topic="/cam1")
    assert out.dtype == dtype
    np.testing.assert_array_equal(out, image)
    huge = bytearray(data)  # ImageWidth and ImageLength (the first two entries) claim 60000 each
    nbytes = 2 if size_type == 3 else 4
    for value_at in (10 + 8, 10 + 12 + 8):
        huge[value_at:value_at + nbytes] = (60000).to_bytes(nbytes, order)
    import cv2

    def must_not_decode(*args):
        raise AssertionError("decoded despite the header")

    monkeypatch.setattr(cv2, "imdecode", must_not_decode)
    with pytest.raises(ImageConversionError, match="claims 60000 x 60000 pixels.*not decoded"):
        compressed_to_array("mono8; tiff compressed", bytes(huge), topic="/cam1")


def test_a_colour_tiff_from_opencv_decodes_and_other_image_formats_are_refused(monkeypatch) -> None:
    """OpenCV (as image_transport) writes its own TIFF layout: decoded as RGB. A BMP, which OpenCV
    would decode too, is no image_transport format and is refused without being decoded."""
    import cv2

    rgb = np.zeros((9, 13, 3), np.uint8)
    rgb[..., 0], rgb[..., 2] = 200, 40
    ok, tiff = cv2.imencode(".tiff", np.ascontiguousarray(rgb[..., ::-1]))
    assert ok
    np.testing.assert_array_equal(compressed_to_array("bgr8; tiff compressed bgr8", tiff.tobytes()), rgb)
    ok, bmp = cv2.imencode(".bmp", rgb)
    assert ok

    def must_not_decode(*args):
        raise AssertionError("a BMP was decoded")

    monkeypatch.setattr(cv2, "imdecode", must_not_decode)
    with pytest.raises(ImageConversionError, match=r"not a JPEG, PNG or TIFF image \(it starts with b'BM"):
        compressed_to_array("bgr8; jpeg compressed bgr8", bmp.tobytes(), topic="/cam1")


def _with_claimed_size(codec: str, height: int, width: int) -> bytes:
    """A small real image whose header claims another size (a corrupt or hostile message)."""
    data = bytearray(array_to_compressed(np.zeros((8, 8), np.uint8), codec).data)
    if codec == "png":  # IHDR: width, height as 4-byte big-endian from byte 16
        data[16:20], data[20:24] = width.to_bytes(4, "big"), height.to_bytes(4, "big")
    else:  # the SOF0 segment: FF C0, length, precision, then height and width (2 bytes each)
        sof = bytes(data).index(b"\xff\xc0")
        data[sof + 5:sof + 7], data[sof + 7:sof + 9] = height.to_bytes(2, "big"), width.to_bytes(2, "big")
    return bytes(data)


@pytest.mark.parametrize("codec", ["png", "jpeg"])
def test_compressed_header_size_is_read_and_a_huge_claim_refused_before_decoding(codec: str, monkeypatch) -> None:
    """A header claiming 60000 x 60000 (PNG) or 65535 x 65535 (JPEG) pixels made OpenCV raise its own
    cv2.error (not a ValueError) or, just under its cap, allocate gigabytes: refused from the header."""
    from freeomnimvs_ros.ros.image_conversion import compressed_image_size

    real = np.frombuffer(array_to_compressed(np.zeros((37, 53, 3), np.uint8), codec).data, np.uint8)
    assert compressed_image_size(real) == (37, 53)
    side = 60000 if codec == "png" else 65535
    huge = _with_claimed_size(codec, side, side)
    assert compressed_image_size(np.frombuffer(huge, np.uint8)) == (side, side)
    import cv2

    def must_not_decode(*args):
        raise AssertionError("decoded despite the header")

    monkeypatch.setattr(cv2, "imdecode", must_not_decode)
    with pytest.raises(ImageConversionError, match=f"claims {side} x {side} pixels.*not decoded"):
        compressed_to_array(f"mono8; {codec} compressed mono8", huge, topic="/cam1")


def test_a_jpeg_frame_header_after_large_app_segments_is_still_read(monkeypatch) -> None:
    """An EXIF thumbnail or ICC profile can put the frame header far past the first 64 KiB: the
    size is still read from it (a huge claim refused), and the preview path still taken."""
    from freeomnimvs_ros.ros.image_conversion import compressed_image_size

    def with_app_segments(jpeg: bytes) -> bytes:
        app = b"\xff\xe1" + (65533).to_bytes(2, "big") + bytes(65531)  # APP1 at its longest, twice
        return jpeg[:2] + app + app + jpeg[2:]

    image = np.full((40, 56), 120, np.uint8)
    padded = with_app_segments(bytes(array_to_compressed(image, "jpeg").data))
    assert len(padded) > 2 * 65536 and compressed_image_size(np.frombuffer(padded, np.uint8)) == (40, 56)
    previewed = preview_jpeg("mono8; jpeg compressed mono8", padded)
    assert previewed is not None and previewed[1].shape == (10, 14, 3)
    np.testing.assert_array_equal(compressed_to_array("jpeg", padded), image)
    huge = with_app_segments(_with_claimed_size("jpeg", 65535, 65535))
    import cv2

    def must_not_decode(*args):
        raise AssertionError("decoded despite the header")

    monkeypatch.setattr(cv2, "imdecode", must_not_decode)
    with pytest.raises(ImageConversionError, match="claims 65535 x 65535 pixels.*not decoded"):
        compressed_to_array("mono8; jpeg compressed mono8", huge, topic="/cam1")
    # a header the search gives up on (4096 fill bytes before it) is refused, not decoded unchecked
    filled = padded[:2] + b"\xff" * 5000 + padded[2:]
    with pytest.raises(ImageConversionError, match="/cam1: cannot decode .*: a JPEG without a readable frame header "
                                                   "in its first 4096 segments"):
        compressed_to_array("jpeg", filled, topic="/cam1")
    with pytest.raises(ImageConversionError, match="a JPEG without a readable frame header"):
        preview_jpeg("jpeg", b"\xff\xd8\x00garbage")


def test_opencv_decoder_errors_become_image_conversion_errors(monkeypatch) -> None:
    import cv2

    def refuses(*args):
        raise cv2.error("imdecode_: pixels <= CV_IO_MAX_IMAGE_PIXELS")

    monkeypatch.setattr(cv2, "imdecode", refuses)
    data = array_to_compressed(np.zeros((8, 8), np.uint8), "png").data
    with pytest.raises(ImageConversionError, match="/cam1.*cannot decode.*CV_IO_MAX_IMAGE_PIXELS"):
        compressed_to_array("mono8; png compressed mono8", data, topic="/cam1")


@pytest.mark.parametrize("channels", [1, 3])
def test_jpeg_preview_is_a_quarter_and_its_deferred_decode_is_the_full_decode(channels: int) -> None:
    """The node judges a JPEG on a 1/4 preview and decodes it in full only when its set runs: the
    deferred decode must give exactly what decoding at once gives, and the preview the same brightness."""
    import cv2

    rng = np.random.default_rng(1)
    noise = rng.integers(0, 256, (101, 83, 3), dtype=np.uint8)
    image = cv2.GaussianBlur(noise, (0, 0), 3.0)
    image = image[..., 0].copy() if channels == 1 else image
    msg = array_to_compressed(image, "jpeg")
    previewed = preview_jpeg(msg.format, msg.data, topic="/cam1")
    assert previewed is not None
    deferred, preview = previewed
    assert (deferred.height, deferred.width, deferred.topic) == (101, 83, "/cam1")
    assert preview.shape == (26, 21, 3) and preview.dtype == np.uint8  # ceil(101 / 4), ceil(83 / 4)
    full = deferred.decode()
    np.testing.assert_array_equal(full, compressed_to_array(msg.format, msg.data))
    assert abs(float(preview.mean()) - float(full.mean())) < 1.0


def test_jpeg_preview_leaves_other_payloads_to_the_full_decoder_and_refuses_bad_ones() -> None:
    image = np.full((16, 24), 90, np.uint8)
    png = array_to_compressed(image, "png")
    assert preview_jpeg(png.format, png.data) is None  # PNG: no cheap preview, decoded in full
    jpeg = array_to_compressed(image, "jpeg")
    assert preview_jpeg("bayer_rggb8; jpeg compressed ", jpeg.data) is None  # demosaiced: in full
    twelve_bit = bytearray(jpeg.data)
    twelve_bit[bytes(twelve_bit).index(b"\xff\xc0") + 4] = 12  # the frame header's sample precision
    assert preview_jpeg(jpeg.format, bytes(twelve_bit)) is None  # an 8-bit preview would hide its range
    with pytest.raises(ImageConversionError, match="/cam1.*cannot decode"):
        preview_jpeg("jpeg", bytes(jpeg.data)[:2] + b"\xff\xc0\x00\x11\x08\x00\x10\x00\x18" + b"\x00" * 40,
                     topic="/cam1")
    with pytest.raises(ImageConversionError, match="claims 65535 x 65535 pixels.*not decoded"):
        preview_jpeg("jpeg", _with_claimed_size("jpeg", 65535, 65535), topic="/cam1")
    with pytest.raises(ImageConversionError, match="compressedDepth"):
        preview_jpeg("16UC1; compressedDepth png", jpeg.data)


def test_array_to_compressed_rejects_what_it_cannot_encode() -> None:
    with pytest.raises(ImageConversionError, match="png or jpeg"):
        array_to_compressed(np.zeros((4, 4), np.uint8), "webp")
    with pytest.raises(ImageConversionError, match="use png"):
        array_to_compressed(np.zeros((4, 4), np.uint16), "jpeg")
    with pytest.raises(ImageConversionError, match="compressed images need"):
        array_to_compressed(np.zeros((4, 4), np.float32), "png")


@pytest.mark.parametrize("encoding", ["bayer_rggb8", "bayer_gbrg16"])
def test_compressed_bayer_is_demosaiced_like_the_raw_transport(encoding: str) -> None:
    """image_transport compresses a Bayer image_raw as a grey PNG with format "bayer_...; png
    compressed ": the node must see the same grey image as from the raw transport, not the mosaic."""
    import cv2

    pattern = encoding.split("_")[1][:4]
    dtype = BAYER_ENCODINGS[encoding].dtype
    mosaic = _mosaic(_smooth_rgb(32, 40, dtype.type), pattern)
    ok, png = cv2.imencode(".png", mosaic)
    assert ok
    gray = compressed_to_array(f"{encoding}; png compressed ", png.reshape(-1))
    raw = image_to_array(_raw(encoding, mosaic, 40 * dtype.itemsize, bigendian=False))
    assert gray.dtype == dtype
    np.testing.assert_array_equal(gray, raw)
    assert not np.array_equal(compressed_to_array("mono8; png compressed ", png.reshape(-1)), raw)


def test_raw_data_is_counted_in_bytes_whatever_its_item_size() -> None:
    """rosbags hands numpy arrays; a uint16 buffer of a mono16 image is its bytes, not its items."""
    from freeomnimvs_ros.ros.image_conversion import raw_to_array

    image = np.arange(12, dtype=np.uint16).reshape(3, 4)
    for data in (image.tobytes(), image.reshape(-1), memoryview(image.reshape(-1))):
        out = raw_to_array("mono16", 3, 4, 8, sys.byteorder == "big", data)
        np.testing.assert_array_equal(out, image)
    with pytest.raises(ImageConversionError, match="not a byte buffer"):
        raw_to_array("mono8", 1, 2, 2, False, [1, 2])
