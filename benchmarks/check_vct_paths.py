"""Training vs inference path of the VCT on a validation split (DESIGN.md section 7, pitfall 3).

    python benchmarks/check_vct_paths.py --data /work/data_synth/synth_things [--split test] [--max-frames 50]

Evaluates one checkpoint three ways on the same frames and prints the
DESIGN.md section 5 table: the inference path (hard top-k, k from the
checkpoint), softmax over all valid pairs (no top-k), and the training path
(Gumbel-perturbed softmax, no hard mask; the model in train mode under
no_grad, which changes nothing else since the network has no running
statistics). Close numbers mean a model trained with one path evaluates
well with the other.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

from _diagnostics import diagnostic_parser  # noqa: E402
from freeomnimvs_ros.core.evaluate import evaluate_dataset  # noqa: E402
from freeomnimvs_ros.core.inference import DepthEstimator  # noqa: E402
from freeomnimvs_ros.core.metrics import format_table  # noqa: E402


def main() -> None:
    args = diagnostic_parser(__doc__, max_frames=50).parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    est = DepthEstimator(checkpoint=args.checkpoint, device="cpu")
    k = est.model_cfg.topk
    rows = {}
    for name, topk, train_mode in [(f"inference: top-{k}", k, False), ("softmax, no top-k", None, False),
                                   ("training: Gumbel softmax", k, True)]:
        est.configure(topk=topk)
        est.model.train(train_mode)
        rows[name] = evaluate_dataset(est, args.data, args.split, None, max_frames=args.max_frames, show_progress=False)
    est.model.eval()
    print(f"{Path(args.data).name} split={args.split} frames={args.max_frames}")
    print(format_table(rows))


if __name__ == "__main__":
    main()
