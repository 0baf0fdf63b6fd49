"""Stage 3 refinement: motion encoder, ConvGRU, delta head and convex-upsampling mask (ERP convs)."""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .layers import (
    Conv1x1, ErpConv2d, channels_last_maps, circular_pad_width, erp_cat, erp_convs_on_one_input, wrap_in_place,
)


class ConvGRU(nn.Module):
    """ConvGRU with 3x3 seam-free convs and additive context biases (RAFT-Stereo style).

    An input that is the same at every step (the 2-D context) can be folded into the biases once
    (:meth:`fold_constant_input`): the convs are linear in their input channels, so its share of
    each gate is one conv before the loop instead of a third of every step's conv work.
    """

    def __init__(self, hidden: int, inputs: int) -> None:
        super().__init__()
        self.convz = ErpConv2d(hidden + inputs, hidden, 3)
        self.convr = ErpConv2d(hidden + inputs, hidden, 3)
        self.convq = ErpConv2d(hidden + inputs, hidden, 3)

    def fold_constant_input(
        self, constant: torch.Tensor, cz: torch.Tensor, cr: torch.Tensor, cq: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The gate biases plus the convs of ``constant`` (B, K, H, W), the last K of the GRU's
        input channels: then :meth:`forward` takes the other inputs only, with the same result."""
        k = constant.shape[1]
        convs = (self.convz, self.convr, self.convq)
        weight = torch.cat([conv.weight[:, -k:] for conv in convs])  # (3 hidden, K, 3, 3)
        shares = F.conv2d(circular_pad_width(constant, self.convz.pad_width), weight.to(constant.dtype),
                          None, 1, self.convz.padding)
        sz, sr, sq = shares.split(self.convz.out_channels, dim=1)
        return cz + sz, cr + sr, cq + sq

    def forward(
        self, h: torch.Tensor, x: Sequence[torch.Tensor], cz: torch.Tensor, cr: torch.Tensor, cq: torch.Tensor
    ) -> torch.Tensor:
        """h (B, hidden, H, W); x: the input maps, concatenated along channels: all of the GRU's
        inputs, or the leading ones when the rest were folded into cz, cr, cq."""
        pad = self.convz.pad_width
        hx = erp_cat([h, *x], pad)  # [h, x], wrapped in longitude once for both gate convs
        n = hx.shape[1]  # the input channels given: each conv uses the leading n of its weight
        if n > self.convz.in_channels:
            raise ValueError(f"ConvGRU: {n} input channels, its convs take {self.convz.in_channels}")
        z, r = erp_convs_on_one_input((self.convz, self.convr), hx, padded=True, in_channels=n)
        if torch.is_grad_enabled():
            z = torch.sigmoid(z + cz)
            r = torch.sigmoid(r + cr)
            q = torch.tanh(self.convq.forward_padded(erp_cat([r * h, *x], pad), in_channels=n) + cq)
            return _lerp(h, q, z)
        # inference: in place on the fresh conv outputs, and the candidate conv overwrites the h
        # channels of the gates' input (the x channels are the same)
        z = z.add_(cz).sigmoid_()
        r = r.add_(cr).sigmoid_()
        rh = hx[:, : h.shape[1]]
        torch.mul(r, h, out=rh[..., pad:pad + h.shape[-1]])
        wrap_in_place(rh, pad)
        q = self.convq.forward_padded(hx, in_channels=n).add_(cq).tanh_()
        return _lerp(h, q, z)


def _lerp(h: torch.Tensor, q: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """(1 - z) h + z q in one pass, in the three's promoted dtype (under autocast they may differ)."""
    dtype = torch.promote_types(torch.promote_types(h.dtype, q.dtype), z.dtype)
    return torch.lerp(h.to(dtype), q.to(dtype), z.to(dtype))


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
        corr_conv, corr_relu = self.corr
        # at inference erp_cat's result is channels-last: the 1x1 product writes that layout directly
        motion = corr_relu(corr_conv(corr, channels_last=channels_last_maps()))
        x = erp_cat([motion, self.disp(d), ctx_at_d], self.fuse.pad_width)
        return [F.relu(self.fuse.forward_padded(x)), d]


class UpdateBlock(nn.Module):
    """One refinement step: h' = GRU(h, [motion, context]); delta index and upsampling mask from h'.

    The 2-D context is the same at every step: :meth:`step_biases` folds it into the GRU's gate
    biases once, before the loop, and each step then convolves the motion features only.
    """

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

    def step_biases(
        self, gates: tuple[torch.Tensor, torch.Tensor, torch.Tensor], ctx2d: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The context's gate biases (cz, cr, cq) with the GRU's convs of the 2-D context ctx2d
        (B, context, H, W) added: what :meth:`forward` takes at every step."""
        return self.gru.fold_constant_input(ctx2d, *gates)

    def forward(
        self,
        h: torch.Tensor,
        biases: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
        corr: torch.Tensor,
        d: torch.Tensor,
        ctx_at_d: torch.Tensor,
        with_mask: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """h (B, hidden, H, W), biases from :meth:`step_biases`, corr lookups, index d (B, 1, H, W)
        and the context volume sampled at d. Returns new hidden (B, hidden, H, W), delta (B, 1, H, W)
        and mask logits (B, 9f^2, H, W) or None."""
        h = self.gru(h, self.encoder(corr, d, ctx_at_d), *biases)
        mask = 0.25 * self.mask(h) if with_mask else None  # 0.25: RAFT's gradient balancing
        return h, self.delta(h), mask
