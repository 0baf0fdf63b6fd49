"""Evaluate a checkpoint on OmniMVS-format datasets (``omni_evaluate``).

Prints the DESIGN.md section 5 table per dataset, writes ``metrics.json`` /
``metrics.csv`` and colour-mapped prediction / error ERP images of a few frames.
Ground truth is resampled (nearest) onto the model's ERP grid; errors are in the
192-bin index domain of each dataset's rig minimum depth.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np
import torch
from tqdm import tqdm

from .checkpoint import default_checkpoint_path
from .data.omnimvs import OmniMVSDataset
from .data.samples import ModelSampleSet
from .inference import DepthEstimator
from .metrics import METRIC_NAMES, MetricAccumulator, format_table, invdepth_to_index
from .visualize import colorize_error, colorize_invdepth, frame_panel  # noqa: F401  (re-exported)


def evaluate_dataset(
    estimator: DepthEstimator, root: str, split: str | None, out_dir: Path | None, num_images: int = 3,
    max_frames: int | None = None, show_progress: bool = True,
) -> dict[str, float]:
    dataset = OmniMVSDataset(root, split=split)
    samples = ModelSampleSet(dataset, estimator.model_cfg)
    estimator.set_rig(dataset.rig)
    acc = MetricAccumulator(min_depth=dataset.rig.min_depth)
    n = len(samples) if max_frames is None else min(max_frames, len(samples))
    for i in tqdm(range(n), desc=f"eval {Path(root).name}", disable=not show_progress):
        sample = samples.load(i)
        result = estimator.estimate(list(sample.images_u8))
        acc.update(result.invdepth, sample.invdepth, sample.eval_valid, sample.sky)
        if out_dir is not None and i < num_images:
            min_depth = dataset.rig.min_depth
            err = np.abs(invdepth_to_index(result.invdepth, min_depth) - invdepth_to_index(sample.invdepth, min_depth))
            panel = frame_panel(sample.images_u8, result.invdepth, sample.invdepth,
                                colorize_error(err, sample.eval_valid), 1.0 / min_depth)
            out_dir.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(out_dir / f"{Path(root).name}_{sample.frame:05d}.png"), panel)
    return acc.result()


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="omni_evaluate", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default="default", help="checkpoint path ('default': the packaged weights)")
    p.add_argument("--data", nargs="+", required=True, help="OmniMVS-format dataset folders (clean and -occ)")
    p.add_argument("--split", default="test", help="split of each dataset ('all' for every frame)")
    p.add_argument("--out", default="runs/eval", help="output folder for metrics.json/csv and images")
    p.add_argument("--images", type=int, default=3, help="frames per dataset rendered as pictures")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--iterations", type=int, default=None, help="override the recurrent iterations")
    p.add_argument("--topk", default="keep", help="override top-k (1|2|3|none)")
    p.add_argument("--device", default="auto")
    p.add_argument("--threads", type=int, default=None)
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    checkpoint = default_checkpoint_path() if args.checkpoint == "default" else args.checkpoint
    estimator = DepthEstimator(checkpoint=checkpoint, device=args.device)
    estimator.configure(iterations=args.iterations, topk=args.topk)
    out = Path(args.out)
    rows: dict[str, dict[str, float]] = {}
    for root in args.data:
        rows[Path(root).name] = evaluate_dataset(
            estimator, root, None if args.split == "all" else args.split, out / "images", args.images, args.max_frames
        )
    print(format_table(rows))
    out.mkdir(parents=True, exist_ok=True)
    meta: dict[str, Any] = {"checkpoint": str(checkpoint), "split": args.split, "model": estimator.model_cfg.preset}
    (out / "metrics.json").write_text(json.dumps({"meta": meta, "results": rows}, indent=2))
    with (out / "metrics.csv").open("w", newline="") as f:
        cols = [*METRIC_NAMES, "n_valid", "n_sky", "n_frames"]
        writer = csv.writer(f)
        writer.writerow(["dataset", *cols])
        for name, metrics in rows.items():
            writer.writerow([name, *[f"{metrics.get(c, float('nan')):.4f}" for c in cols]])
    print(f"wrote {out / 'metrics.json'}, {out / 'metrics.csv'} and images in {out / 'images'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
