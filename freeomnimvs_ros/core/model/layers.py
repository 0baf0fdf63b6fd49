"""ERP building blocks shared by the model: seam-free convs and depth sampling.

Every 2D conv on the ERP grid wraps around in longitude (width) and zero-pads
in latitude (height), so column 0 and column w-1 are neighbours (DESIGN.md
section 7, "the ERP seam").
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn


def circular_pad_width(x: torch.Tensor, pad: int) -> torch.Tensor:
    """Wrap ``pad`` columns around in longitude: (B, C, H, W) -> (B, C, H, W + 2 pad)."""
    if pad == 0:
        return x
    return torch.cat([x[..., -pad:], x, x[..., :pad]], dim=-1)


def channels_last_maps() -> bool:
    """Whether the model keeps its CPU feature maps channels-last: only when autograd is off (inference).

    The one place that decides it, for the encoder's residual stack and the updater (``erp_cat``,
    the model's loop and the motion encoder ask here). At inference oneDNN's 3x3 convs run faster
    in that layout: the encoder as a whole in about 0.85x the time, the updater's convs in about
    0.8x (``benchmarks/bench_sweep_ops.py``). In training both stay in the standard layout:
    GroupNorm's channels-last backward is about 6x slower and, at the encoder's map size, gave
    weight gradients 0.2-1.5 % off float64 (the encoder's forward + backward: 0.71x the time in
    the standard layout); the updater gained nothing (1.03x), and the backward of copies into
    slices of a preallocated result clones the whole result's gradient once per copy.
    """
    return not torch.is_grad_enabled()


def erp_cat(tensors: Sequence[torch.Tensor], pad: int) -> torch.Tensor:
    """``circular_pad_width(torch.cat(tensors, dim=1), pad)`` written in one pass: (B, sum C, H, W + 2 pad).

    Each input is copied once into its channels of the padded result, and the wrap-around columns
    are filled from those (:func:`wrap_in_place`); concatenating and then padding writes every channel twice (on CPU the
    updater's concatenations cost about as much as its smaller convs). The one-pass result is
    channels-last (:func:`channels_last_maps`). When autograd is on, it concatenates and pads
    instead, in the inputs' layout.
    """
    if not channels_last_maps():
        return circular_pad_width(torch.cat(list(tensors), dim=1), pad)
    b, _, h, w = tensors[0].shape
    dtype = tensors[0].dtype
    for t in tensors[1:]:
        dtype = torch.promote_types(dtype, t.dtype)
    out = torch.empty(
        b, sum(t.shape[1] for t in tensors), h, w + 2 * pad, dtype=dtype, device=tensors[0].device,
        memory_format=torch.channels_last)
    start = 0
    for t in tensors:
        out[:, start:start + t.shape[1], :, pad:pad + w].copy_(t)
        start += t.shape[1]
    return wrap_in_place(out, pad)


def wrap_in_place(x_padded: torch.Tensor, pad: int) -> torch.Tensor:
    """Fill the ``pad`` wrap-around columns on each side of x_padded (B, C, H, W + 2 pad) from its
    interior, in place (no autograd: the wrap columns are overwritten). Returns x_padded."""
    if pad:
        w = x_padded.shape[-1] - 2 * pad
        x_padded[..., :pad].copy_(x_padded[..., w:w + pad])
        x_padded[..., pad + w:].copy_(x_padded[..., pad:2 * pad])
    return x_padded


class ErpConv2d(nn.Conv2d):
    """``nn.Conv2d`` with 'same' padding: circular in longitude, zero in latitude.

    The wrap-around is one concatenation; the zero latitude padding is left to the conv.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 1,
        dilation: int = 1,
        bias: bool = True,
    ) -> None:
        pad = dilation * (kernel_size - 1) // 2
        super().__init__(
            in_channels, out_channels, kernel_size, stride=stride, padding=(pad, 0),
            dilation=dilation, bias=bias,
        )
        self._pad_w = pad

    @property
    def pad_width(self) -> int:
        """Columns wrapped around on each side (what :meth:`forward_padded` expects)."""
        return self._pad_w

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, Cin, H, W) -> (B, Cout, H/s, W/s)
        if self.out_channels <= 2 and self.stride == (1, 1) and self.groups == 1:
            return self._forward_by_taps(x)
        return super().forward(circular_pad_width(x, self._pad_w))

    def forward_padded(self, x_padded: torch.Tensor, in_channels: int | None = None) -> torch.Tensor:
        """The conv of an input already wrapped by ``pad_width`` columns (e.g. from :func:`erp_cat`).

        ``in_channels``: x_padded holds only the first ``in_channels`` inputs, and the conv uses the
        matching part of its weight (the rest's share is added by the caller, e.g. as a bias map).
        """
        if in_channels is None or in_channels == self.in_channels:
            return super().forward(x_padded)
        return F.conv2d(x_padded, self.weight[:, :in_channels], self.bias, self.stride, self.padding,
                        self.dilation, self.groups)

    def _forward_by_taps(self, x: torch.Tensor) -> torch.Tensor:
        """The conv as one matrix product for all kernel taps, then a shifted sum of the tap maps.

        oneDNN runs a 3x3 conv to one output channel (the delta head) at a few GFLOP/s on CPU;
        here the product is (taps * Cout, Cin) @ (Cin, H * W), and the shifts only move the
        small tap maps. Same result as the conv to float rounding.
        """
        b, _, h, w = x.shape
        kh, kw = self.kernel_size
        dh, dw = self.dilation
        cout = self.out_channels
        weight = self.weight.permute(2, 3, 0, 1).reshape(kh * kw * cout, -1).to(x.dtype)  # (taps * Cout, Cin)
        pixels = channels_last_pixels(x)
        if pixels is None:
            # bmm, not matmul: matmul of a weight that requires grad with a batch takes a slower path
            taps = torch.bmm(weight.expand(b, -1, -1), x.flatten(2)).view(b, kh * kw * cout, h, w)
        else:  # (B, H*W, taps * Cout), returned as a channels-last (B, taps * Cout, H, W) map
            taps = torch.bmm(pixels, weight.t().expand(b, -1, -1)).view(b, h, w, -1).permute(0, 3, 1, 2)
        pad_h = self.padding[0]
        taps = F.pad(circular_pad_width(taps, self._pad_w), (0, 0, pad_h, pad_h)).view(
            b, kh, kw, cout, h + 2 * pad_h, w + 2 * self._pad_w)
        # out-of-place sums of views: in-place adds into slices would make autograd clone per add
        out = sum(taps[:, i, j, :, i * dh:i * dh + h, j * dw:j * dw + w] for i in range(kh) for j in range(kw))
        return out if self.bias is None else out + self.bias.to(out.dtype)[:, None, None]


