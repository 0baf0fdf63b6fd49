"""How much depth to keep: coverage against error for the node's output filters.

    python benchmarks/check_output_filters.py --data /work/data_synth/synth_things [--split val]
        [--checkpoint PATH] [--max-frames 50] [--gross 10] [--out filters.png] [--frame-out frame.png]

A planner reads every published depth pixel as an obstacle, so a wrong one costs
more than a missing one: the pixels a filter should drop are the *gross* errors
(more than ``--gross`` bins of the 192-bin index domain off, default 10), and
among them the *phantoms*, predicted nearer than the truth. On the model's ERP
grid, over the valid ground-truth pixels, the script scores the node's two
filters (``freeomnimvs_ros/core/output_filter.py``):

- ``min_confidence``: kept where the confidence is >= the threshold;
- ``max_depth_ratio``: kept where the 3x3 window of the published depth spans a
  depth ratio <= the threshold (``window_depth_ratio``: a band of about one pixel
  on each side of every edge goes, and anything thinner than 3 pixels);

and two one-sided variants of the second, which the node does not offer (their
numbers are why):

- ``nearer only``: dropped where the window holds a depth more than the threshold
  nearer than the pixel's own (the near side of an edge, and thin objects, stay);
- ``between only``: dropped where the pixel is more than the threshold from both
  the window's nearest and its farthest depth (mid-air pixels only).

It prints, for each, the thresholds that keep 99, 98, 97, 95, 90 and 80 % of the
pixels, with the MAE, >3 and >gross shares of what is kept and the shares of the
gross errors and of the phantoms removed, and the sky pixels left predicted
nearer than 20 m (sky phantoms, as ``omni_evaluate`` counts them); then the same
at threshold values a user would set. ``--out`` plots gross errors left and MAE against pixels kept;
``--frame-out`` writes the first frame's GT, prediction, error, and the prediction
with ``max_depth_ratio: 2`` (dropped pixels black).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

from _diagnostics import diagnostic_parser, open_diagnostic  # noqa: E402
from freeomnimvs_ros.core.metrics import PHANTOM_DEPTH, erp_window_extremes, invdepth_to_index  # noqa: E402
from freeomnimvs_ros.core.output_filter import window_depth_ratio, ratio_levels, filter_depth  # noqa: E402
from freeomnimvs_ros.core.visualize import colorize_depth, colorize_error, colorize_invdepth, labelled  # noqa: E402

KEEP_SHARES = (0.99, 0.98, 0.97, 0.95, 0.90, 0.80)
CONFIDENCE_VALUES = (0.5, 0.6, 0.7, 0.75, 0.8, 0.85)
RATIO_VALUES = (3.0, 2.0, 1.5, 1.3, 1.2, 1.1)


def one_sided_ratios(invdepth: np.ndarray, min_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel, in the levels of ``window_depth_ratio``: how much nearer the window's nearest
    depth is, and the smaller of its ratios to the window's nearest and farthest (both >= 1)."""
    level, known = ratio_levels(invdepth, min_depth)
    lo, hi = erp_window_extremes(level, known)
    return np.exp(hi - level), np.exp(np.minimum(level - lo, hi - level))


def row(name: str, threshold: float, keep: np.ndarray, err: np.ndarray, sky_phantom: np.ndarray,
        gross: float) -> str:
    """One line: threshold, share of the valid pixels kept, MAE / >3 / >gross of those kept, the
    shares of the gross errors and of the phantoms among them (predicted too near) removed, and the
    sky phantoms left. ``err`` is NaN on sky pixels, ``sky_phantom`` False elsewhere."""
    valid = ~np.isnan(err)
    kept = np.abs(err[keep & valid])
    is_gross, is_phantom = np.abs(err) > gross, err > gross  # index error > 0: nearer than the truth
    removed = 100 * (is_gross & ~keep).sum() / max(is_gross.sum(), 1)
    phantoms_removed = 100 * (is_phantom & ~keep).sum() / max(is_phantom.sum(), 1)
    sky_left = 100 * (sky_phantom & keep).sum() / max((~valid).sum(), 1)
    mae = kept.mean() if kept.size else float("nan")
    return (f"{name:>15} {threshold:6.3f}   kept {100 * keep[valid].mean():5.1f} %   MAE {mae:5.2f}   "
            f">3 {100 * (kept > 3).mean():5.2f} %   >{gross:g} {100 * (kept > gross).mean():5.2f} %   "
            f"removed: gross {removed:5.1f} %, phantoms {phantoms_removed:5.1f} %   sky phantoms {sky_left:5.2f} %")


