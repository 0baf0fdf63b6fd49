"""Image-guided upsampling: re-weigh the convex window with full-resolution image cues.

The convex upsampler (``layers.convex_upsample``) mixes a 3x3 window of the coarse
index map with weights predicted from the coarse hidden state. At a depth edge the
window holds both the near and the far value, and the coarse state cannot tell which
side a fine pixel lies on: edges carry most of the error (check_edges.py). This module
looks at the images at full ERP resolution: it projects every fine pixel's ray, at the
depth the convex mix gives it, into every camera and samples a small full-resolution
feature map there. The mean over the cameras is the scene as seen from the rig centre
(its edges show where a depth edge should be); the spread over the cameras and their
pair cosine say where that depth is wrong (ghosting). A small ERP conv head with some
spatial context reads these with the window's values and weights and corrects the
window logits. Its last layer starts at zero, so a model grown with it computes exactly
what it did before (``checkpoint.grow_checkpoint``). Everything is view-symmetric.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .corr import pair_correlation
from .layers import ErpConv2d, circular_pad_width, coarse_windows

WINDOW = 9  # candidates per fine pixel: the 3x3 coarse window of convex upsampling


def sweep_table(sweep_grid: torch.Tensor, sweep_valid: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """The sweep lookup as one volume to interpolate: (V, D', h, w, 2), (V, D', h, w) ->
    (V, 3, D', h, w + 2) holding camera x, y and validity, wrapped by one column in longitude."""
    ok = sweep_valid.to(torch.bool)  # where valid the projection succeeded: finite
    xy = torch.where(ok[..., None], sweep_grid, torch.zeros_like(sweep_grid))  # NaN-safe elsewhere
    table = torch.cat([xy, ok[..., None].to(xy.dtype)], dim=-1).to(dtype)
    return circular_pad_width(table.permute(0, 4, 1, 2, 3), 1)


def fine_to_coarse_units(
    fine_rows: torch.Tensor, fine_cols: torch.Tensor, coarse_height: int, factor: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Fine ERP pixel indices -> positions on the coarse grid, in coarse pixel indices.

    DESIGN.md section 2 puts longitude proportional to the column index (column x at
    (x - w/2) / (w/2) pi + pi/2) and spans latitude from row 0 to row h - 1 inclusive, so
    fine column j lies at coarse column j / f and fine row i at i (h_c - 1) / (h_f - 1).
    """
    fine_height = coarse_height * factor
    return fine_rows * ((coarse_height - 1) / (fine_height - 1)), fine_cols / factor


def candidate_camera_coords(
    table: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, candidates: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Where rays at candidate depths land in every camera, by trilinear lookup in ``table``.

    table (V, 3, D', h, w + 2) from :func:`sweep_table`; rows, cols (P,) positions on the
    coarse grid in its pixel indices (:func:`fine_to_coarse_units`); candidates (P,)
    continuous sweep indices. The projection is smooth inside a field of view, so interpolating the table is
    accurate there; a point is valid only where every table entry it mixes is. Returns
    coords (V, P, 2) normalised for ``grid_sample(align_corners=False)``, moved far off the
    image where invalid, and valid (V, P) bool.
    """
    v, _, dsw, h, wp = table.shape
    x = (cols + 1.0 + 0.5) / wp * 2 - 1  # +1: the wrapped column in front
    y = (rows + 0.5) / h * 2 - 1
    z = (candidates.clamp(0, dsw - 1) + 0.5) / dsw * 2 - 1
    points = torch.stack([x, y, z], dim=-1).view(1, 1, 1, -1, 3).expand(v, -1, -1, -1, -1)
    out = F.grid_sample(table, points, mode="bilinear", padding_mode="border", align_corners=False)
    out = out.view(v, 3, -1).transpose(1, 2)  # (V, P, 3)
    valid = out[..., 2] > 1.0 - 1e-4
    return out[..., :2].masked_fill(~valid[..., None], 4.0), valid  # 4: grid_sample's zero padding


def to_fine(x: torch.Tensor, factor: int) -> torch.Tensor:
    """Convex-mask layout (B, K * f * f, h, w) -> one map per fine pixel (B, K, f h, f w)."""
    b, _, h, w = x.shape
    x = x.view(b, -1, factor, factor, h, w)
    return x.permute(0, 1, 4, 2, 5, 3).reshape(b, -1, factor * h, factor * w)


def to_coarse(x: torch.Tensor, factor: int) -> torch.Tensor:
    """Inverse of :func:`to_fine`: (B, K, f h, f w) -> (B, K * f * f, h, w)."""
    b, k, fh, fw = x.shape
    x = x.view(b, k, fh // factor, factor, fw // factor, factor)
    return x.permute(0, 1, 3, 5, 2, 4).reshape(b, k * factor * factor, fh // factor, fw // factor)


class GuidedUpsampler(nn.Module):
    """Corrections of the convex-upsampling logits from the images at the upsampled depth."""

    def __init__(self, in_channels: int, guide_channels: int = 8, hidden: int = 24) -> None:
        super().__init__()
        # at full input resolution, so the guide sees the edges the stride-2 encoder blurs
        self.encoder = nn.Sequential(
            nn.Conv2d(in_channels, guide_channels, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(guide_channels, guide_channels, 3, padding=1),
        )
        # inputs: view mean and variance of the guide features, mean pair cosine, and per window
        # value its offset from the convex mix and its convex weight
        cin = 2 * guide_channels + 1 + 2 * WINDOW
        self.head = nn.Sequential(
            ErpConv2d(cin, hidden, 3), nn.ReLU(inplace=True),
            ErpConv2d(hidden, hidden, 3, dilation=2), nn.ReLU(inplace=True),
            ErpConv2d(hidden, hidden, 3, dilation=4), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, WINDOW, 1),
        )
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    def forward(
        self,
        images: torch.Tensor,
        index: torch.Tensor,
        mask: torch.Tensor,
        sweep_grid: torch.Tensor,
        sweep_valid: torch.Tensor,
        view_present: torch.Tensor | None,
        factor: int = 2,
    ) -> torch.Tensor:
        """images (B, V, Cin, H, W) in [-1, 1] at encoder input size; index (B, 1, h, w) coarse
        sweep index (a constant here); mask (B, 9 f^2, h, w) convex logits. Returns the
        corrected logits, same shape and layout as ``mask``."""
        b, v = images.shape[:2]
        _, _, h, w = index.shape
        fh, fw = factor * h, factor * w
        logits = to_fine(mask, factor)  # (B, 9, fh, fw)
        weights = torch.softmax(logits, dim=1)
        values = coarse_windows(index.detach())[:, 0]  # (B, 9, h, w)
        values = values.repeat_interleave(factor, dim=2).repeat_interleave(factor, dim=3)  # (B, 9, fh, fw)
        mix = (weights.detach() * values).sum(dim=1, keepdim=True)  # (B, 1, fh, fw): the convex result

        rows, cols = fine_to_coarse_units(
            torch.arange(fh, device=mask.device, dtype=index.dtype)[:, None].expand(fh, fw),
            torch.arange(fw, device=mask.device, dtype=index.dtype)[None, :].expand(fh, fw), h, factor,
        )
        coords, valid = candidate_camera_coords(
            sweep_table(sweep_grid, sweep_valid, index.dtype),
            rows.reshape(1, -1).expand(b, -1).reshape(-1), cols.reshape(1, -1).expand(b, -1).reshape(-1),
            mix.reshape(-1),
        )  # (V, B*fh*fw, 2), (V, B*fh*fw)
        valid = valid.view(v, b, -1).transpose(0, 1)  # (B, V, P)
        if view_present is not None:
            valid = valid & view_present.to(torch.bool)[:, :, None]
        feats = self.encoder(images.flatten(0, 1))  # (B*V, Cg, H, W)
        cg = feats.shape[1]
        sampled = F.grid_sample(
            feats, coords.view(v, b, -1, 2).transpose(0, 1).reshape(b * v, 1, -1, 2), mode="bilinear",
            padding_mode="zeros", align_corners=False,
        ).view(b, v, cg, fh, fw)
        ok = valid.view(b, v, 1, fh, fw).to(sampled.dtype)
        n_views = ok.sum(dim=1).clamp_min(1)  # (B, 1, fh, fw)
        mean = (sampled * ok).sum(dim=1) / n_views  # (B, Cg, fh, fw)
        var = (((sampled - mean[:, None]) ** 2) * ok).sum(dim=1) / n_views
        corr, pair_valid = pair_correlation(sampled.unsqueeze(3), valid.view(b, v, 1, fh, fw))  # (B, Vp, 1, fh, fw)
        consistency = corr.sum(dim=1) / pair_valid.sum(dim=1).clamp_min(1)  # (B, 1, fh, fw)
        cues = torch.cat([mean, var, consistency, values - mix, weights.detach()], dim=1)
        return to_coarse(logits + self.head(cues), factor)