class Conv1x1(nn.Conv2d):
    """``nn.Conv2d`` with a 1x1 kernel, run as a matrix product over the pixels.

    On CPU, oneDNN runs 1x1 convs with few channels on the small ERP grid 2-3x slower than the
    product (the motion encoder's correlation conv runs every iteration). Same parameters and
    result as the conv (to float rounding).
    """

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True) -> None:
        super().__init__(in_channels, out_channels, 1, bias=bias)

    def forward(self, x: torch.Tensor, channels_last: bool | None = None) -> torch.Tensor:
        """(B, Cin, H, W) -> (B, Cout, H, W), in x's layout, or channels-last when ``channels_last``."""
        b, _, h, w = x.shape
        pixels = channels_last_pixels(x)
        if pixels is None and not channels_last:
            return conv1x1_as_bmm(self, x.flatten(2)).view(b, self.out_channels, h, w)
        if pixels is None:  # a transposed operand: BLAS reads it in place, no reorder either
            pixels = x.flatten(2).transpose(1, 2)
        # the product on (B, H*W, Cin) pixels writes the channels-last (B, H*W, Cout) map directly
        weight = self.weight.flatten(1).t().to(x.dtype).expand(b, -1, -1)  # (B, Cin, Cout)
        out = torch.bmm(pixels, weight)  # (B, H*W, Cout)
        if self.bias is not None:
            out = out.add_(self.bias.to(x.dtype))
        return out.view(b, h, w, self.out_channels).permute(0, 3, 1, 2)


