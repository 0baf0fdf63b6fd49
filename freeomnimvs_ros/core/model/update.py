"""Stage 3 refinement: motion encoder, ConvGRU, delta head and convex-upsampling mask (ERP convs)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .layers import Conv1x1, ErpConv2d, erp_convs_on_one_input


class ConvGRU(nn.Module):
    """ConvGRU with 3x3 seam-free convs and additive context biases (RAFT-Stereo style)."""

    def __init__(self, hidden: int, inputs: int) -> None:
        super().__init__()
        self.convz = ErpConv2d(hidden + inputs, hidden, 3)
        self.convr = ErpConv2d(hidden + inputs, hidden, 3)
        self.convq = ErpConv2d(hidden + inputs, hidden, 3)

    def forward(
        self, h: torch.Tensor, x: torch.Tensor, cz: torch.Tensor, cr: torch.Tensor, cq: torch.Tensor
    ) -> torch.Tensor:  # h (B, hidden, H, W), x (B, inputs, H, W)
        hx = torch.cat([h, x], dim=1)
        z, r = erp_convs_on_one_input((self.convz, self.convr), hx)  # one conv: faster on CPU than two
        z = torch.sigmoid(z + cz)
        r = torch.sigmoid(r + cr)
        q = torch.tanh(self.convq(torch.cat([r * h, x], dim=1)) + cq)
        return (1 - z) * h + z * q


class MotionEncoder(nn.Module):
    """Encodes correlation lookups, the current index and the context sampled at it."""

    def __init__(self, corr_channels: int, context_channels: int, out_channels: int) -> None:
        super().__init__()
        self.corr = nn.Sequential(Conv1x1(corr_channels, out_channels), nn.ReLU(inplace=True))
        self.disp = nn.Sequential(ErpConv2d(1, 16, 3), nn.ReLU(inplace=True))
        self.fuse = ErpConv2d(out_channels + 16 + context_channels, out_channels - 1, 3)

    def forward(self, corr: torch.Tensor, d: torch.Tensor, ctx_at_d: torch.Tensor) -> torch.Tensor:
        x = torch.cat([self.corr(corr), self.disp(d), ctx_at_d], dim=1)
        return torch.cat([F.relu(self.fuse(x)), d], dim=1)  # (B, out_channels, H, W)


class UpdateBlock(nn.Module):
    """One refinement step: h' = GRU(h, [motion, context]); delta index and upsampling mask from h'."""

    def __init__(
        self, corr_channels: int, volume_context: int, context_channels: int, hidden: int, factor: int = 2
    ) -> None:
        super().__init__()
        motion = 64 if hidden >= 64 else 32
        self.encoder = MotionEncoder(corr_channels, volume_context, motion)
        self.gru = ConvGRU(hidden, motion + context_channels)
        self.delta = nn.Sequential(ErpConv2d(hidden, hidden, 3), nn.ReLU(inplace=True), ErpConv2d(hidden, 1, 3))
        self.mask = nn.Sequential(
            ErpConv2d(hidden, hidden, 3), nn.ReLU(inplace=True), Conv1x1(hidden, 9 * factor * factor)
        )

    def forward(
        self,
        h: torch.Tensor,
        gates: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
        ctx2d: torch.Tensor,
        corr: torch.Tensor,
        d: torch.Tensor,
        ctx_at_d: torch.Tensor,
        with_mask: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Returns new hidden (B, hidden, H, W), delta (B, 1, H, W) and mask logits (B, 9f^2, H, W) or None."""
        x = torch.cat([self.encoder(corr, d, ctx_at_d), ctx2d], dim=1)
        h = self.gru(h, x, *gates)
        mask = 0.25 * self.mask(h) if with_mask else None  # 0.25: RAFT's gradient balancing
        return h, self.delta(h), mask
