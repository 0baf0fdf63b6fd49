"""depth_node latency: ROS-side overhead per frame vs the network, and end-to-end latency.

Run: ``python benchmarks/bench_node_latency.py [--frames N] [--size HxW] [--threads T] [--precision auto|fp32|bf16]
[--transport raw|jpeg|png]``.

Starts the real node in-process (rclpy, MultiThreadedExecutor, localhost-only
discovery on a private domain) with the ``cpu`` preset (the packaged weights
when present, else ``checkpoint: none``: same network cost), publishes N
synchronised sets of four fisheye images (one set at a time, so nothing is
dropped as stale; camera i stamped ``--stamp-spread-ms`` times i later, as separate
drivers do) and prints medians (p90) in ms:

* ROS side: image callbacks of the set (conversion to numpy views, health
  checks, sync; with ``--transport jpeg|png`` CompressedImage input and its
  decoding: a JPEG's quarter-size preview in the callback, its full decode on
  the worker once the set runs), depth Image + PointCloud2 (+ confidence)
  packing, publish;
* model side: preprocessing (grey, resize) and the network (``DepthResult.latency_s``);
* end to end: from the arrival of the set's last image in the node to the
  publication of its outputs (node clock), and from the test publisher's
  ``publish`` of the last image to the reception of ``/omni/depth``.

The ROS-side overhead must stay below 10 % of the network time.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", "74")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

import numpy as np  # noqa: E402
import rclpy  # noqa: E402
import torch  # noqa: E402
from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CompressedImage, Image  # noqa: E402

from freeomnimvs_ros.core.config import PRECISIONS, SynthConfig  # noqa: E402
from freeomnimvs_ros.core.data.synth.render import SynthRenderer  # noqa: E402
from freeomnimvs_ros.core.geometry.rig import default_rig_path, load_rig  # noqa: E402
from freeomnimvs_ros.ros.depth_node import DepthNode  # noqa: E402
from freeomnimvs_ros.ros.image_conversion import array_to_compressed, array_to_image  # noqa: E402

WEIGHTS = Path(__file__).resolve().parents[1] / "freeomnimvs_ros" / "weights" / "freeomnimvs_cpu.pt"


def _stats(values: list[float]) -> tuple[float, float]:
    v = np.sort(np.asarray(values)) * 1e3
    return float(np.median(v)), float(v[min(len(v) - 1, int(0.9 * len(v)))])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=15)
    parser.add_argument("--size", default="384x400", help="fisheye image size HxW (Sunny: 768x800)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--cloud-stride", type=int, default=1)
    parser.add_argument("--precision", choices=PRECISIONS, default="auto", help="the node's precision parameter")
    parser.add_argument("--stamp-spread-ms", type=float, default=3.0,
                        help="camera i's stamp is i times this after camera 0's, as drivers that stamp their own "
                             "frames do (default 3 ms; within the 10 ms sync_slop)")
    parser.add_argument("--transport", choices=("raw", "jpeg", "png"), default="raw",
                        help="raw sensor_msgs/Image (default), or CompressedImage of that codec on <topic>/compressed "
                             "(the node's image_transport: compressed)")
    args = parser.parse_args()
    if not 0 <= args.stamp_spread_ms * 3 < 1000:  # four cameras' stamps within one second (nanosec < 1e9)
        parser.error(f"--stamp-spread-ms must be in [0, 333), got {args.stamp_spread_ms}")
    h, w = (int(v) for v in args.size.lower().split("x"))
    torch.set_num_threads(args.threads)

    rig = load_rig(default_rig_path())
    frame = SynthRenderer(rig, SynthConfig(image_height=h, image_width=w, gt_height=32, gt_width=64,
                                           texture_size=64, num_procedural=3, max_objects=16)).render(0, 0)
    checkpoint = "default" if WEIGHTS.is_file() else "none"
    rclpy.init()
    node = DepthNode(parameter_overrides=[
        Parameter("checkpoint", value=checkpoint), Parameter("torch_threads", value=args.threads),
        Parameter("precision", value=args.precision),
        Parameter("publish_confidence", value=True), Parameter("cloud_stride", value=args.cloud_stride),
        Parameter("camera_timeout", value=30.0),
        Parameter("image_transport", value="raw" if args.transport == "raw" else "compressed"),
    ])
    tester = rclpy.create_node("bench_tester")
    received: dict[int, float] = {}
    cond = threading.Condition()

    def on_depth(msg: Image) -> None:
        with cond:
            received[msg.header.stamp.sec] = time.monotonic()
            cond.notify_all()

    tester.create_subscription(Image, "/omni/depth", on_depth, 10)
    pubs = ([tester.create_publisher(Image, t, 10) for t in node.cfg.image_topics] if args.transport == "raw" else
            [tester.create_publisher(CompressedImage, f"{t}/compressed", 10) for t in node.cfg.image_topics])
    executor = MultiThreadedExecutor(num_threads=3)
    executor.add_node(node)
    executor.add_node(tester)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    time.sleep(1.0)
    client_e2e = []
    try:
        for k in range(args.frames + 2):  # 2 warm-up sets
            stamp = 100 + k
            msgs = []
            for i, img in enumerate(frame.images):
                a = img.copy()
                a[0, 0] = k % 256
                m = array_to_image(a, "mono8") if args.transport == "raw" else array_to_compressed(a, args.transport)
                m.header.stamp.sec = stamp
                m.header.stamp.nanosec = round(i * args.stamp_spread_ms * 1e6)  # the set's depth keeps .sec
                msgs.append(m)
            for pub, m in zip(pubs, msgs):
                pub.publish(m)
            sent = time.monotonic()
            with cond:
                if not cond.wait_for(lambda: stamp in received, timeout=60):
                    print(f"no output for set {k}", file=sys.stderr)
                    return 1
            if k >= 2:
                client_e2e.append(received[stamp] - sent)
            time.sleep(0.05)
        timings = list(node.timings)[2:]
    finally:
        executor.shutdown(timeout_sec=5)
        node.destroy_node()
        tester.destroy_node()
        rclpy.shutdown()

    def col(key: str) -> list[float]:
        return [t[key] for t in timings]

    ros_side = [t["callbacks_s"] + t["decode_s"] + t["pack_s"] + t["publish_s"] for t in timings]
    preprocess = [t["estimate_s"] - t["model_s"] for t in timings]
    rows = [
        ("4 image callbacks (convert, health, sync)", col("callbacks_s")),
        ("full decode of the set's JPEGs (worker)", col("decode_s")),
        ("pack depth + cloud + confidence", col("pack_s")),
        ("publish 3 outputs", col("publish_s")),
        ("= ROS-side overhead", ros_side),
        ("hand-off to the worker", col("queue_wait_s")),
        ("preprocess (grey, resize to model input)", preprocess),
        ("network (cpu preset)", col("model_s")),
        ("end to end: last arrival -> publish", col("end_to_end_s")),
        ("end to end: client publish -> depth received", client_e2e),
    ]
    cfg = node.estimator.model_cfg
    transport = "mono8" if args.transport == "raw" else f"mono8 as {args.transport} CompressedImage"
    print(f"depth_node latency, {len(timings)} sets, images {h}x{w} {transport}, model {cfg.preset} "
          f"(input {cfg.input_height}x{cfg.input_width}, ERP {cfg.erp.height}x{cfg.erp.width}, "
          f"{cfg.iterations} it, {node.estimator.precision}), checkpoint {checkpoint}, torch threads {args.threads}, "
          f"cloud stride {args.cloud_stride}")
    print(f"{'stage':48s} {'median ms':>10s} {'p90 ms':>9s}")
    for name, values in rows:
        med, p90 = _stats(values)
        print(f"{name:48s} {med:10.2f} {p90:9.2f}")
    ratio = np.median(ros_side) / np.median(col("model_s"))
    print(f"ROS-side overhead / network time: {100 * ratio:.2f} % (limit 10 %)")
    return 0 if ratio < 0.10 else 2


if __name__ == "__main__":
    sys.exit(main())
