"""Stage 3 context: a view-symmetric fusion of the swept features and a 2D ERP context net."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .layers import Conv1x1, ErpConv2d, pointwise_mlp, sum_of_products


class ViewSymmetricFuser(nn.Module):
    """Per-voxel softmax weights over views from a shared 1x1x1 MLP; masked views excluded.

    The same MLP scores every view and the result is a weighted sum, so the
    output is invariant to the order of the views. With ``learned=False`` the
    fusion is the plain mean of the valid views.
    """

    def __init__(self, channels: int, learned: bool = True) -> None:
        super().__init__()
        self.learned = learned
        if learned:
            hidden = max(channels // 2, 4)
            self.score = nn.Sequential(  # 1x1 convs: a per-voxel MLP, run by pointwise_mlp
                nn.Conv2d(channels, hidden, 1), nn.ReLU(inplace=True), nn.Conv2d(hidden, 1, 1)
            )

    def forward(self, feats: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """feats (B, V, C, D, H, W), valid (B, V, D, H, W) -> context (B, C, D, H, W), any-view-valid (B, D, H, W)."""
        b, v, c, d, h, w = feats.shape
        any_valid = valid.any(dim=1)
        if self.learned:
            logits = pointwise_mlp(self.score, feats.reshape(b * v, c, d * h * w)).view(b, v, d, h, w)
            logits = logits.masked_fill(~valid, float("-inf"))
            logits = torch.where(any_valid.unsqueeze(1), logits, torch.zeros_like(logits))
            weights = torch.softmax(logits, dim=1) * valid
        else:
            weights = valid.to(feats.dtype) / valid.sum(dim=1, keepdim=True).clamp(min=1)
        return sum_of_products(weights.unsqueeze(2), feats, dim=1), any_valid


class ErpContextNet(nn.Module):
    """Two-scale 2D context on the half-resolution ERP grid (circular in longitude).

    Input: depth-pooled context (B, Cin, h, w). Output: the initial hidden
    state's 2D part is not produced here; instead the GRU gate biases
    (cz, cr, cq), each (B, hidden, h, w), and a context feature map (B, ctx, h, w).
    """

    def __init__(self, in_channels: int, context_channels: int, hidden_channels: int) -> None:
        super().__init__()
        cc = context_channels
        self.fine = nn.Sequential(ErpConv2d(in_channels, cc, 3), nn.ReLU(inplace=True), ErpConv2d(cc, cc, 3))
        self.coarse = nn.Sequential(
            ErpConv2d(cc, cc, 3, stride=2), nn.ReLU(inplace=True), ErpConv2d(cc, cc, 3), nn.ReLU(inplace=True)
        )
        self.merge = ErpConv2d(2 * cc, cc, 3)
        self.gates = Conv1x1(cc, 3 * hidden_channels)
        self.hidden_channels = hidden_channels

    def forward(self, x: torch.Tensor) -> tuple[tuple[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]:
        fine = F.relu(self.fine(x))
        coarse = F.interpolate(self.coarse(fine), size=fine.shape[-2:], mode="nearest")
        ctx = F.relu(self.merge(torch.cat([fine, coarse], dim=1)))
        cz, cr, cq = self.gates(ctx).split(self.hidden_channels, dim=1)
        return (cz, cr, cq), ctx
