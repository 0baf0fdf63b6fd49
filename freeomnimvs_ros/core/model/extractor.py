"""Stage 1: shared fisheye encoder and the spherical sweep of its features."""

from __future__ import annotations

import collections
import warnings
from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .layers import Conv1x1, InstanceNorm, channels_last_maps


class ResidualBlock(nn.Module):
    """Two 3x3 convs (same dilation) with instance norm and an identity skip."""

    def __init__(self, channels: int, dilation: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation)
        self.norm1 = InstanceNorm(channels)
        self.norm2 = InstanceNorm(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (N, C, H, W) -> (N, C, H, W)
        y = F.relu(self.norm1(self.conv1(x)), inplace=True)  # in place: fresh tensors, not saved for backward
        y = self.norm2(self.conv2(y))
        return (x + y).relu_()


class FisheyeEncoder(nn.Module):
    """Shared per-view CNN: 3x3 stride-2 stem, dilated residual stack, 1x1 head to C channels.

    Input (N, in_channels, H, W) in [-1, 1]; output (N, out_channels, H/2, W/2).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        width: int = 32,
        dilations: Sequence[int] = (1, 2, 4),
    ) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, width, 3, stride=2, padding=1),
            InstanceNorm(width),
            nn.ReLU(inplace=True),
        )
        self.blocks = nn.Sequential(*[ResidualBlock(width, int(d)) for d in dilations])
        self.head = Conv1x1(width, out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # At inference the residual stack runs channels-last, where oneDNN's dilated 3x3 convs on
        # these maps are faster on CPU; in training it stays in the standard layout, where GroupNorm's
        # backward is much faster (:func:`channels_last_maps`). The stem's 1-channel input has no
        # layout to choose.
        y = self.stem(x)
        if channels_last_maps():
            y = y.contiguous(memory_format=torch.channels_last)
        return self.head(self.blocks(y))


def sweep_features(
    feats: torch.Tensor,
    grid: torch.Tensor,
    grid_valid: torch.Tensor,
    view_present: torch.Tensor | None = None,
    cache: SweepCache | None = None,
) -> torch.Tensor:
    """Sample per-view feature maps onto the spherical sweep volume.

    feats: (B, V, C, Hf, Wf); grid: (V, D, h, w, 2) normalised (x=col, y=row),
    align_corners=False; grid_valid: (V, D, h, w) bool (in the camera's field of view);
    view_present: (B, V) bool or None (all present); cache: the model's :class:`SweepCache`,
    which keeps the masked grid between passes and computes the gradient w.r.t. feats on CPU
    (same values).
    Returns (B, V, C, D, h, w); voxels outside the field of view or of an absent view are exactly zero.
    """
    b, v, c, hf, wf = feats.shape
    _, d, h, w, _ = grid.shape
    if view_present is not None:  # zero the small feature maps, not the large volume
        feats = feats * view_present.to(feats.dtype)[:, :, None, None, None]
    cached = cache is not None and not grid.requires_grad
    # Under autocast the sampling coordinates stay fp32 (grid_sample then samples in fp32): in bf16
    # they would be off by up to 0.004 of the image width, 0.4 px of a paper-size feature map.
    grid_dtype = torch.float32 if torch.is_autocast_enabled(feats.device.type) else feats.dtype
    masked = cache.masked_grid(grid, grid_valid, grid_dtype) if cached else _masked_grid(grid, grid_valid, grid_dtype)
    if cached and feats.requires_grad and torch.is_grad_enabled() and feats.device.type == "cpu":
        transposed = cache.matrices(grid, grid_valid, hf, wf, feats.dtype)
        return _SweepSample.apply(feats, masked, transposed).view(b, v, c, d, h, w)
    return _grid_sample_views(feats, masked).view(b, v, c, d, h, w)


def _masked_grid(grid: torch.Tensor, grid_valid: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(V, D, h, w, 2) grid -> (V, D*h, w, 2) in ``dtype``, out-of-view samples moved far off the image.

    There zero padding returns exactly 0: cheaper than masking the (B, V, C, D, h, w) volume and
    its gradient."""
    v, d, h, w, _ = grid.shape
    masked = grid.to(dtype).masked_fill(~grid_valid.to(torch.bool).unsqueeze(-1), 4.0)
    return masked.reshape(v, d * h, w, 2)


def _grid_sample_views(feats: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """feats (B, V, C, Hf, Wf) sampled at grid (V, M, w, 2): (B, V, C, M, w), a transposed view."""
    b, v, c, hf, wf = feats.shape
    src = feats.transpose(0, 1).reshape(v, b * c, hf, wf)  # views as the batch of grid_sample
    out = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.view(v, b, c, *grid.shape[1:3]).transpose(0, 1)


class SweepCache:
    """What the sweep of a fixed grid needs on every pass, built once and kept on the model.

    * The grid with its out-of-view samples moved off the image (:meth:`masked_grid`), which
      every pass samples at: masking it again took about 14 ms per pass on the 2-core CPU.
    * On CPU in training, the sampling as one sparse matrix per view, transposed
      (:meth:`matrices`): its backward. For a fixed grid, bilinear sampling is linear in the
      features: view v's samples are S_v (N x Hf*Wf) times its feature map, with four fixed
      weights per sample, and the gradient w.r.t. the map is S_v^T times the output's gradient.
      ``grid_sample``'s CPU backward scatters that sample by sample: the sweep's forward +
      backward at batch 2 took 1185 ms on a 2-core CPU, 366 ms with the sparse products
      (``benchmarks/bench_sweep_ops.py``). The matrices take about 0.8 s to build; CUDA keeps
      ``grid_sample``'s own backward.

    The sweep table is fixed for a rig, so both are rebuilt only when ``grid`` or ``grid_valid``
    is another tensor or was modified (or the dtype or map size changes). Those of the last
    ``capacity`` grids are kept (training with calibration jitter sweeps with a few grids in
    turn; a matrix set of the cpu preset is about 40 MB). The keyed tensors are kept alive, so
    their ids cannot be reused by other tensors.
    """

    def __init__(self, capacity: int = 1) -> None:
        if capacity < 1:
            raise ValueError(f"SweepCache capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        # key -> (the value, the keyed tensors kept alive); the most recently used last
        self._masked: collections.OrderedDict[tuple, tuple[torch.Tensor, tuple]] = collections.OrderedDict()
        self._matrices: collections.OrderedDict[tuple, tuple[list[torch.Tensor], tuple]] = collections.OrderedDict()

    def _kept(self, table: collections.OrderedDict, key: tuple, build: Any, refs: tuple) -> Any:
        if key in table:
            table.move_to_end(key)
            return table[key][0]
        value = build()
        table[key] = (value, refs)
        while len(table) > self.capacity:
            table.popitem(last=False)
        return value

    def masked_grid(self, grid: torch.Tensor, grid_valid: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """The (V, D*h, w, 2) grid as :func:`sweep_features` samples it, in ``dtype``."""
        key = (id(grid), grid._version, id(grid_valid), grid_valid._version, dtype, grid.device)
        return self._kept(self._masked, key, lambda: _masked_grid(grid, grid_valid, dtype), (grid, grid_valid))

    def matrices(
        self, grid: torch.Tensor, grid_valid: torch.Tensor, hf: int, wf: int, dtype: torch.dtype
    ) -> list[torch.Tensor]:
        """S_v^T (Hf*Wf, N) in CSR for each view of the masked grid (feature maps Hf x Wf)."""
        dtype = torch.float64 if dtype == torch.float64 else torch.float32  # sparse products: no bf16
        key = (id(grid), grid._version, id(grid_valid), grid_valid._version, hf, wf, dtype)

        def build() -> list[torch.Tensor]:
            return [_transposed_sampling(view_grid, hf, wf) for view_grid in self.masked_grid(grid, grid_valid, dtype)]

        return self._kept(self._matrices, key, build, (grid, grid_valid))


def _transposed_sampling(grid: torch.Tensor, hf: int, wf: int) -> torch.Tensor:
    """S^T (Hf*Wf, N) in CSR for one view's grid (..., 2): bilinear, zeros outside, align_corners=False,
    with grid_sample's weights ((x0 + 1 - x) (y0 + 1 - y) for the top-left tap, and so on)."""
    g = grid.reshape(-1, 2)
    x = ((g[:, 0] + 1) * wf - 1) / 2  # pixel coordinates, as grid_sample unnormalises them
    y = ((g[:, 1] + 1) * hf - 1) / 2
    x0, y0 = torch.floor(x), torch.floor(y)
    sample = torch.arange(g.shape[0], device=g.device)
    rows, cols, values = [], [], []
    for dy, wy in ((0, y0 + 1 - y), (1, y - y0)):
        for dx, wx in ((0, x0 + 1 - x), (1, x - x0)):
            xi, yi = x0 + dx, y0 + dy
            keep = (xi >= 0) & (xi < wf) & (yi >= 0) & (yi < hf)
            rows.append((yi * wf + xi)[keep].long())
            cols.append(sample[keep])
            values.append((wx * wy)[keep])
    coo = torch.sparse_coo_tensor(torch.stack([torch.cat(rows), torch.cat(cols)]), torch.cat(values),
                                  (hf * wf, g.shape[0]), check_invariants=True)  # once per grid: checked
    with warnings.catch_warnings():  # "sparse CSR support is in beta": the two operations used here are tested
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        return coo.coalesce().to_sparse_csr()


class _SweepSample(torch.autograd.Function):
    """The sweep's ``grid_sample`` with a fixed grid; backward by S_v^T products per batch item and view."""

    @staticmethod
    def forward(ctx, feats: torch.Tensor, grid: torch.Tensor, transposed: list[torch.Tensor]) -> torch.Tensor:
        ctx.transposed = transposed
        ctx.feats_shape, ctx.feats_dtype = feats.shape, feats.dtype
        return _grid_sample_views(feats, grid)  # (B, V, C, M, w)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        b, v, c, hf, wf = ctx.feats_shape
        # per (batch item, view): its (C, N) gradient is a view, not a reshaped copy of the volume's
        g = grad_out.to(ctx.transposed[0].dtype).reshape(b, v, c, -1)
        grad = torch.stack([torch.stack([s_t @ g[i, k].t() for k, s_t in enumerate(ctx.transposed)])
                            for i in range(b)])  # (B, V, Hf*Wf, C)
        return grad.transpose(2, 3).reshape(b, v, c, hf, wf).to(ctx.feats_dtype), None, None