def channels_last_pixels(x: torch.Tensor) -> torch.Tensor | None:
    """A channels-last (B, C, H, W) map as its (B, H*W, C) pixel matrix (a view), or None when
    x is in the standard layout (or neither): what the 1x1 products read without a reorder."""
    if x.dim() != 4 or x.is_contiguous() or not x.is_contiguous(memory_format=torch.channels_last):
        return None
    b, c, h, w = x.shape
    return x.permute(0, 2, 3, 1).reshape(b, h * w, c)


def conv1x1_as_bmm(conv: nn.Conv2d | nn.Conv3d, x: torch.Tensor) -> torch.Tensor:
    """A 1x1 (or 1x1x1) conv with its own weight and bias on flattened pixels: (N, Cin, P) -> (N, Cout, P).

    One batched matrix product. bmm, not matmul: matmul of a weight that requires grad with a
    batch takes a path about 3x slower on CPU (``benchmarks/bench_sweep_ops.py``).
    """
    weight = conv.weight.flatten(1).to(x.dtype).expand(x.shape[0], -1, -1)  # (N, Cout, Cin)
    out = torch.bmm(weight, x)
    if conv.bias is not None:  # in place: the product is fresh, and bmm's backward does not read it
        out = out.add_(conv.bias.to(x.dtype)[:, None])
    return out


class InstanceNorm(nn.GroupNorm):
    """Instance norm with a learned scale and shift: GroupNorm with one group per channel.

    The same statistics and parameters (``weight``, ``bias``) as ``nn.InstanceNorm2d(affine=True)``,
    whose checkpoints load unchanged; GroupNorm's CPU kernel was about 3x faster on the encoder's
    (4, 32, 120, 125) maps (InstanceNorm2d reshapes to a batch norm over N * C channels).
    """

    def __init__(self, channels: int, eps: float = 1e-5) -> None:
        super().__init__(channels, channels, eps=eps, affine=True)


def erp_convs_on_one_input(
    convs: Sequence[ErpConv2d], x: torch.Tensor, padded: bool = False, in_channels: int | None = None,
) -> list[torch.Tensor]:
    """``[conv(x) for conv in convs]`` as one convolution: one wrap-around pad, weights stacked.

    The convs must share kernel, stride, dilation and input channels (the ConvGRU's update and
    reset gates). One conv with their output channels together runs faster on CPU than each alone,
    and the input is padded once; the weights stay the convs' own (checkpoints are unchanged).
    ``padded``: x is already wrapped by the convs' ``pad_width`` columns. ``in_channels``: x holds
    only the convs' first inputs (as in :meth:`ErpConv2d.forward_padded`).
    """
    def geometry(conv: ErpConv2d) -> tuple:
        return conv.in_channels, conv.kernel_size, conv.stride, conv.padding, conv.dilation, conv.groups

    first = convs[0]
    for conv in convs[1:]:
        if geometry(conv) != geometry(first):
            raise ValueError(f"erp_convs_on_one_input: {conv} does not match {first}")
    n = first.in_channels if in_channels is None else in_channels
    weight = torch.cat([conv.weight[:, :n] for conv in convs])
    bias = None if first.bias is None else torch.cat([conv.bias for conv in convs])
    x = x if padded else circular_pad_width(x, first.pad_width)
    out = F.conv2d(x, weight, bias, first.stride, first.padding, first.dilation, first.groups)
    return list(out.split([conv.out_channels for conv in convs], dim=1))


