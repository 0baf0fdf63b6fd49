"""What the accuracy diagnostics (check_*.py) share: their common options and the
checkpoint + dataset they open. Imported by sibling scripts run as ``python benchmarks/<script>.py``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

from freeomnimvs_ros.core.data.omnimvs import OmniMVSDataset  # noqa: E402
from freeomnimvs_ros.core.data.samples import ModelSampleSet  # noqa: E402
from freeomnimvs_ros.core.inference import DepthEstimator  # noqa: E402
from freeomnimvs_ros.core.metrics import erp_window_range, invdepth_to_index  # noqa: E402


def diagnostic_parser(doc: str, max_frames: int) -> argparse.ArgumentParser:
    """--checkpoint, --data, --split, --max-frames and --threads; the first line of ``doc`` describes it."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--checkpoint", default="default")
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--max-frames", type=int, default=max_frames)
    ap.add_argument("--threads", type=int, default=2)
    return ap


def open_diagnostic(args: argparse.Namespace) -> tuple[DepthEstimator, ModelSampleSet, float]:
    """The checkpoint on the CPU in fp32 with ``args.threads``, set to the dataset's rig: (estimator,
    samples on the model's grid, the rig's minimum depth)."""
    torch.set_num_threads(args.threads)
    est = DepthEstimator(checkpoint=args.checkpoint, device="cpu", precision="fp32")  # the README's tables are fp32
    dataset = OmniMVSDataset(args.data, split=args.split)
    samples = ModelSampleSet(dataset, est.model_cfg)
    est.set_rig(dataset.rig)
    return est, samples, dataset.rig.min_depth


def depth_edges(invdepth: np.ndarray, eval_valid: np.ndarray, sky: np.ndarray, min_depth: float,
                edge_ratio: float = 1.25) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth in the 192-bin index domain (sky = 0) and its *edge* pixels: those whose 3x3
    window (wrapping in longitude) jumps by more than ``edge_ratio`` in (index + 1), a depth
    discontinuity; a steep but continuous surface (a near floor) is not an edge. Returns (gt, is_edge)."""
    known = eval_valid | sky  # sky is index 0: a real edge against an object
    gt = np.where(known, invdepth_to_index(invdepth, min_depth), 0.0)
    return gt, erp_window_range(np.log1p(gt), known) > np.log(edge_ratio)
