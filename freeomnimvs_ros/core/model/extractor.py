"""Stage 1: shared fisheye encoder and the spherical sweep of its features."""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .layers import Conv1x1, InstanceNorm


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
        # The residual stack runs channels-last: oneDNN's dilated 3x3 convs on these maps are faster
        # on CPU in that layout (benchmarks/bench_sweep_ops.py). The stem's 1-channel input has no
        # layout to choose, and the 1x1 head returns a standard contiguous map.
        return self.head(self.blocks(self.stem(x).contiguous(memory_format=torch.channels_last)))


def sweep_features(
    feats: torch.Tensor, grid: torch.Tensor, grid_valid: torch.Tensor, view_present: torch.Tensor | None = None
) -> torch.Tensor:
    """Sample per-view feature maps onto the spherical sweep volume.

    feats: (B, V, C, Hf, Wf); grid: (V, D, h, w, 2) normalised (x=col, y=row),
    align_corners=False; grid_valid: (V, D, h, w) bool (in the camera's field of view);
    view_present: (B, V) bool or None (all present).
    Returns (B, V, C, D, h, w); voxels outside the field of view or of an absent view are exactly zero.
    """
    b, v, c, hf, wf = feats.shape
    _, d, h, w, _ = grid.shape
    if view_present is not None:  # zero the small feature maps, not the large volume
        feats = feats * view_present.to(feats.dtype)[:, :, None, None, None]
    # Out-of-view samples are moved far off the image, where zero padding returns exactly 0:
    # cheaper than masking the (B, V, C, D, h, w) volume and its gradient.
    grid = grid.to(feats.dtype).masked_fill(~grid_valid.to(torch.bool).unsqueeze(-1), 4.0)
    src = feats.transpose(0, 1).reshape(v, b * c, hf, wf)  # views as the batch of grid_sample
    out = F.grid_sample(
        src, grid.reshape(v, d * h, w, 2), mode="bilinear", padding_mode="zeros", align_corners=False,
    )  # (V, B*C, D*h, w)
    return out.view(v, b, c, d, h, w).transpose(0, 1)  # (B, V, C, D, h, w)
