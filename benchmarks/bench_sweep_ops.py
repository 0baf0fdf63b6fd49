"""Operations of the forward pass, as the model runs them and in their one-shot (textbook) form.

    python benchmarks/bench_sweep_ops.py [--preset cpu] [--threads 2] [--runs 10] [--views 4] [--no-malloc-tuning]

On the preset's sweep volume (B = 1, V views, C channels, D' x h' x w' voxels) it times, per
operation, the median wall clock of the model's form against the textbook form it replaced,
and checks that both give the same result:

* the view fuser's per-voxel MLP: ``pointwise_mlp`` (batched matrix products) vs the two
  ``nn.Conv2d`` 1x1 convs it holds the weights of;
* the weighted sum over views and the pair dot products: ``sum_of_products`` (one slice at a
  time into one buffer) vs ``(a * b).sum(dim)`` (a full-size product first);
* the inference VCT (top-k candidates per voxel, slot by slot) vs the masked (Vp, Vp) attention
  matrix of ``vct_fuse(..., return_weights=True)``;
* the fisheye encoder with its residual stack channels-last (as the model runs it) vs in the
  standard layout;
* on the encoder's and the updater's maps: ``InstanceNorm`` (GroupNorm's kernel) vs
  ``nn.InstanceNorm2d``, ``Conv1x1`` vs a 1x1 ``nn.Conv2d``, the delta head's ``ErpConv2d`` to one
  channel (one product of its taps) vs the padded conv, and ``erp_cat`` vs concatenating then
  wrapping in longitude;
* one ConvGRU step as the model runs it (the 2-D context folded into the gate biases before the
  loop, channels-last maps, gates in place) vs the textbook step on all its inputs in the
  standard layout;
* training, batch 2: the sweep's forward and backward with ``SweepCache`` (the gradient by one
  sparse product per view) vs ``grid_sample``'s own backward; the encoder's forward and backward
  with its residual stack in the standard layout (as the model trains it) vs channels-last; the
  training VCT's forward and backward (Gumbel noise, the hand-written backward) vs autograd
  through the full attention.

The one-shot forms are bound by memory traffic and fresh-page faults rather than arithmetic,
which is why the gap depends on the CPU and on the allocator (``bench_model.py
--no-malloc-tuning``; docs/performance.md).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Callable

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

from _timing import add_malloc_tuning_option, tune_malloc  # noqa: E402

from freeomnimvs_ros.core.config import model_preset
from freeomnimvs_ros.core.model.context import ViewSymmetricFuser
from freeomnimvs_ros.core.model.corr import pair_index, vct_fuse
from freeomnimvs_ros.core.model.extractor import FisheyeEncoder, SweepCache, sweep_features
from freeomnimvs_ros.core.model.layers import (
    Conv1x1, ErpConv2d, InstanceNorm, circular_pad_width, erp_cat, pointwise_mlp, sum_of_products,
)
from freeomnimvs_ros.core.model.update import ConvGRU


def gru_step_textbook(gru: ConvGRU, h: torch.Tensor, x: list[torch.Tensor], cz: torch.Tensor,
                      cr: torch.Tensor, cq: torch.Tensor) -> torch.Tensor:
    """The ConvGRU step written out: each gate a padded conv of [h, x] (all inputs, standard layout)."""
    def conv(layer: ErpConv2d, inputs: list[torch.Tensor]) -> torch.Tensor:
        return torch.nn.Conv2d.forward(layer, circular_pad_width(torch.cat(inputs, dim=1), 1))

    z = torch.sigmoid(conv(gru.convz, [h, *x]) + cz)
    r = torch.sigmoid(conv(gru.convr, [h, *x]) + cr)
    q = torch.tanh(conv(gru.convq, [r * h, *x]) + cq)
    return (1 - z) * h + z * q


def _median_ms(fn: Callable[[], torch.Tensor], runs: int) -> tuple[float, torch.Tensor]:
    out = fn()  # warm-up
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1000, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's default)")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--views", type=int, default=4)
    add_malloc_tuning_option(ap)
    args = ap.parse_args()
    allocator = tune_malloc(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = model_preset(args.preset)
    b, v, c = 1, args.views, cfg.feature_channels
    d, h, w = cfg.sweep_num_invdepth, cfg.sweep_erp.height, cfg.sweep_erp.width
    gen = torch.Generator().manual_seed(0)
    swept = torch.randn(b, v, c, d * h * w, generator=gen)  # (B, V, C, N)
    weights = torch.rand(b, v, 1, d * h * w, generator=gen)  # (B, V, 1, N)
    score = ViewSymmetricFuser(c).score.eval()
    print(f"sweep volume (B, V, C, N) = {tuple(swept.shape)} ({swept.numel() * 4 / 2**20:.0f} MiB fp32), "
          f"threads={torch.get_num_threads()}, allocator: {allocator or 'unchanged'}")

    pairs = pair_index(v)
    view_valid = torch.rand(b, v, d * h * w, generator=gen) < 0.6
    pair_valid = view_valid[:, pairs[:, 0]] & view_valid[:, pairs[:, 1]]  # (B, Vp, N)
    pair_corr = (torch.rand(pair_valid.shape, generator=gen) * 2 - 1) * pair_valid
    enc = torch.randn(4, cfg.encoder_width, cfg.input_height // 2, cfg.input_width // 2, generator=gen)
    encoder = FisheyeEncoder(cfg.in_channels, c, cfg.encoder_width, cfg.encoder_dilations).eval()
    fisheyes = torch.rand(v, cfg.in_channels, cfg.input_height, cfg.input_width, generator=gen) * 2 - 1
    norm, norm_ref = InstanceNorm(cfg.encoder_width), torch.nn.InstanceNorm2d(cfg.encoder_width, affine=True)
    hid = cfg.hidden_channels
    corr_ch = cfg.corr_levels * (2 * cfg.corr_radius + 1)
    lookups = torch.randn(b, corr_ch, h, w, generator=gen)
    hidden = torch.randn(b, hid, h, w, generator=gen)
    conv1x1 = Conv1x1(corr_ch, 32)
    delta = ErpConv2d(hid, 1, 3)
    gru_inputs = [hidden, torch.randn(b, 31, h, w, generator=gen), torch.randn(b, 1, h, w, generator=gen),
                  torch.randn(b, cfg.context_channels, h, w, generator=gen)]
    gru = ConvGRU(hid, 32 + cfg.context_channels).eval()
    gates = [torch.randn(b, hid, h, w, generator=gen) for _ in range(3)]
    cl = torch.channels_last
    with torch.inference_mode():  # once per forward pass in the model, before the loop: not timed
        biases_cl = [t.contiguous(memory_format=cl) for t in gru.fold_constant_input(gru_inputs[3], *gates)]
    hidden_cl = hidden.contiguous(memory_format=cl)

    cases = {
        "view fuser MLP (2 x 1x1 conv)": (
            lambda: pointwise_mlp(score, swept.view(b * v, c, -1)),
            lambda: score(swept.view(b * v, c, d * h, w)).flatten(2),
        ),
        "weighted sum over views": (
            lambda: sum_of_products(weights, swept, dim=1),
            lambda: (weights * swept).sum(dim=1),
        ),
        "squared norms over channels": (
            lambda: sum_of_products(swept, swept, dim=2),
            lambda: (swept * swept).sum(dim=2),
        ),
        "dot products of the view pairs": (
            lambda: torch.stack([sum_of_products(swept[:, i], swept[:, j], dim=1)
                                 for i in range(v) for j in range(i + 1, v)], dim=1),
            lambda: torch.stack([torch.linalg.vecdot(swept[:, i], swept[:, j], dim=1)
                                 for i in range(v) for j in range(i + 1, v)], dim=1),
        ),
        f"inference VCT, top-{cfg.topk}": (
            lambda: vct_fuse(pair_corr, pair_valid, 0.1, cfg.topk)[0],
            lambda: vct_fuse(pair_corr, pair_valid, 0.1, cfg.topk, return_weights=True)[0],
        ),
        "fisheye encoder, channels-last": (
            lambda: encoder(fisheyes), lambda: encoder.head(encoder.blocks(encoder.stem(fisheyes))),
        ),
        "instance norm, encoder maps": (lambda: norm(enc), lambda: norm_ref(enc)),
        "1x1 conv, motion encoder": (
            lambda: conv1x1(lookups, channels_last=True),
            lambda: torch.nn.functional.conv2d(lookups, conv1x1.weight, conv1x1.bias),
        ),
        "3x3 conv to 1 channel, delta head": (
            lambda: delta(hidden),
            lambda: torch.nn.Conv2d.forward(delta, circular_pad_width(hidden, 1)),
        ),
        "padded concat, GRU input": (
            lambda: erp_cat(gru_inputs, 1),
            lambda: circular_pad_width(torch.cat(gru_inputs, dim=1), 1),
        ),
        "ConvGRU step, context folded": (
            lambda: gru(hidden_cl, gru_inputs[1:3], *biases_cl),
            lambda: gru_step_textbook(gru, hidden, gru_inputs[1:], *gates),
        ),
    }
    print(f"{'operation':34s} {'model form':>11s} {'one-shot':>10s} {'speed-up':>9s}  max |diff|")
    with torch.inference_mode():
        for name, (model_form, one_shot) in cases.items():
            t_model, out_model = _median_ms(model_form, args.runs)
            t_ref, out_ref = _median_ms(one_shot, args.runs)
            diff = (out_model - out_ref).abs().max().item()
            print(f"{name:34s} {t_model:9.1f} ms {t_ref:7.1f} ms {t_ref / t_model:8.1f}x  {diff:.1e}")
    # training (autograd on): the sweep of a batch of 2, forward + backward to the feature maps
    hf, wf = cfg.input_height // 2, cfg.input_width // 2
    maps = torch.randn(2, v, c, hf, wf, generator=gen, requires_grad=True)
    grid = torch.rand(v, d, h, w, 2, generator=gen) * 2 - 1
    grid_valid = torch.rand(v, d, h, w, generator=gen) < 0.6
    grad_out = torch.randn(2, v, c, d, h, w, generator=gen)
    backward = SweepCache()
    sweep_features(maps, grid, grid_valid, None, backward)  # builds the matrices, once per grid in training: not timed
    t_model, out_model = _median_ms(
        lambda: torch.autograd.grad(sweep_features(maps, grid, grid_valid, None, backward), maps, grad_out)[0],
        args.runs)
    t_ref, out_ref = _median_ms(
        lambda: torch.autograd.grad(sweep_features(maps, grid, grid_valid), maps, grad_out)[0], args.runs)
    diff = (out_model - out_ref).abs().max().item()
    print(f"{'sweep fwd + bwd, batch 2':34s} {t_model:9.1f} ms {t_ref:7.1f} ms {t_ref / t_model:8.1f}x  {diff:.1e}")
    # the encoder of a batch of 2 (2 V fisheyes), forward + backward: the gradient of its first conv
    batch_fisheyes = torch.rand(2 * v, cfg.in_channels, cfg.input_height, cfg.input_width, generator=gen)
    grad_maps = torch.randn(2 * v, c, hf, wf, generator=gen)
    stem_weight = encoder.stem[0].weight

    def encoder_grad(channels_last: bool) -> torch.Tensor:
        if channels_last:  # the stack in the layout the model uses at inference
            y = encoder.stem(batch_fisheyes).contiguous(memory_format=torch.channels_last)
            out = encoder.head(encoder.blocks(y))
        else:
            out = encoder(batch_fisheyes)  # autograd on: the standard layout
        return torch.autograd.grad(out, stem_weight, grad_maps)[0]

    t_model, out_model = _median_ms(lambda: encoder_grad(False), args.runs)
    t_ref, out_ref = _median_ms(lambda: encoder_grad(True), args.runs)
    diff = ((out_model - out_ref).abs().max() / out_ref.abs().max()).item()  # relative: a sum over many pixels
    print(f"{'encoder fwd + bwd, batch 2':34s} {t_model:9.1f} ms {t_ref:7.1f} ms {t_ref / t_model:8.1f}x  {diff:.1e}")
    # the training VCT, batch 2, same noise for both forms (one generator seed per call)
    corr2 = pair_corr.expand(2, -1, -1).reshape(2, -1, d, h, w).clone().requires_grad_()
    valid2 = pair_valid.expand(2, -1, -1).reshape(2, -1, d, h, w)
    tau = torch.tensor(0.1, requires_grad=True)
    grad_fused = torch.randn(2, d, h, w, generator=gen)

    def vct_train(full_attention: bool) -> torch.Tensor:
        fused = vct_fuse(corr2, valid2, tau, cfg.topk, training=True, return_weights=full_attention,
                         generator=torch.Generator().manual_seed(1))[0]
        return torch.autograd.grad(fused, corr2, grad_fused)[0]

    t_model, out_model = _median_ms(lambda: vct_train(False), args.runs)
    t_ref, out_ref = _median_ms(lambda: vct_train(True), args.runs)
    diff = (out_model - out_ref).abs().max().item()
    print(f"{'training VCT fwd + bwd, batch 2':34s} {t_model:9.1f} ms {t_ref:7.1f} ms {t_ref / t_model:8.1f}x  {diff:.1e}")


if __name__ == "__main__":
    main()
