"""Image-guided upsampling: re-weigh the convex window with full-resolution photo-consistency.

The convex upsampler (``layers.convex_upsample``) mixes a 3x3 window of the coarse
index map with weights predicted from the coarse hidden state. At a depth edge the
window holds both the near and the far value, and the coarse state cannot tell
which side a fine pixel lies on: edges carry most of the error (check_edges.py).
The full-resolution images can. For every fine pixel of a window that spans more
than ``min_span`` sweep bins, and for every value in it ("candidate"), this module
projects the pixel's ray at the candidate's depth into every camera, samples a small
full-resolution feature map there and scores the candidate by the cosine of every
view pair (mean and max over the valid pairs, so one occluded view cannot veto the
right candidate). A per-pixel MLP turns the scores into corrections of the window
logits. Flat windows, most of the image, are left alone: whatever the weights, the
mix of nine equal values is that value. The MLP's last layer starts at zero, so a
model grown with this module computes exactly what it did before
(``checkpoint.grow_checkpoint``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .corr import pair_correlation
from .layers import circular_pad_width, coarse_windows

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


def candidate_scores(
    feats: torch.Tensor, coords: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Photo-consistency of P candidate points of one sample: feats (V, C, H, W); coords (V, P, 2)
    and valid (V, P) from :func:`candidate_camera_coords`. Returns the mean and the max over
    the valid view pairs of the features' cosine, each (P,), 0 where no pair is valid."""
    v, c = feats.shape[:2]
    sampled = F.grid_sample(
        feats, coords.unsqueeze(1), mode="bilinear", padding_mode="zeros", align_corners=False
    )[:, :, 0]  # (V, C, P)
    corr, pair_valid = pair_correlation(sampled.view(1, v, c, -1, 1, 1), valid.view(1, v, -1, 1, 1))
    corr, pair_valid = corr.view(corr.shape[1], -1), pair_valid.view(pair_valid.shape[1], -1)  # (Vp, P)
    n_pairs = pair_valid.sum(dim=0)
    mean = corr.sum(dim=0) / n_pairs.clamp_min(1)
    best = corr.masked_fill(~pair_valid, -1.0).amax(dim=0) * (n_pairs > 0)
    return mean, best


class GuidedUpsampler(nn.Module):
    """Corrections of the convex-upsampling logits from candidate photo-consistency."""

    def __init__(
        self, in_channels: int, guide_channels: int = 8, hidden: int = 32, min_span: float = 1.0
    ) -> None:
        super().__init__()
        self.min_span = min_span
        # at full input resolution, so the guide sees the edges the stride-2 encoder blurs
        self.encoder = nn.Sequential(
            nn.Conv2d(in_channels, guide_channels, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(guide_channels, guide_channels, 3, padding=1),
        )
        # per candidate: mean and max pair cosine, offset from the convex mix, convex weight
        self.head = nn.Sequential(
            nn.Linear(4 * WINDOW, hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, WINDOW),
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
        windows = coarse_windows(index.detach())[:, 0]  # (B, 9, h, w): the values the mix chooses from
        active = (windows.amax(dim=1) - windows.amin(dim=1)) > self.min_span  # (B, h, w)
        if not bool(active.any()):
            return mask
        bi, ri, ci = active.nonzero(as_tuple=True)  # N active coarse pixels
        logits = mask.view(b, WINDOW, factor, factor, h, w).permute(0, 4, 5, 1, 2, 3)  # (B, h, w, 9, f, f)
        logits_n = logits[bi, ri, ci]  # (N, 9, f, f)
        cand_n = windows.permute(0, 2, 3, 1)[bi, ri, ci]  # (N, 9)
        sub = torch.arange(factor, device=mask.device, dtype=index.dtype)
        rows, cols = fine_to_coarse_units(  # (N, 1, f, 1), (N, 1, 1, f): the fine pixels of each
            ri.to(index.dtype)[:, None, None, None] * factor + sub[None, None, :, None],
            ci.to(index.dtype)[:, None, None, None] * factor + sub[None, None, None, :], h, factor,
        )
        shape = (cand_n.shape[0], WINDOW, factor, factor)
        rows, cols = rows.expand(shape), cols.expand(shape)
        cands = cand_n[:, :, None, None].expand(shape)  # (N, 9, f, f): each sub-pixel tests all 9

        coords, valid = candidate_camera_coords(
            sweep_table(sweep_grid, sweep_valid, index.dtype), rows.reshape(-1), cols.reshape(-1),
            cands.reshape(-1),
        )  # (V, P, 2), (V, P), P = N * 9 * f * f
        if view_present is not None:
            valid = valid & view_present.to(torch.bool).t()[:, bi].repeat_interleave(
                WINDOW * factor * factor, dim=1)
        feats = self.encoder(images.flatten(0, 1)).view(b, v, -1, *images.shape[-2:])  # (B, V, Cg, H, W)
        # nonzero() sorts by sample, so each sample's points are one contiguous run; B is small
        per_sample = (torch.bincount(bi, minlength=b) * (WINDOW * factor * factor)).tolist()
        scores = [candidate_scores(feats[k], c, ok) for k, (c, ok) in enumerate(
            zip(coords.split(per_sample, dim=1), valid.split(per_sample, dim=1))) if per_sample[k]]
        mean_corr = torch.cat([m for m, _ in scores]).view(shape)  # (N, 9, f, f)
        max_corr = torch.cat([x for _, x in scores]).view(shape)
        weights = torch.softmax(logits_n, dim=1)  # (N, 9, f, f)
        offset = cands - (weights * cands).sum(dim=1, keepdim=True)
        features = torch.cat([mean_corr, max_corr, offset, weights.detach()], dim=1)  # (N, 36, f, f)
        correction_n = self.head(features.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)  # (N, 9, f, f)
        correction = torch.zeros_like(logits).index_put((bi, ri, ci), correction_n)
        return (logits + correction).permute(0, 3, 4, 5, 1, 2).reshape(mask.shape)
