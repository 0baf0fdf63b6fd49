"""Where a checkpoint's error sits: at depth edges or on surfaces, and what resolution allows.

    python benchmarks/check_edges.py --data /work/data_synth/synth_things [--split val] [--checkpoint PATH]
        [--max-frames 30] [--edge-ratio 1.25] [--out edges.png]

On the model's ERP grid (192-bin index domain), a valid pixel is an *edge* pixel
when the ground truth in its 3x3 window (wrapping in longitude) jumps by more than
a factor ``--edge-ratio`` in (index + 1), a depth discontinuity; a steep but
continuous surface (a near floor) is not an edge. The script prints the network's MAE and >3 share on edge
and surface pixels and how much of the total absolute error the edges carry.

Then two bounds that depend on resolution rather than on training:

- *perfect sweep-resolution map*: the ground truth itself at the updater's
  resolution (median of each 2x2 block), nearest-upsampled. The error a flawless
  half-resolution estimate keeps when it is not placed below its own pixel size.
- *best of the convex window*: for each output pixel the closest of the 9 coarse
  values its convex upsampling mixes (``ModelOutput.coarse_index``). What a
  perfect choice of upsampling weights would give with this network's coarse map.

And two rules that pick one window value instead of mixing nine, to show whether
the network's own upsampling weights already know the right side of an edge:

- *largest weight*: each pixel takes the window value its convex weights favour
  most (``ModelOutput.upsample_logits``);
- *largest weight where the window spans > N bins* (``--pick-spread``, default 8):
  the same on windows that straddle a jump, the convex mix elsewhere.

``--out`` writes a picture of the first frame: GT, prediction, error and edge mask.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

from _diagnostics import depth_edges, diagnostic_parser, open_diagnostic  # noqa: E402
from freeomnimvs_ros.core.metrics import NUM_BINS, invdepth_to_index  # noqa: E402
from freeomnimvs_ros.core.visualize import colorize_error, colorize_invdepth, labelled  # noqa: E402


def block_median_upsampled(index: np.ndarray) -> np.ndarray:
    """Median of every 2x2 block, nearest-upsampled back: (h, w) -> (h, w)."""
    h, w = index.shape
    blocks = index.reshape(h // 2, 2, w // 2, 2).transpose(0, 2, 1, 3).reshape(h // 2, w // 2, 4)
    return np.median(blocks, axis=-1).repeat(2, 0).repeat(2, 1)


def window_values(coarse: np.ndarray) -> np.ndarray:
    """The 9 values of every pixel's 3x3 coarse window, in ``convex_upsample``'s order (row-major,
    wrapping in longitude, replicated at the poles): (h', w') -> (9, h', w')."""
    padded = np.concatenate([coarse[:, -1:], coarse, coarse[:, :1]], axis=1)
    padded = np.concatenate([padded[:1], padded, padded[-1:]], axis=0)
    h, w = coarse.shape
    return np.stack([padded[dy : dy + h, dx : dx + w] for dy in range(3) for dx in range(3)])


def best_of_window(coarse: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Per fine pixel, the value of its 3x3 coarse window (wrapping in longitude, replicated at the
    poles, as in ``convex_upsample``) closest to ``target``: coarse (h', w'), target (2h', 2w')."""
    values = window_values(coarse).repeat(2, 1).repeat(2, 2)  # (9, 2h', 2w')
    closest = np.abs(values - target).argmin(axis=0)
    return np.take_along_axis(values, closest[None], axis=0)[0]


