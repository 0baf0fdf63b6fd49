"""Where a checkpoint's error comes from: per ground-truth depth band, network vs volume.

    python benchmarks/check_depth_bands.py --data /work/data_synth/synth_things [--checkpoint PATH] [--max-frames 30]
        [--bands 0,12,24,48,96,192]

For the valid pixels of each band of true depth (192-bin index domain; the
band's depths in metres follow from the rig's minimum depth and are printed) it prints the share of pixels, the
network's MAE, signed bias (+ = predicted nearer) and >3 share, and the same
for the winner-take-all of the fused consistency volume alone (argmax over
the sweep hypotheses, nearest-upsampled to the ERP grid). A volume whose
winner-take-all is far off means the updater has little matching signal to
refine and leans on priors; training with ``omni_train --volume-loss`` aims at that.
Then each band split into *edge* pixels (a depth discontinuity in the 3x3 GT
window, as in ``check_edges.py``) and *surface* pixels: their share, MAE, bias, and
how much each adds to the overall MAE (the column sums to it), which tells a
band's wrong surfaces from its blurred boundaries.
Last, the depth-domain AbsRel and how much of it the pixels placed over 3x too far
(relative error > 2, often at infinity, clipped to the metrics' maximum depth) carry.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

from _diagnostics import depth_edges, diagnostic_parser, open_diagnostic  # noqa: E402
from freeomnimvs_ros.core.metrics import NUM_BINS, clipped_depth, invdepth_to_index  # noqa: E402

DEFAULT_BANDS = "0,12,24,48,96,192"  # 192-bin index band edges, each band halving the depth


def parse_bands(text: str) -> list[tuple[int, int]]:
    edges = [int(e) for e in text.split(",")]
    if len(edges) < 2 or edges != sorted(set(edges)) or edges[0] < 0 or edges[-1] > NUM_BINS:
        raise argparse.ArgumentTypeError(f"--bands: increasing edges in [0, {NUM_BINS}], got {text!r}")
    return list(zip(edges[:-1], edges[1:]))


def band_metres(index: int, min_depth: float) -> str:
    """Depth of 192-bin index ``index``: min_depth * (N - 1) / index ("inf" at 0)."""
    return "inf" if index == 0 else f"{min_depth * (NUM_BINS - 1) / index:.1f}"


def main() -> None:
    ap = diagnostic_parser(__doc__, max_frames=30)
    ap.add_argument("--bands", type=parse_bands, default=parse_bands(DEFAULT_BANDS),
                    help=f"comma-separated 192-bin band edges (default {DEFAULT_BANDS})")
    ap.add_argument("--edge-ratio", type=float, default=1.25,
                    help="jump of (index + 1) within a 3x3 GT window that makes an edge pixel")
    args = ap.parse_args()
    est, samples, min_depth = open_diagnostic(args)
    net_err, wta_err, gt_all, rel_err, edge_all = [], [], [], [], []
    for i in range(min(args.max_frames, len(samples))):
        sample = samples.load(i)
        out = est.model_output(list(sample.images_u8))
        cost = out.consistency[0].masked_fill(~out.voxel_valid[0], -float("inf"))  # (D', h', w')
        wta_sweep = cost.argmax(dim=0).float().repeat_interleave(2, 0).repeat_interleave(2, 1).numpy()
        wta_bins = wta_sweep * (NUM_BINS - 1) / (cost.shape[0] - 1)
        pred_invdepth = est.hypotheses.index_to_invdepth(out.index_predictions[-1][0]).clamp_min(0).numpy()
        gt = invdepth_to_index(sample.invdepth, min_depth)
        _, is_edge = depth_edges(sample.invdepth, sample.eval_valid, sample.sky, min_depth, args.edge_ratio)
        m = sample.eval_valid
        edge_all.append(is_edge[m])
        net_err.append((invdepth_to_index(pred_invdepth, min_depth) - gt)[m])
        wta_err.append((wta_bins - gt)[m])
        gt_all.append(gt[m])
        gt_invdepth = sample.invdepth[m].astype(np.float64)
        rel_err.append(np.abs(clipped_depth(pred_invdepth[m]) - 1.0 / gt_invdepth) * gt_invdepth)
    net, wta, gt, rel, edge = map(np.concatenate, (net_err, wta_err, gt_all, rel_err, edge_all))
    print(f"{Path(args.data).name} split={args.split} frames={len(net_err)} checkpoint={args.checkpoint}")
    print(f"{'GT band (bins)':>15} {'depth (m)':>12} {'share':>6} | {'MAE':>6} {'bias':>6} {'>3 %':>6} | {'WTA MAE':>7} {'WTA >3 %':>8}")
    for lo, hi in args.bands + [(0, NUM_BINS)]:
        k = (gt >= lo) & (gt < hi) if hi < NUM_BINS else (gt >= lo)
        if not k.any():
            continue
        print(f"{f'[{lo}, {hi})':>15} {band_metres(lo, min_depth) + '-' + band_metres(hi, min_depth):>12} {k.mean():6.3f} | {np.abs(net[k]).mean():6.2f} {net[k].mean():6.2f} "
              f"{100 * (np.abs(net[k]) > 3).mean():6.1f} | {np.abs(wta[k]).mean():7.2f} {100 * (np.abs(wta[k]) > 3).mean():8.1f}")
    print(f"edges ({args.edge_ratio:g}x jump in a 3x3 GT window) and surfaces per band; 'adds' = the band part's "
          f"share of the overall MAE {np.abs(net).mean():.2f}")
    print(f"{'GT band (bins)':>15} {'part':>8} {'share':>6} | {'MAE':>6} {'bias':>6} {'>3 %':>6} | {'adds':>5}")
    for lo, hi in args.bands:
        band = (gt >= lo) & (gt < hi) if hi < NUM_BINS else (gt >= lo)
        for part, k in (("edge", band & edge), ("surface", band & ~edge)):
            if k.any():
                print(f"{f'[{lo}, {hi})':>15} {part:>8} {k.mean():6.3f} | {np.abs(net[k]).mean():6.2f} {net[k].mean():6.2f} "
                      f"{100 * (np.abs(net[k]) > 3).mean():6.1f} | {np.abs(net[k]).sum() / net.size:5.2f}")
    gross = rel > 2  # predicted over 3x too far
    print(f"AbsRel {rel.mean():.3f}: {100 * gross.mean():.2f} % of the pixels, placed over 3x too far, carry "
          f"{100 * rel[gross].sum() / max(rel.sum(), 1e-12):.0f} % of it; AbsRel of the others {rel[~gross].mean():.3f}")


if __name__ == "__main__":
    main()
