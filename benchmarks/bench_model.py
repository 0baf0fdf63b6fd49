"""Latency of one FreeOmniMVS forward pass (inference, batch 1) on the CPU.

    python benchmarks/bench_model.py --preset cpu [--threads N] [--runs 10] [--views 4]
        [--input HxW] [--erp HxW] [--iterations N] [--precision auto|fp32|bf16|fp16] [--train-step [--batch 2]]
        [--no-malloc-tuning] [--profile [N]] [--stages]

``--train-step`` times one training step instead: forward in training mode,
sequence loss + volume loss and backward, at batch ``--batch`` (what
``omni_train`` does per step, minus data loading and the optimiser update).
``--profile N`` adds a table of the N operators that take the most CPU time (torch.profiler,
self time over three extra passes), to see where a CPU spends the forward pass.
``--stages`` adds the wall time of each stage of the forward pass (encoder, sweep, pair
correlation, VCT, context fuser, updater steps, ...) over five extra passes, untouched by a
profiler: the model's own stages, timed around their calls.
``--precision``: as the node's parameter (``auto``: bf16 autocast where the hardware
runs it natively, e.g. a CPU with AMX; the line printed says which ran).

Uses a random sweep grid (latency does not depend on the geometry) and
prints the median/min/max wall-clock latency over ``--runs`` timed runs after
warm-up, plus the median CPU time per forward and the load average (the
machine may be shared: compare CPU time with the wall clock).
"""

from __future__ import annotations

import argparse
import collections
import resource
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

from _timing import add_malloc_tuning_option, tune_malloc  # noqa: E402

from freeomnimvs_ros.core.config import PRECISIONS, ErpConfig, model_preset
from freeomnimvs_ros.core.model import FreeOmniMVS, sequence_loss, volume_loss
from freeomnimvs_ros.core.precision import autocast, resolve_precision


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's default)")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--fusion", default=None, help="override cfg.fusion (vct|mean|romni)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--input", type=_size, default=None, help="override the input size, HxW (e.g. 192x200)")
    ap.add_argument("--erp", type=_size, default=None, help="override the output ERP size, HxW (e.g. 64x256)")
    ap.add_argument("--iterations", type=int, default=None, help="override the recurrent iterations")
    ap.add_argument("--train-step", action="store_true", help="time a training step (forward + losses + backward)")
    ap.add_argument("--batch", type=int, default=2, help="batch size of --train-step (inference: always 1)")
    ap.add_argument("--precision", choices=PRECISIONS, default="auto",
                    help="auto (the node's default): bf16 where the hardware runs it natively, else fp32")
    add_malloc_tuning_option(ap)
    ap.add_argument("--profile", type=int, nargs="?", const=15, default=0, metavar="N",
                    help="also print the N operators with the most CPU self time (default 15)")
    ap.add_argument("--stages", action="store_true",
                    help="also print the wall time of each stage of the forward pass (five extra passes)")
    args = ap.parse_args()
    allocator = tune_malloc(args, training=args.train_step)
    if args.threads:
        torch.set_num_threads(args.threads)
    overrides: dict[str, object] = {"fusion": args.fusion} if args.fusion else {}
    if args.input:
        overrides.update(input_height=args.input[0], input_width=args.input[1])
    if args.erp:
        overrides["erp"] = ErpConfig(args.erp[0], args.erp[1], model_preset(args.preset).erp.phi_max_deg)
    if args.iterations:
        overrides["iterations"] = args.iterations
    cfg = model_preset(args.preset, **overrides)
    dev = torch.device(args.device)
    model = FreeOmniMVS(cfg).to(dev).train(args.train_step)
    gen = torch.Generator().manual_seed(0)
    v, d = args.views, cfg.sweep_num_invdepth
    h, w = cfg.sweep_erp.height, cfg.sweep_erp.width
    batch = args.batch if args.train_step else 1
    images = torch.rand(batch, v, cfg.in_channels, cfg.input_height, cfg.input_width, generator=gen).to(dev)
    gt_index = (torch.rand(batch, cfg.erp.height, cfg.erp.width, generator=gen) * (cfg.num_invdepth - 1)).to(dev)
    gt_mask = torch.ones_like(gt_index, dtype=torch.bool)
    grid = (torch.rand(v, d, h, w, 2, generator=gen) * 2 - 1).to(dev)
    valid = (torch.rand(v, d, h, w, generator=gen) < 0.7).to(dev)

    precision = resolve_precision(args.precision, dev)

    def once() -> tuple[float, float, int, float]:  # wall s, CPU s, minor page faults, system s
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0, c0, r0 = time.perf_counter(), time.process_time(), resource.getrusage(resource.RUSAGE_SELF)
        with autocast(dev, precision):
            step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        return time.perf_counter() - t0, time.process_time() - c0, r1.ru_minflt - r0.ru_minflt, r1.ru_stime - r0.ru_stime

    def step() -> None:
        if args.train_step:
            out = model(images, grid, valid)
            loss = sequence_loss(out.index_predictions, gt_index, gt_mask) + volume_loss(
                out.consistency, out.voxel_valid, gt_index, gt_mask, cfg.num_invdepth)
            loss.backward()
            model.zero_grad(set_to_none=True)
        else:
            with torch.inference_mode():
                model(images, grid, valid)

    for _ in range(args.warmup):
        once()
    runs = [once() for _ in range(args.runs)]
    times = [r[0] for r in runs]
    cpu = [r[1] for r in runs]
    faults, system = [r[2] for r in runs], [r[3] for r in runs]
    n_params = sum(p.numel() for p in model.parameters())
    print(
        f"{'training step, batch ' + str(batch) if args.train_step else 'inference, batch 1'}: "
        f"preset={args.preset} fusion={cfg.fusion} threads={torch.get_num_threads()} device={dev} "
        f"views={v} input={cfg.input_height}x{cfg.input_width} erp={cfg.erp.height}x{cfg.erp.width} "
        f"D={cfg.num_invdepth} (sweep {d}) C={cfg.feature_channels} iters={cfg.iterations} params={n_params} "
        f"precision={precision}"
    )
    print(f"allocator: {allocator or 'unchanged'}")
    print(f"median {statistics.median(times) * 1000:.1f} ms  min {min(times) * 1000:.1f} ms  "
          f"max {max(times) * 1000:.1f} ms over {len(times)} runs (wall clock)")
    # CPU time of this process: a load-independent check when other jobs share the cores
    print(f"cpu time per {'step' if args.train_step else 'forward'}: median {statistics.median(cpu) * 1000:.1f} ms "
          f"(summed over threads); load average {_loadavg()}")
    # fresh memory faulted in (the allocator's share: --no-malloc-tuning), deterministic where time drifts
    print(f"minor page faults per {'step' if args.train_step else 'forward'}: median {statistics.median(faults):.0f}, "
          f"system time {statistics.median(system) * 1000:.1f} ms")
    if args.profile:
        _print_profile(once, args.profile)
    if args.stages:
        _print_stages(model, once)


