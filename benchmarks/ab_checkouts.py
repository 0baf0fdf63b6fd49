"""Two checkouts' networks in one process, timed forward by forward in alternation.

    python benchmarks/ab_checkouts.py OLD_CHECKOUT NEW_CHECKOUT [--rounds 20] [--threads 2]
        [--precision fp32] [--train-step [--batch 2]]

e.g. ``git worktree add /tmp/before HEAD~3 && python benchmarks/ab_checkouts.py /tmp/before .``

On a VM whose speed drifts by tens of percent within minutes, separate runs of
``bench_model.py`` (even interleaved, ``interleave_checkouts.sh``) can not resolve a 10 %
change. Here each checkout's ``freeomnimvs_ros/core`` is imported as its own package, both
networks get the same weights and inputs, and every round times one pass of OLD and then one of
NEW, so both see the same machine state; the ratio NEW / OLD per round is what to read (median
and quartiles). Both run the shipped weights (``--checkpoint``). Inference also prints the
largest difference of the two outputs (the same network computed two ways should agree to
float rounding).
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import statistics
import sys
import time
from pathlib import Path
from types import ModuleType

import torch
from _timing import add_malloc_tuning_option, tune_malloc


def load_core(checkout: Path, name: str) -> ModuleType:
    """Import ``checkout``/freeomnimvs_ros/core as the top-level package ``name`` (core imports are relative)."""
    init = checkout / "freeomnimvs_ros" / "core" / "__init__.py"
    if not init.is_file():
        raise SystemExit(f"{checkout} has no freeomnimvs_ros/core/__init__.py")
    spec = importlib.util.spec_from_file_location(name, init, submodule_search_locations=[str(init.parent)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--precision", default="fp32", help="fp32 | bf16 | auto (as bench_model.py)")
    ap.add_argument("--train-step", action="store_true", help="time forward + losses + backward (training mode)")
    ap.add_argument("--batch", type=int, default=2, help="batch of --train-step (inference: 1)")
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="weights for both (default: NEW's shipped freeomnimvs_ros/weights/freeomnimvs_cpu.pt)")
    add_malloc_tuning_option(ap)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cores = {"old": load_core(args.old.resolve(), "ab_old_core"), "new": load_core(args.new.resolve(), "ab_new_core")}
    new_core = cores["new"]
    tune_malloc(args, training=args.train_step)  # process-wide: the same for both checkouts
    precision_mod = importlib.import_module(f"{new_core.__name__}.precision")
    device = torch.device("cpu")
    precision = precision_mod.resolve_precision(args.precision, device)

    checkpoint = args.checkpoint or args.new / "freeomnimvs_ros" / "weights" / "freeomnimvs_cpu.pt"
    models, modules = {}, {}
    for label, core in cores.items():
        modules[label] = importlib.import_module(f"{core.__name__}.model")
        # the same weights in both (load_model fails if a checkout's layout differs)
        model, _ = importlib.import_module(f"{core.__name__}.checkpoint").load_model(checkpoint)
        models[label] = model.train(args.train_step)
    cfg = models["new"].cfg

    gen = torch.Generator().manual_seed(0)
    batch = args.batch if args.train_step else 1
    v, d, h, w = 4, cfg.sweep_num_invdepth, cfg.sweep_erp.height, cfg.sweep_erp.width
    images = torch.rand(batch, v, cfg.in_channels, cfg.input_height, cfg.input_width, generator=gen)
    grid = torch.rand(v, d, h, w, 2, generator=gen) * 2 - 1
    valid = torch.rand(v, d, h, w, generator=gen) < 0.6
    gt_index = torch.rand(batch, cfg.erp.height, cfg.erp.width, generator=gen) * (cfg.num_invdepth - 1)
    gt_mask = torch.ones_like(gt_index, dtype=torch.bool)

    def run(label: str) -> tuple[float, torch.Tensor | None]:
        model, mod = models[label], modules[label]
        t0 = time.perf_counter()
        with precision_mod.autocast(device, precision):
            if args.train_step:
                out = model(images, grid, valid)
                loss = mod.sequence_loss(out.index_predictions, gt_index, gt_mask) + mod.volume_loss(
                    out.consistency, out.voxel_valid, gt_index, gt_mask, cfg.num_invdepth)
                loss.backward()
                model.zero_grad(set_to_none=True)
                result = None
            else:
                with torch.inference_mode():
                    result = model(images, grid, valid).index_predictions[-1]
        return time.perf_counter() - t0, result

    for _ in range(args.warmup):
        run("old"), run("new")
    times: dict[str, list[float]] = {"old": [], "new": []}
    for _ in range(args.rounds):
        for label in ("old", "new"):
            times[label].append(run(label)[0])
    ratios = [n / o for o, n in zip(times["old"], times["new"])]
    q1, _, q3 = statistics.quantiles(ratios, n=4)
    what = f"training step, batch {batch}" if args.train_step else "inference, batch 1"
    print(f"{what}: threads={torch.get_num_threads()} precision={precision} rounds={args.rounds}")
    for label in ("old", "new"):
        t = times[label]
        print(f"  {label} ({getattr(args, label)}): median {statistics.median(t) * 1000:.1f} ms  "
              f"min {min(t) * 1000:.1f} ms  max {max(t) * 1000:.1f} ms")
    print(f"  new / old per round: median {statistics.median(ratios):.3f}, quartiles {q1:.3f}-{q3:.3f}")
    if not args.train_step:
        diff = (run("old")[1] - run("new")[1]).abs().max().item()
        print(f"  largest output difference: {diff:.2e} index bins")


if __name__ == "__main__":
    main()
