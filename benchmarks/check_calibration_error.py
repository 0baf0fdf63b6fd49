"""How accurate the rig calibration must be: depth error when the network gets a wrong calibration.

    python benchmarks/check_calibration_error.py --data /work/data_synth/synth_things [--split test]
        [--max-frames 50] [--checkpoint PATH] [--kinds rotation translation center focal]
        [--cameras all one] [--levels ...] [--topk keep|1|2|3|none] [--fusion keep|mean] [--seed 0] [--threads 2]
        [--out calibration_error.png] [--json results.json]

The images and the ground truth come from the dataset's own calibration; the estimator is given a
calibration with one kind of error (the shipped weights by default, fp32):

- ``rotation``: each camera turned about a random axis by the given angle (degrees);
- ``translation``: each camera centre moved in a random direction (mm);
- ``center``: each principal point moved in a random image direction (pixels at the
  calibration's image size);
- ``focal``: each camera's image radius scaled by 1 +- the given share (%), the sign drawn at
  random (the fisheye's focal length).

``--cameras all`` puts the error on every camera, each with its own random direction; ``one`` on
camera 1 only (a camera knocked on its mount). Each camera's direction is drawn once per kind, so
the rows of a kind differ only in size.

Every row prints the *sweep shift*: how far the network's sampling points move in the wrong
cameras' images (mean over every in-view sample of the sweep, pixels at the calibration's image
size). That is the unit a calibration tool's reprojection error is given in, and it puts the four
kinds on one axis. Then the errors of the DESIGN.md section 5 table (192-bin index domain, model
grid). ``--out`` plots MAE and >3 against the sweep shift.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from freeomnimvs_ros.core.checkpoint import default_checkpoint_path
from freeomnimvs_ros.core.config import ModelConfig
from freeomnimvs_ros.core.data.omnimvs import OmniMVSDataset
from freeomnimvs_ros.core.evaluate import evaluate_dataset
from freeomnimvs_ros.core.geometry.camera import DoubleSphereCamera, EquidistantCamera, OcamCamera
from freeomnimvs_ros.core.geometry.perturb import KINDS, UNITS, perturbed_camera, perturbed_rig  # noqa: F401 (tests)
from freeomnimvs_ros.core.geometry.rig import RigCalibration
from freeomnimvs_ros.core.geometry.sweep import build_sweep_grid
from freeomnimvs_ros.core.inference import DepthEstimator

LEVELS = {
    "rotation": (0.05, 0.1, 0.2, 0.5, 1.0),
    "translation": (2.0, 5.0, 10.0, 20.0, 50.0),
    "center": (0.25, 0.5, 1.0, 2.0, 4.0),
    "focal": (0.1, 0.25, 0.5, 1.0, 2.0),
}
SHOWN = ("mae", "rmse", "bad1", "bad3", "pub_mae")


def sweep_shift_px(true_rig: RigCalibration, wrong_rig: RigCalibration, cfg: ModelConfig,
                   cameras: list[int]) -> float:
    """Mean distance (px at the rig's image size) between where the sweep of a ``cfg`` network samples
    the cameras ``cameras`` with the wrong calibration and with the true one, over samples in view
    in both; nan when there is none."""
    true_grid = build_sweep_grid(true_rig, cfg.sweep_erp, cfg.sweep_num_invdepth)
    wrong_grid = build_sweep_grid(wrong_rig, cfg.sweep_erp, cfg.sweep_num_invdepth)
    dists = []
    for v in cameras:
        cam = true_rig.cameras[v].camera
        size_xy = np.array([cam.width, cam.height], np.float64)
        px_true = (true_grid.grid[v] + 1) / 2 * size_xy - 0.5  # align_corners=False normalisation undone
        px_wrong = (wrong_grid.grid[v] + 1) / 2 * size_xy - 0.5
        both = true_grid.valid[v] & wrong_grid.valid[v]
        dists.append(np.linalg.norm(px_wrong - px_true, axis=-1)[both])
    dists = np.concatenate(dists)
    return float(dists.mean()) if dists.size else math.nan


def _plot(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = next(r for r in rows if r["kind"] == "none")
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, metric, label in ((axes[0], "mae", "MAE (192-bin index)"), (axes[1], "bad3", ">3 bins (%)")):
        for kind, colour in zip(KINDS, ("C0", "C1", "C2", "C3")):
            for cameras, style in (("all", "-o"), ("one", "--s")):
                sel = [r for r in rows if r["kind"] == kind and r["cameras"] == cameras]
                if sel:
                    label = f"{kind} ({'all cameras' if cameras == 'all' else 'one camera'})"
                    ax.plot([0.0] + [r["sweep_shift_px"] for r in sel], [base[metric]] + [r[metric] for r in sel],
                            style, color=colour, ms=4, label=label)
        ax.set_xscale("symlog", linthresh=0.1)
        ax.set_xlabel("sweep shift in the wrong cameras (px at the calibration's size)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"depth error against calibration error ({base['dataset']}, {base['frames']} frames)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="an OmniMVS-format folder with ground truth")
    p.add_argument("--split", default="test")
    p.add_argument("--max-frames", type=int, default=50)
    p.add_argument("--checkpoint", default="default", help="checkpoint path ('default': the packaged weights)")
    p.add_argument("--kinds", nargs="+", choices=KINDS, default=list(KINDS))
    p.add_argument("--cameras", nargs="+", choices=("all", "one"), default=["all", "one"],
                   help="the error on every camera, or on camera 1 only")
    p.add_argument("--levels", type=float, nargs="+", default=None,
                   help="sizes of the error, in each kind's unit (default: five per kind)")
    p.add_argument("--topk", default="keep", choices=("keep", "1", "2", "3", "none"),
                   help="the VCT's top-k at inference (keep: the checkpoint's): does the pair selection outvote "
                        "a wrong camera?")
    p.add_argument("--fusion", default="keep", choices=("keep", "mean"),
                   help="mean: the checkpoint's weights with a plain mean of the pair correlations instead of its "
                        "VCT, at inference only: does the VCT outvote a wrong camera better than a mean would?")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", default=None, help="write the plot here (PNG)")
    p.add_argument("--json", default=None, help="write every row here")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    dataset = OmniMVSDataset(args.data, split=args.split)
    true_rig = dataset.rig
    unmovable = sorted({c.camera.model_name for c in true_rig.cameras
                        if not isinstance(c.camera, (OcamCamera, EquidistantCamera, DoubleSphereCamera))})
    if unmovable and {"center", "focal"} & set(args.kinds):
        p.error(f"center and focal errors are not written for {', '.join(unmovable)} cameras ({args.data}): "
                "leave them out of --kinds")
    checkpoint = default_checkpoint_path() if args.checkpoint == "default" else args.checkpoint
    rng = np.random.default_rng(args.seed)
    directions = {kind: rng.normal(size=(true_rig.num_views, 3)) for kind in KINDS}
    directions = {k: d / np.linalg.norm(d, axis=1, keepdims=True) for k, d in directions.items()}
    name = Path(args.data).resolve().name
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as cache_dir:  # one sweep table per wrong rig: not the user's cache
        estimator = DepthEstimator(checkpoint=checkpoint, rig=true_rig, device="cpu", precision="fp32",
                                   cache_dir=cache_dir)
        estimator.configure(topk=args.topk)
        if args.fusion == "mean":
            if estimator.model_cfg.fusion != "vct":
                p.error(f"--fusion mean replaces a VCT; this checkpoint's fusion is {estimator.model_cfg.fusion}")
            # the same network with the VCT's fused vector replaced by the mean of the pairs (the
            # fusion has no weights but tau): an inference-only ablation, the updater was trained on VCT
            estimator.model.cfg = dataclasses.replace(estimator.model_cfg, fusion="mean")
        fusion = estimator.model_cfg.fusion
        topk = estimator.model_cfg.topk if fusion == "vct" else None  # the mean has no pair selection

        def run(kind: str, cameras: str, size: float, rig: RigCalibration, shift: float) -> None:
            m = evaluate_dataset(estimator, args.data, args.split, None, 0, args.max_frames, show_progress=False,
                                 rig=rig)
            row = {"dataset": name, "frames": int(m["n_frames"]), "kind": kind, "cameras": cameras, "size": size,
                   "unit": UNITS.get(kind, "-"), "fusion": fusion, "topk": topk, "sweep_shift_px": shift,
                   **{k: float(m[k]) for k in SHOWN}}
            rows.append(row)
            print(f"{kind:>11} {cameras:>7} {size:>7g} {row['unit']:<4} {shift:>8.3f}  "
                  + "  ".join(f"{row[k]:>7.3f}" for k in SHOWN), flush=True)

        print(f"{name}: {args.split} split, up to {args.max_frames} frames, checkpoint {checkpoint}, "
              f"fusion {fusion}{'' if fusion != 'vct' else ', no top-k' if topk is None else f', top-{topk}'}")
        print(f"{'kind':>11} {'cameras':>7} {'size':>7} {'':<4} {'shift px':>8}  "
              + "  ".join(f"{k:>7}" for k in ("MAE", "RMSE", ">1 %", ">3 %", "pub MAE")))
        run("none", "-", 0.0, true_rig, 0.0)
        for cameras in args.cameras:
            wrong = list(range(true_rig.num_views)) if cameras == "all" else [0]
            for kind in args.kinds:
                for size in args.levels or LEVELS[kind]:
                    rig = perturbed_rig(true_rig, kind, size, directions[kind], wrong)
                    run(kind, cameras, size, rig, sweep_shift_px(true_rig, rig, estimator.model_cfg, wrong))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
        print(f"wrote {args.json}")
    if args.out:
        _plot(rows, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
