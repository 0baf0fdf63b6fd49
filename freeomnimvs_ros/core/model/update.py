"""Stage 3 refinement: motion encoder, ConvGRU, delta head and convex-upsampling mask (ERP convs)."""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .layers import Conv1x1, ErpConv2d, erp_cat, erp_convs_on_one_input, wrap_in_place


class ConvGRU(nn.Module):
    """ConvGRU with 3x3 seam-free convs and additive context biases (RAFT-Stereo style)."""

    def __init__(self, hidden: int, inputs: int) -> None:
        super().__init__()
        self.convz = ErpConv2d(hidden + inputs, hidden, 3)
        self.convr = ErpConv2d(hidden + inputs, hidden, 3)
        self.convq = ErpConv2d(hidden + inputs, hidden, 3)

    def forward(
        self, h: torch.Tensor, x: Sequence[torch.Tensor], cz: torch.Tensor, cr: torch.Tensor, cq: torch.Tensor
    ) -> torch.Tensor:
        """h (B, hidden, H, W); x: the input maps, concatenated along channels (B, inputs, H, W) in total."""
        pad = self.convz.pad_width
        hx = erp_cat([h, *x], pad)  # [h, x], wrapped in longitude once for both gate convs
        z, r = erp_convs_on_one_input((self.convz, self.convr), hx, padded=True)  # one conv: faster on CPU
        z = torch.sigmoid(z + cz)
        r = torch.sigmoid(r + cr)
        if torch.is_grad_enabled():
            rhx = erp_cat([r * h, *x], pad)
        else:  # inference: overwrite the h channels of the gates' input, the x channels are the same
            rhx = hx
            rh = rhx[:, : h.shape[1]]
            torch.mul(r, h, out=rh[..., pad:pad + h.shape[-1]])
            wrap_in_place(rh, pad)
        q = torch.tanh(self.convq.forward_padded(rhx) + cq)
        return (1 - z) * h + z * q


class MotionEncoder(nn.Module):
    """Encodes correlation lookups, the current index and the context sampled at it."""

    def __init__(self, corr_channels: int, context_channels: int, out_channels: int) -> None:
        super().__init__()
        self.corr = nn.Sequential(Conv1x1(corr_channels, out_channels), nn.ReLU(inplace=True))
        self.disp = nn.Sequential(ErpConv2d(1, 16, 3), nn.ReLU(inplace=True))
        self.fuse = ErpConv2d(out_channels + 16 + context_channels, out_channels - 1, 3)

    def forward(self, corr: torch.Tensor, d: torch.Tensor, ctx_at_d: torch.Tensor) -> list[torch.Tensor]:
        """The motion features as two maps, (B, out_channels - 1, H, W) and d (B, 1, H, W): the GRU
        concatenates them with its other inputs in one pass."""
        x = erp_cat([self.corr(corr), self.disp(d), ctx_at_d], self.fuse.pad_width)
        return [F.relu(self.fuse.forward_padded(x)), d]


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
        h = self.gru(h, [*self.encoder(corr, d, ctx_at_d), ctx2d], *gates)
        mask = 0.25 * self.mask(h) if with_mask else None  # 0.25: RAFT's gradient balancing
        return h, self.delta(h), mask