def _print_profile(once, top: int, passes: int = 3) -> None:
    """Operators by CPU self time over ``passes`` extra passes (the timed runs above stay unprofiled)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(passes):
            once()
    print(f"\nper pass, {passes} profiled passes (the profiler itself adds some overhead):")
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in events) or 1.0
    print(f"{'operator':<40} {'self ms':>9} {'share':>7} {'calls':>7}")
    for e in events[:top]:
        print(f"{e.key[:40]:<40} {e.self_cpu_time_total / 1000 / passes:9.1f} "
              f"{100 * e.self_cpu_time_total / total:6.1f}% {e.count // passes:7d}")


def _print_stages(model: FreeOmniMVS, once, passes: int = 5) -> None:
    """Wall time of each stage of the forward pass over ``passes`` extra passes (no profiler).

    The stages are the model's submodules and the stage functions its forward calls, timed by
    wrapping them for these passes only; what is left ("rest") is the forward's own glue.
    """
    import freeomnimvs_ros.core.model.freeomnimvs as fm

    cuda = next(model.parameters()).is_cuda
    totals: dict[str, float] = collections.defaultdict(float)
    calls: collections.Counter[str] = collections.Counter()

    def timed(name, fn):
        def wrapper(*args, **kwargs):
            if cuda:
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            out = fn(*args, **kwargs)
            if cuda:
                torch.cuda.synchronize()
            totals[name] += time.perf_counter() - t0
            calls[name] += 1
            return out
        return wrapper

    functions = [(fm, n, n) for n in ("sweep_features", "pair_correlation", "vct_fuse", "mean_fuse",
                                      "sample_depth", "convex_upsample")]
    functions.append((fm.CorrPyramid, "lookup", "correlation pyramid lookup"))
    modules = {"encoder": "encoder", "romni": "romni volumes", "fuser": "context fuser",
               "context_net": "2-D context", "hidden_init": "hidden init", "update": "updater step (GRU, heads)"}
    originals = [(owner, attr, getattr(owner, attr)) for owner, attr, _ in functions]
    try:
        for owner, attr, name in functions:
            setattr(owner, attr, timed(name, getattr(owner, attr)))
        for attr, name in modules.items():
            if hasattr(model, attr):
                module = getattr(model, attr)
                module.forward = timed(name, module.forward)  # an instance attribute: removed below
        whole = []
        for _ in range(passes):
            whole.append(once()[0])
    finally:
        for owner, attr, original in originals:
            setattr(owner, attr, original)
        for attr in modules:
            if hasattr(model, attr):
                vars(getattr(model, attr)).pop("forward", None)
    per_pass = sum(whole) / passes
    print(f"\nstages, mean over {passes} passes of {per_pass * 1000:.1f} ms:")
    print(f"{'stage':<30} {'ms':>8} {'share':>7} {'calls':>6}")
    for name, total in sorted(totals.items(), key=lambda kv: -kv[1]):
        print(f"{name:<30} {total * 1000 / passes:8.1f} {100 * total / passes / per_pass:6.1f}% "
              f"{calls[name] // passes:6d}")
    rest = per_pass - sum(totals.values()) / passes
    print(f"{'rest':<30} {rest * 1000:8.1f} {100 * rest / per_pass:6.1f}%")


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW, e.g. 64x256, got {text!r}") from None
    return h, w


def _loadavg() -> str:
    try:
        return Path("/proc/loadavg").read_text().split()[0]
    except OSError:
        return "n/a"


if __name__ == "__main__":
    main()
