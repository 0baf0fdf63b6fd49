"""Command line: render a synthetic OmniMVS-format dataset.

omni_synth --scene things --frames 100 --seed 0 \
    --size 384 400 --out /work/data_synth/synth_things [--occlusion] [--preview] [--resume] [--workers N]

--workers N renders in N processes (0: one per available CPU) with files byte-identical to
the default --workers 1 (in-process): each frame depends only on (seed, index).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

from ...config import SynthConfig
from ...geometry import default_rig_path, load_rig
from .preview import write_preview
from .render import SynthRenderer
from .writer import generate, resolve_workers


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="omni_synth", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", choices=["things", "indoor", "outdoor", "mixed"], default="things")
    p.add_argument("--frames", type=int, required=True, help="number of frames")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, nargs=2, metavar=("H", "W"), default=(384, 400), help="fisheye image size")
    p.add_argument("--out", required=True, help="dataset folder to write")
    p.add_argument("--rig", default=None, help="rig config.yaml (default: the packaged Sunny rig)")
    p.add_argument("--start-index", type=int, default=1, help="index of the first frame")
    p.add_argument("--split-name", default=None, help="record the frames under this name in splits.yaml")
    p.add_argument("--resume", action="store_true", help="skip frames already written completely")
    p.add_argument("--occlusion", action="store_true", help="also write an occluded copy (DESIGN.md section 6)")
    p.add_argument("--occlusion-out", default=None, help="folder of the occluded copy (default: OUT-occ)")
    p.add_argument("--occlusion-seed", type=int, default=0)
    p.add_argument("--preview", action="store_true", help="write OUT/preview.png of the first frame")
    p.add_argument("--rgb", action="store_true", help="RGB images instead of grayscale")
    p.add_argument("--supersample", type=int, default=None, help="s x s rays per pixel (default from SynthConfig)")
    p.add_argument("--gt-size", type=int, nargs=2, metavar=("H", "W"), default=None, help="GT ERP size (h = w/2)")
    p.add_argument("--no-noise", action="store_true", help="no sensor noise, vignetting or exposure jitter")
    p.add_argument("--workers", type=int, default=1,
                   help="render processes, one thread each (default 1: in-process; 0: one per available CPU)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def config_from_args(args: argparse.Namespace) -> SynthConfig:
    cfg = SynthConfig(scene=args.scene, image_height=args.size[0], image_width=args.size[1], rgb=args.rgb)
    if args.supersample is not None:
        cfg = dataclasses.replace(cfg, supersample=args.supersample)
    if args.gt_size is not None:
        cfg = dataclasses.replace(cfg, gt_height=args.gt_size[0], gt_width=args.gt_size[1])
    if args.no_noise:
        cfg = dataclasses.replace(cfg, noise_std=0.0, vignetting=0.0, exposure_jitter=0.0)
    return cfg


def main(argv: list[str] | None = None) -> int:
    """``omni_synth``: user mistakes (another recipe in --out, a missing --rig) are one line, exit 2."""
    from ...cli import run_cli
    from ...config import ConfigError

    # option checks raise ConfigError; a ValueError of the renderer is a bug and keeps its traceback
    return run_cli("omni_synth", _body, argv, option_errors=(ConfigError,))


def _body(argv: list[str] | None) -> int:
    from ...config import ConfigError

    args = build_parser().parse_args(argv)
    if args.frames < 1:
        raise ConfigError("--frames must be >= 1")
    if args.start_index < 0:
        raise ConfigError(f"--start-index must be >= 0, got {args.start_index}")
    if args.gt_size is not None and args.gt_size[1] != 2 * args.gt_size[0]:  # what the dataset's reader takes
        raise ConfigError(f"--gt-size H W: the ground truth is a full +-90 deg ERP, W = 2 x H; got {args.gt_size[0]} "
                          f"{args.gt_size[1]}")
    try:
        workers = resolve_workers(args.workers)
    except ValueError as exc:
        raise ConfigError(f"--workers: {exc} (0: one per available CPU)") from None
    occ = (args.occlusion_out or str(Path(args.out).resolve()) + "-occ") if args.occlusion else None
    if occ is not None and Path(occ).resolve() == Path(args.out).resolve():  # found before any frame is rendered
        raise ConfigError(f"--occlusion-out {occ} is --out itself: the occluded copy needs a folder of its own")
    cfg = config_from_args(args)
    rig = load_rig(args.rig or default_rig_path())
    renderer = SynthRenderer(rig, cfg)
    indices = list(range(args.start_index, args.start_index + args.frames))

    def progress(it):
        if args.quiet:
            return it
        from tqdm import tqdm

        return tqdm(it, total=len(indices), desc=f"synth {cfg.scene}", unit="frame")

    t0 = time.perf_counter()
    done = generate(renderer, args.out, args.seed, indices, resume=args.resume, split_name=args.split_name,
                    progress=progress, workers=workers)
    elapsed = time.perf_counter() - t0
    if done:
        procs = f", {min(workers, len(done))} workers" if workers > 1 and len(done) > 1 else ""
        print(f"rendered {len(done)} frames in {elapsed:.1f} s ({60 * len(done) / elapsed:.1f} frames/min{procs})"
              f" -> {args.out}")
    else:
        print(f"nothing to render: all {len(indices)} frames exist in {args.out}")
    if occ is not None:
        from ..corruption import corrupt_dataset

        corrupt_dataset(args.out, occ, indices=indices, seed=args.occlusion_seed)
        print(f"occluded copy -> {occ}")
    if args.preview:
        frame = renderer.render(args.seed, indices[0])
        path = write_preview(Path(args.out) / "preview.png", frame.images, frame.invdepth,
                             max_invdepth=1.0 / renderer.free)
        print(f"preview -> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