def largest_weight_pick(coarse: np.ndarray, logits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per fine pixel, the window value with the largest upsampling weight, and the span (max - min)
    of that window: coarse (h', w'), logits (9 * 4, h', w') as ``convex_upsample`` reads them ->
    two (2h', 2w') maps."""
    h, w = coarse.shape
    values = window_values(coarse)  # (9, h', w')
    best_k = logits.reshape(9, 2, 2, h, w).argmax(axis=0)  # (fy, fx, h', w')
    picked = np.take_along_axis(values[:, None, None], best_k[None], axis=0)[0]  # (2, 2, h', w')
    picked = picked.transpose(2, 0, 3, 1).reshape(2 * h, 2 * w)
    spread = (values.max(0) - values.min(0)).repeat(2, 0).repeat(2, 1)
    return picked, spread


def summary(err: np.ndarray) -> str:
    return f"MAE {np.abs(err).mean():6.2f}  >3 {100 * (np.abs(err) > 3).mean():5.1f} %"


def main() -> None:
    ap = diagnostic_parser(__doc__, max_frames=30)
    ap.add_argument("--edge-ratio", type=float, default=1.25,
                    help="jump of (index + 1) within a 3x3 GT window that makes an edge pixel")
    ap.add_argument("--pick-spread", type=float, default=8.0,
                    help="192-bin span of a coarse window above which the 'largest weight' rule picks")
    ap.add_argument("--out", default=None, help="PNG of the first frame: GT, prediction, error, edge mask")
    args = ap.parse_args()
    est, samples, min_depth = open_diagnostic(args)
    to_bins = (NUM_BINS - 1) / (est.model_cfg.num_invdepth - 1)  # model index -> 192-bin index
    net, edge, floor, window, pick_all, pick_edges = [], [], [], [], [], []
    for i in range(min(args.max_frames, len(samples))):
        sample = samples.load(i)
        out = est.model_output(list(sample.images_u8))
        pred_invdepth = est.hypotheses.index_to_invdepth(out.index_predictions[-1][0]).clamp_min(0).numpy()
        pred = invdepth_to_index(pred_invdepth, min_depth)
        gt, is_edge = depth_edges(sample.invdepth, sample.eval_valid, sample.sky, min_depth, args.edge_ratio)
        m = sample.eval_valid
        coarse = out.coarse_index[0].numpy() * to_bins
        net.append((pred - gt)[m])
        edge.append(is_edge[m])
        floor.append((block_median_upsampled(gt) - gt)[m])
        window.append((best_of_window(coarse, gt) - gt)[m])
        picked, spread = largest_weight_pick(coarse, out.upsample_logits[0].numpy())
        pick_all.append((picked - gt)[m])
        pick_edges.append((np.where(spread > args.pick_spread, picked, pred) - gt)[m])
        if args.out and i == 0:
            max_inv = 1.0 / min_depth
            err_img = colorize_error(np.abs(pred - gt), m)
            edge_img = cv2.cvtColor((is_edge & m).astype(np.uint8) * 255, cv2.COLOR_GRAY2BGR)
            scale = lambda img: cv2.resize(img, (img.shape[1] * 3, img.shape[0] * 3), interpolation=cv2.INTER_NEAREST)  # noqa: E731
            sheet = np.concatenate([
                labelled(scale(colorize_invdepth(sample.invdepth, max_inv)), f"GT frame {sample.frame}"),
                labelled(scale(colorize_invdepth(pred_invdepth, max_inv)), "prediction"),
                labelled(scale(err_img), "|error| (0-10 bins)"),
                labelled(scale(edge_img), f"edge pixels (3x3 GT jump > {args.edge_ratio:g}x)"),
            ], 0)
            cv2.imwrite(args.out, sheet)
    net_e, is_edge_all, floor_e, window_e, pick_all_e, pick_edges_e = map(
        np.concatenate, (net, edge, floor, window, pick_all, pick_edges))
    abs_e = np.abs(net_e)
    print(f"{Path(args.data).name} split={args.split} frames={len(net)} checkpoint={args.checkpoint} "
          f"grid={est.erp.height}x{est.erp.width}")
    print(f"network, all pixels             {summary(net_e)}")
    print(f"network, edge pixels ({100 * is_edge_all.mean():4.1f} %)    {summary(net_e[is_edge_all])}  "
          f"carry {100 * abs_e[is_edge_all].sum() / max(abs_e.sum(), 1e-12):.0f} % of the absolute error")
    print(f"network, surface pixels         {summary(net_e[~is_edge_all])}")
    print(f"perfect sweep-resolution map    {summary(floor_e)}")
    print(f"best of the convex window       {summary(window_e)}")
    print(f"largest weight, every pixel     {summary(pick_all_e)}")
    print(f"largest weight, span > {args.pick_spread:g} bins  {summary(pick_edges_e)}")
    if args.out:
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
