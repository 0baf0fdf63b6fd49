"""Frames per minute of the synthetic data generator (render only, single-threaded).

    python benchmarks/bench_synth.py [--frames 8] [--sizes 384x400 768x800] [--scenes things indoor outdoor]

One frame = 4 fisheye images through the packaged Sunny rig + the 320 x 640
ERP ground truth (the time to write PNG/TIFF files is measured separately).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported: one core

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

from freeomnimvs_ros.core.config import SynthConfig  # noqa: E402
from freeomnimvs_ros.core.data.omnimvs import write_sample  # noqa: E402
from freeomnimvs_ros.core.data.synth.render import SynthRenderer  # noqa: E402
from freeomnimvs_ros.core.geometry import default_rig_path, load_rig  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--sizes", nargs="+", default=["384x400", "768x800"])
    ap.add_argument("--scenes", nargs="+", default=["things", "indoor", "outdoor"])
    ap.add_argument("--supersample", type=int, default=1)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    rig = load_rig(default_rig_path())
    print(f"{'size':>9} {'scene':>8} {'render s/frame':>15} {'write s/frame':>14} {'frames/min':>11}")
    for size in args.sizes:
        h, w = (int(v) for v in size.split("x"))
        for scene in args.scenes:
            cfg = SynthConfig(scene=scene, image_height=h, image_width=w, supersample=args.supersample)
            renderer = SynthRenderer(rig, cfg)
            renderer.render(0, 0)  # warm-up: photo textures, caches
            t_render = t_write = 0.0
            with tempfile.TemporaryDirectory() as tmp:
                for i in range(1, args.frames + 1):
                    t0 = time.perf_counter()
                    frame = renderer.render(0, i)
                    t1 = time.perf_counter()
                    write_sample(tmp, i, frame.images, frame.invdepth)
                    t2 = time.perf_counter()
                    t_render += t1 - t0
                    t_write += t2 - t1
            n = args.frames
            fpm = 60.0 * n / (t_render + t_write)
            print(f"{size:>9} {scene:>8} {t_render / n:>15.2f} {t_write / n:>14.3f} {fpm:>11.1f}", flush=True)


if __name__ == "__main__":
    main()
