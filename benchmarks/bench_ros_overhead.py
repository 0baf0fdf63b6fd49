"""Cost of the ROS-side pieces: image conversion and decoding, depth Image, depth filters, PointCloud2, sync.

Run: ``/work/venv/bin/python benchmarks/bench_ros_overhead.py [--runs N]``.
Prints the median (and p90) wall time in milliseconds over N runs; no rclpy
node is started (message objects only).
"""

from __future__ import annotations

import argparse
import array
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout
from sensor_msgs.msg import Image

from freeomnimvs_ros.core.config import ErpConfig, model_preset
from freeomnimvs_ros.core.output_filter import filter_depth
from freeomnimvs_ros.ros.depth_io import depth_to_image
from freeomnimvs_ros.ros.image_conversion import (
    array_to_image,
    compressed_to_array,
    encode_compressed,
    image_to_array,
    image_to_gray,
    preview_jpeg,
)
from freeomnimvs_ros.ros.pointcloud import erp_depth_to_pointcloud2, erp_depth_to_points
from freeomnimvs_ros.ros.sync import ApproximateTimeSync


def _time(fn: Callable[[], object], runs: int) -> tuple[float, float]:
    fn()  # warm-up (caches, allocations)
    samples = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    samples.sort()
    return samples[len(samples) // 2] * 1e3, samples[int(len(samples) * 0.9)] * 1e3


def _padded(msg: Image, pad: int) -> Image:
    rows = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.step)
    buf = np.zeros((msg.height, msg.step + pad), np.uint8)
    buf[:, : msg.step] = rows
    out = Image(height=msg.height, width=msg.width, encoding=msg.encoding, step=msg.step + pad)
    out.data = array.array("B", buf.tobytes())
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=50)
    runs = parser.parse_args().runs
    rng = np.random.default_rng(0)
    rows: list[tuple[str, float, float]] = []

    def bench(name: str, fn: Callable[[], object]) -> None:
        rows.append((name, *_time(fn, runs)))

    mono = rng.integers(0, 256, (384, 400), dtype=np.uint8)
    rgb = rng.integers(0, 256, (768, 800, 3), dtype=np.uint8)
    mono_msgs = [array_to_image(mono, "mono8") for _ in range(4)]
    rgb_msgs = [array_to_image(rgb, "rgb8") for _ in range(4)]
    bgr_msgs = [array_to_image(rgb, "bgr8") for _ in range(4)]
    mono_pad = [_padded(m, 112) for m in mono_msgs]
    rgb_pad = [_padded(m, 64) for m in rgb_msgs]

    bench("4x image_to_array mono8 384x400 (view)", lambda: [image_to_array(m) for m in mono_msgs])
    bench("4x image_to_array mono8 384x400 padded (view)",
          lambda: [image_to_array(m) for m in mono_pad])
    bench("4x image_to_array mono8 384x400 padded copy=True",
          lambda: [image_to_array(m, copy=True) for m in mono_pad])
    bench("4x image_to_array rgb8 768x800 (view)", lambda: [image_to_array(m) for m in rgb_msgs])
    bench("4x image_to_array rgb8 768x800 padded copy=True",
          lambda: [image_to_array(m, copy=True) for m in rgb_pad])
    bench("4x image_to_gray rgb8 768x800", lambda: [image_to_gray(m) for m in rgb_msgs])
    bench("4x image_to_gray rgb8 768x800 padded", lambda: [image_to_gray(m) for m in rgb_pad])
    bench("4x image_to_gray bgr8 768x800", lambda: [image_to_gray(m) for m in bgr_msgs])
    bayer_msgs = [array_to_image(rgb[:, :, 1].copy(), "mono8") for _ in range(4)]
    for m in bayer_msgs:  # a raw driver stream: the mosaic's bytes as they come
        m.encoding = "bayer_rggb8"
    bench("4x image_to_array bayer_rggb8 768x800 (demosaiced to grey)",
          lambda: [image_to_array(m) for m in bayer_msgs])
    bench("4x array_to_image mono8 384x400", lambda: [array_to_image(mono, "mono8") for _ in range(4)])
    bench("4x array_to_image rgb8 768x800", lambda: [array_to_image(rgb, "rgb8") for _ in range(4)])

    # CompressedImage input (image_transport: compressed): decoding is the cost. Smooth,
    # camera-like content (blurred noise); white noise would not compress at all.
    import cv2

    for label, image in (("mono8", mono), ("rgb8", rgb)):
        big = cv2.resize(image, (800, 768)) if image.shape[:2] != (768, 800) else image
        smooth = cv2.GaussianBlur(big, (0, 0), 2.0)
        for codec in ("jpeg", "png"):
            fmt, data = encode_compressed(smooth, codec)
            bench(f"4x compressed_to_array {codec} {label} 768x800 ({data.size // 1024} KiB)",
                  lambda fmt=fmt, data=data: [compressed_to_array(fmt, data) for _ in range(4)])
        # what depth_node's image callbacks do with JPEG: a 1/4 preview for the health checks (the
        # full decode waits until a set is run, once per output, not per camera frame)
        fmt, data = encode_compressed(smooth, "jpeg")
        bench(f"4x preview_jpeg {label} 768x800 (callbacks; full decode deferred)",
              lambda fmt=fmt, data=data: [preview_jpeg(fmt, data) for _ in range(4)])

    # How to fill msg.data (rclpy 7.1.6 stores array('B')), 768x800x3 bytes.
    plain, checked = Image(), Image(check_fields=True)
    bench("msg.data = arr.tobytes()", lambda: setattr(plain, "data", rgb.tobytes()))
    bench("msg.data = memoryview(arr) (iterates!)",
          lambda: setattr(plain, "data", memoryview(rgb[:8].reshape(-1))))  # 8 rows only

    def frombytes(msg: Image) -> None:
        buf = array.array("B")
        buf.frombytes(rgb)
        msg.data = buf

    bench("msg.data = array('B').frombytes(arr)", lambda: frombytes(plain))
    bench("  same, Image(check_fields=True) (used)", lambda: frombytes(checked))

    for label, erp in (("paper", model_preset("paper").erp), ("cpu default", ErpConfig())):
        h, w = erp.height, erp.width
        depth = rng.uniform(0.5, 40.0, (h, w)).astype(np.float32)
        depth[: h // 8] = np.inf  # some sky
        inten = rng.uniform(0, 1, (h, w)).astype(np.float32)
        tag = f"{label} {h}x{w}"
        bench(f"depth_to_image 32FC1 {tag}", lambda: depth_to_image(depth))
        bench(f"depth_to_image 16UC1 {tag}", lambda: depth_to_image(depth, encoding="16UC1"))
        bench(f"erp_depth_to_points organized {tag}",
              lambda: erp_depth_to_points(depth, erp, organized=True))
        bench(f"PointCloud2 organized {tag}",
              lambda: erp_depth_to_pointcloud2(depth, erp, intensity=inten, organized=True))
        bench(f"PointCloud2 dense {tag}",
              lambda: erp_depth_to_pointcloud2(depth, erp, intensity=inten, organized=False))
        bench(f"PointCloud2 organized stride 2 {tag}",
              lambda: erp_depth_to_pointcloud2(depth, erp, intensity=inten, stride=2))
        invdepth = np.float32(1.0) / depth
        bench(f"filter_depth max_depth_ratio 2.0 {tag}",
              lambda: filter_depth(depth, invdepth, inten, 1.65, max_depth_ratio=2.0))
        bench(f"filter_depth min_confidence 0.75 + max_depth_ratio 2.0 {tag}",
              lambda: filter_depth(depth, invdepth, inten, 1.65, min_confidence=0.75, max_depth_ratio=2.0))

    sync = ApproximateTimeSync(4, slop_s=0.005, queue_size=10)
    counter = iter(range(10**9))

    def one_frame() -> None:
        k = next(counter)
        for cam in (1, 0, 3, 2):
            sync.add(cam, (1000 + k // 30, (k % 30) * 33_333_333 + cam * 1000), k)

    bench("sync: 4x add() = one matched set", one_frame)
    assert sync.matched >= runs

    width = max(len(r[0]) for r in rows)
    print(f"{'operation':<{width}}  median ms    p90 ms   (runs={runs})")
    for name, med, p90 in rows:
        print(f"{name:<{width}}  {med:9.3f}  {p90:8.3f}")


if __name__ == "__main__":
    main()