def sum_of_products(a: torch.Tensor, b: torch.Tensor, dim: int) -> torch.Tensor:
    """``(a * b).sum(dim)`` (broadcasting), accumulated one slice of ``dim`` at a time.

    The one-shot form materialises the full-size product first; for the (B, V, C, D*h*w) sweep
    volume that temporary is tens of MB, and on CPU writing it (faulting in fresh pages) costs
    several times the arithmetic. The accumulation keeps one output-sized buffer. Differentiable:
    ``unbind`` hands each slice's gradient back in one stack.
    """
    if a.shape[dim] != b.shape[dim]:
        raise ValueError(f"sum_of_products: dim {dim} has size {a.shape[dim]} in a and {b.shape[dim]} in b")
    a_slices, b_slices = a.unbind(dim), b.unbind(dim)
    out = a_slices[0] * b_slices[0]
    for a_k, b_k in zip(a_slices[1:], b_slices[1:]):
        out = out.addcmul_(a_k, b_k)
    return out


def pointwise_mlp(layers: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """Run a stack of 1x1 (or 1x1x1) convs and activations on flattened voxels: (N, Cin, P) -> (N, Cout, P).

    Each conv is applied as a batched matrix product with its own weight and bias, so the result is
    that of the convs on the grid (to float rounding) and checkpoints are unchanged. The reason:
    on CPU, oneDNN runs a 1x1 conv with few channels over a large grid through layout reorders; the
    view fuser's two 1x1 convs on the (4, 16, 221184) sweep volume took about 300 ms of a 1.1 s forward
    pass on an AVX512 CPU without AMX (``benchmarks/bench_sweep_ops.py`` times both forms).
    """
    for layer in layers:
        if isinstance(layer, (nn.Conv2d, nn.Conv3d)):
            if any(k != 1 for k in layer.kernel_size) or layer.groups != 1:
                raise ValueError(f"pointwise_mlp needs 1x1 convs without groups, got {layer}")
            x = conv1x1_as_bmm(layer, x)
        else:
            x = layer(x)
    return x


def sample_depth(volume: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Linear interpolation of ``volume`` (B, C, D, H, W) along depth at ``d`` (B, K, H, W).

    ``d`` is a continuous index into the D axis; positions outside [0, D-1]
    read zeros (zero padding, like ``grid_sample``). Returns (B, C, K, H, W).
    Differentiable w.r.t. ``volume`` and ``d``. One gather for both neighbours.
    """
    b, c, depth, h, w = volume.shape
    k = d.shape[1]
    d0 = torch.floor(d)
    frac = d - d0
    idx = torch.cat([d0, d0 + 1.0], dim=1).long()  # (B, 2K, H, W): lower and upper neighbour
    inside = (idx >= 0) & (idx < depth)
    weight = torch.cat([1.0 - frac, frac], dim=1) * inside  # (B, 2K, H, W)
    gathered = torch.gather(volume, 2, idx.clamp(0, depth - 1).unsqueeze(1).expand(b, c, 2 * k, h, w))
    return (gathered * weight.unsqueeze(1)).view(b, c, 2, k, h, w).sum(dim=2)


def convex_upsample(x: torch.Tensor, mask: torch.Tensor, factor: int = 2) -> torch.Tensor:
    """Convex upsampling (RAFT): each fine pixel is a softmax-weighted mix of a 3x3 coarse window.

    x: (B, C, h, w); mask: (B, 9 * factor**2, h, w) logits. The window wraps in
    longitude and replicates in latitude. Returns (B, C, factor*h, factor*w); the
    output of a map with values in [a, b] stays in [a, b].
    """
    b, c, h, w = x.shape
    weights = torch.softmax(mask.view(b, 1, 9, factor, factor, h, w), dim=2)
    padded = F.pad(circular_pad_width(x, 1), (0, 0, 1, 1), mode="replicate")
    windows = F.unfold(padded, kernel_size=3)  # (B, C*9, h*w)
    windows = windows.view(b, c, 9, 1, 1, h, w)
    up = (weights * windows).sum(dim=2)  # (B, C, f, f, h, w)
    return up.permute(0, 1, 4, 2, 5, 3).reshape(b, c, factor * h, factor * w)


def straight_through_clamp(x: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """Clamp the value to [lo, hi] but pass the gradient through unchanged."""
    return x + (x.clamp(lo, hi) - x).detach()
