"""How well ``omni_bag mask``'s estimate finds a robot body, on frames with a body pasted in.

    python benchmarks/check_self_mask.py --data /work/data_synth/synth_outdoor [--split all]
        [--max-frames 50] [--gain 0.2] [--out runs/self_mask.png]
    python benchmarks/check_self_mask.py --data ../shared/data/real/itbt_sample --own-frames --min-frames 3
        --out docs/images/self_mask_itbt_real.png

Each camera's frames of an OmniMVS folder get a still "robot body" (a chassis along the image's
bottom, and on cameras 2 and 4 an arm from the right, textured with the camera's first frame and
cut to its field of view), every frame scaled by a random exposure gain in [1 - gain, 1 + gain].
It prints, per camera, the intersection over union of the estimated mask (default settings) with
the pasted body, its precision and recall, and the share of the view masked when no body is
pasted at all (false positives). The frames of a synthetic dataset are independent scenes, so the
scene "moves" more between them than in a recording of a robot driving: this is the favourable
case, which checks the method, not a drive. The picture shows the masks found on each camera.

``--own-frames`` pastes nothing: the estimate runs on the folder's frames as they are (real
frames, whose rig carrier is in view), and the script prints each camera's masked share and
regions; with no ground truth, the picture is the result. ``--min-frames`` lowers the tool's
minimum of 8 frames, for a folder of a few frames only (a rough estimate: three frames cannot
tell a still body from a scene that happened to look alike in them).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

from freeomnimvs_ros.core.config import SELF_MASK_MIN_FRAMES, SelfMaskConfig  # noqa: E402
from freeomnimvs_ros.core.data.omnimvs import OmniMVSDataset  # noqa: E402
from freeomnimvs_ros.core.data.samples import to_gray_unit  # noqa: E402
from freeomnimvs_ros.core.self_mask import estimate_self_mask, mask_picture  # noqa: E402


def pasted_body(in_view: np.ndarray, view: int) -> np.ndarray:
    """bool (H, W): a chassis along the bottom of the view, and an arm from the right on views 1 and 3."""
    h, w = in_view.shape
    yy, xx = np.mgrid[0:h, 0:w]
    body = yy > 0.8 * h
    if view % 2:
        body |= (xx > 0.82 * w) & (abs(yy - 0.55 * h) < 0.06 * h)
    return body & in_view


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="an OmniMVS-format folder")
    p.add_argument("--split", default="all")
    p.add_argument("--max-frames", type=int, default=50)
    p.add_argument("--gain", type=float, default=0.2, help="exposure gain spread: each frame in [1 - g, 1 + g]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="write the picture of the masks here (PNG)")
    p.add_argument("--own-frames", action="store_true", help="paste no body: the folder's frames as they are")
    p.add_argument("--min-frames", type=int, default=SELF_MASK_MIN_FRAMES,
                   help=f"fewest frames to estimate from (default {SELF_MASK_MIN_FRAMES}, the tool's)")
    args = p.parse_args(argv)

    def estimate(frames, in_view):
        return estimate_self_mask((np.clip(f, 0, 1) for f in frames), in_view, cfg, args.min_frames)

    data = OmniMVSDataset(args.data, split=args.split)
    indices = list(data.indices)[: args.max_frames]
    cfg = SelfMaskConfig()
    rng = np.random.default_rng(args.seed)
    frames = [[to_gray_unit(im) for im in data.load_images(i)] for i in indices]  # (frames, views) grey
    gains = rng.uniform(1 - args.gain, 1 + args.gain, size=len(indices))
    masks = []
    if args.own_frames:
        print(f"{args.data}: {len(indices)} frames as they are, max_change {cfg.max_change:g}, margin {cfg.margin_px} px")
        print(f"{'camera':>6} {'masked %':>9} {'regions':>7}")
        for v, rig_cam in enumerate(data.rig.cameras):
            h, w = frames[0][v].shape
            found = estimate([f[v] for f in frames], rig_cam.camera.scaled(h, w).in_view())
            print(f"{rig_cam.cam_id:>6} {100 * found.share:>9.1f} {found.regions:>7}")
            masks.append(found)
        _write_picture(masks, args.out)
        return 0
    print(f"{args.data}: {len(indices)} frames, gain in [{1 - args.gain:g}, {1 + args.gain:g}], "
          f"max_change {cfg.max_change:g}, margin {cfg.margin_px} px")
    print(f"{'camera':>6} {'body %':>7} {'IoU':>6} {'precision':>9} {'recall':>6} {'no body: masked %':>18}")
    for v, rig_cam in enumerate(data.rig.cameras):
        h, w = frames[0][v].shape
        in_view = rig_cam.camera.scaled(h, w).in_view()
        body = pasted_body(in_view, v)
        texture = frames[0][v]
        with_body = [np.where(body, texture, f[v]) * g for f, g in zip(frames, gains)]
        without = [f[v] * g for f, g in zip(frames, gains)]
        found = estimate(with_body, in_view)
        empty = estimate(without, in_view)
        inter = float((found.invalid & body).sum())
        iou = inter / max(float((found.invalid | body).sum()), 1.0)
        precision = inter / max(float(found.invalid.sum()), 1.0)
        recall = inter / max(float(body.sum()), 1.0)
        print(f"{rig_cam.cam_id:>6} {100 * body[in_view].mean():>7.1f} {iou:>6.3f} {precision:>9.3f} {recall:>6.3f} "
              f"{100 * empty.share:>18.2f}")
        masks.append(found)
    _write_picture(masks, args.out)
    return 0


def _write_picture(masks, out: str | None) -> None:
    if out:
        import cv2

        Path(out).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out), mask_picture(masks, width=1200))
        print(f"picture: {out}")


if __name__ == "__main__":
    sys.exit(main())