def main() -> None:
    ap = diagnostic_parser(__doc__, max_frames=50)
    ap.add_argument("--gross", type=float, default=10.0, help="error (192 bins) that counts as gross")
    ap.add_argument("--out", default=None, help="PNG: gross errors left and MAE against pixels kept")
    ap.add_argument("--frame-out", default=None, help="PNG of the first frame, with and without the edge filter")
    args = ap.parse_args()
    est, samples, min_depth = open_diagnostic(args)
    keys = ("err", "sky_phantom", "conf", "ratio", "nearer", "between")
    columns: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for i in range(min(args.max_frames, len(samples))):
        sample = samples.load(i)
        result = est.estimate(list(sample.images_u8))
        m = sample.eval_valid | sample.sky  # the valid pixels, then the sky (err NaN there)
        err = invdepth_to_index(result.invdepth, min_depth) - invdepth_to_index(sample.invdepth, min_depth)
        err = np.where(sample.eval_valid, err, np.nan)
        sky_phantom = sample.sky & (result.depth < PHANTOM_DEPTH)
        nearer, between = one_sided_ratios(result.invdepth, min_depth)
        if args.frame_out and i == 0:
            write_frame(args.frame_out, sample, result, min_depth)
        for key, value in zip(keys, (err, sky_phantom, result.confidence,
                                     window_depth_ratio(result.invdepth, min_depth), nearer, between)):
            columns[key].append(value[m])
    err, sky_phantom, conf, ratio, nearer, between = (np.concatenate(columns[k]) for k in keys)
    valid = ~np.isnan(err)
    # each filter as (name, score, keep rule): kept where score >= t (confidence) or <= t (the ratios)
    filters = [("min_confidence", conf, np.greater_equal), ("max_depth_ratio", ratio, np.less_equal),
               ("nearer only", nearer, np.less_equal), ("between only", between, np.less_equal)]
    frames, ev = len(columns["err"]), err[valid]
    print(f"{Path(args.data).name} split={args.split} frames={frames} checkpoint={args.checkpoint} "
          f"grid={est.erp.height}x{est.erp.width} valid pixels={valid.sum()} sky pixels={(~valid).sum()}: "
          f"gross (> {args.gross:g} bins) {100 * (np.abs(ev) > args.gross).mean():.2f} % of the valid, "
          f"phantoms {100 * (ev > args.gross).mean():.2f} %; sky phantoms (nearer than {PHANTOM_DEPTH:g} m) "
          f"as % of the sky")
    print(row("no filter", 0.0, np.ones(err.shape, dtype=bool), err, sky_phantom, args.gross))
    print("thresholds by the share of the valid pixels kept:")
    for share in KEEP_SHARES:
        for name, score, keeps in filters:
            t = float(np.quantile(score[valid], 1 - share if keeps is np.greater_equal else share))
            print(row(name, t, keeps(score, t), err, sky_phantom, args.gross))
    print("thresholds a user would set:")
    for name, score, keeps in filters:
        for t in CONFIDENCE_VALUES if name == "min_confidence" else RATIO_VALUES:
            print(row(name, t, keeps(score, t), err, sky_phantom, args.gross))
    if args.frame_out:
        print(f"wrote {args.frame_out}")
    if args.out:
        plot([(n, sc[valid], k) for n, sc, k in filters], ev, args.gross, args.out,
             f"{Path(args.data).name} {args.split}, {frames} frames")
        print(f"wrote {args.out}")


def write_frame(path: str, sample, result, min_depth: float, max_depth_ratio: float = 2.0) -> None:
    """GT, prediction, |error| and the edge-filtered prediction of one frame, stacked, 3x nearest."""
    import cv2

    filtered = filter_depth(result.depth, result.invdepth, result.confidence, min_depth, max_depth_ratio=max_depth_ratio)
    err = np.abs(invdepth_to_index(result.invdepth, min_depth) - invdepth_to_index(sample.invdepth, min_depth))
    dropped = np.isnan(filtered) & sample.eval_valid
    big = lambda img: cv2.resize(img, (img.shape[1] * 3, img.shape[0] * 3), interpolation=cv2.INTER_NEAREST)  # noqa: E731
    max_inv = 1.0 / min_depth
    sheet = np.concatenate([
        labelled(big(colorize_invdepth(sample.invdepth, max_inv)), f"GT frame {sample.frame}"),
        labelled(big(colorize_depth(result.depth, min_depth)), "prediction"),
        labelled(big(colorize_error(err, sample.eval_valid)), "|error| (0-10 bins)"),
        labelled(big(colorize_depth(filtered, min_depth)),
                 f"max_depth_ratio: {max_depth_ratio:g} (black: dropped, {100 * dropped.mean():.1f} % of the pixels"
                 + (f"; their error {err[dropped].mean():.1f} bins against {err[sample.eval_valid & ~dropped].mean():.1f})"
                    if dropped.any() else ")")),
    ], 0)
    cv2.imwrite(path, sheet)


def plot(filters: list, err: np.ndarray, gross: float, out: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shares = np.linspace(0.75, 1.0, 51)
    abs_err = np.abs(err)
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    for name, score, keeps in filters:
        ts = np.quantile(score, 1 - shares if keeps is np.greater_equal else shares)
        kept = [abs_err[keeps(score, t)] for t in ts]
        ax[0].plot(100 * shares, [100 * (k > gross).mean() for k in kept], label=name)
        ax[1].plot(100 * shares, [k.mean() for k in kept], label=name)
    ax[0].set_ylabel(f"kept pixels > {gross:g} bins off (%)")
    ax[1].set_ylabel("MAE of kept pixels (bins)")
    for a in ax:
        a.set_xlabel("valid pixels kept (%)")
        a.invert_xaxis()
        a.grid(alpha=0.3)
        a.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
