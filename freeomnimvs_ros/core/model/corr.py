"""Stage 2: pair correlations, their fusion (VCT | mean | romni) and the correlation pyramid.

Scale: pair correlations are cosine similarities in [-1, 1] (DESIGN.md's
normalised inner product without the 1/C factor, pitfall 1), so the VCT
self-similarity S = c c^T / sqrt(Vp) is O(1) and a temperature tau of ~0.1
makes the attention discriminate.
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F
from torch import nn

from .layers import pointwise_mlp, sum_of_products


@functools.lru_cache(maxsize=32)
def _pairs(num_views: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """First and second members of the C(V, 2) pairs (i < j), lexicographic."""
    if num_views < 2:
        raise ValueError(f"need at least 2 views for pair correlation, got {num_views}")
    first, second = zip(*[(i, j) for i in range(num_views) for j in range(i + 1, num_views)])
    return first, second


def pair_index(num_views: int, device: torch.device | None = None) -> torch.Tensor:
    """All C(V, 2) unordered view pairs (i < j), lexicographic: (Vp, 2) long."""
    first, second = _pairs(num_views)
    return torch.tensor([first, second], dtype=torch.long, device=device).t()


class _PairCosine(torch.autograd.Function):
    """Cosine over channels of every view pair, with a hand-written backward.

    Plain autograd through per-pair indexing (or a per-voxel Gram matrix) materialises a
    full-size zero gradient per pair or a channels-last copy; this backward accumulates each
    view's gradient from its own pairs directly (d cos(a, b) / d a = (b^ - cos a^) / |a|):
    forward + backward of the sweep volume about 2x faster on CPU. Norms below ``eps`` are
    clamped and treated as constants, exactly as autograd differentiates ``clamp_min``.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, pairs: tuple[tuple[int, int], ...], eps: float) -> torch.Tensor:
        # x: (B, V, C, N) -> cosine (B, Vp, N). Dot products of the raw features, scaled by the
        # norms afterwards: no normalised (B, V, C, N) copy (the backward builds it).
        sumsq = sum_of_products(x, x, dim=2)  # (B, V, N)
        inv_norm = sumsq.clamp_min(eps * eps).rsqrt()
        cos = torch.stack([sum_of_products(x[:, i], x[:, j], dim=1) * inv_norm[:, i] * inv_norm[:, j]
                           for i, j in pairs], dim=1)  # (B, Vp, N)
        ctx.pairs = pairs
        ctx.save_for_backward(x, inv_norm, sumsq > eps * eps, cos)
        return cos

    @staticmethod
    def backward(ctx, grad_cos: torch.Tensor):
        x, inv_norm, unclamped, cos = ctx.saved_tensors
        x_hat = x * inv_norm.unsqueeze(2)  # (B, V, C, N)
        v = x_hat.shape[1]
        # Each view's gradient is accumulated in place in its slice of one output tensor (no
        # zero-filled or stacked full-size copies): sum_p g_p b^, then minus a^ sum_p g_p cos_p, over |a|.
        grad = torch.empty_like(x)
        started = [False] * v
        radial = [inv_norm.new_zeros(inv_norm.shape[0], inv_norm.shape[2]) for _ in range(v)]  # sum_p g_p cos_p
        for p, (i, j) in enumerate(ctx.pairs):
            g = grad_cos[:, p].unsqueeze(1)  # (B, 1, N)
            for view, other in ((i, j), (j, i)):
                if started[view]:
                    grad[:, view].addcmul_(x_hat[:, other], g)
                else:
                    torch.mul(x_hat[:, other], g, out=grad[:, view])
                    started[view] = True
            gc = grad_cos[:, p] * cos[:, p]
            radial[i] += gc
            radial[j] += gc
        for view in range(v):
            if not started[view]:  # a view in no pair gets no gradient
                grad[:, view].zero_()
            radial_bn = (radial[view] * unclamped[:, view]).unsqueeze(1)  # clamped norms are constants
            grad[:, view].addcmul_(x_hat[:, view], radial_bn, value=-1.0).mul_(inv_norm[:, view].unsqueeze(1))
        return grad, None, None


def pair_correlation(
    feats: torch.Tensor, valid: torch.Tensor, eps: float = 1e-6
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cosine similarity over channels for every view pair.

    feats: (B, V, C, D, H, W); valid: (B, V, D, H, W) bool.
    Returns pair_corr (B, Vp, D, H, W) in [-1, 1] (0 where invalid) and
    pair_valid (B, Vp, D, H, W) bool (both views valid).
    """
    b, v, c = feats.shape[:3]
    first, second = _pairs(v)
    pair_valid = valid[:, list(first)] & valid[:, list(second)]
    corr = _PairCosine.apply(feats.reshape(b, v, c, -1), tuple(zip(first, second)), eps)  # (B, Vp, N)
    corr = corr.reshape(pair_valid.shape).clamp(-1.0, 1.0)
    return corr * pair_valid.to(corr.dtype), pair_valid


def sample_gumbel(shape: torch.Size, like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Standard Gumbel(0, 1) noise of ``shape`` on ``like``'s device/dtype."""
    u = torch.rand(shape, generator=generator, device=like.device, dtype=like.dtype)
    tiny = torch.finfo(like.dtype).tiny
    # in place on the fresh sample: the same values as -log(-log(clamp(u))) without four temporaries
    # of the (B, Vp, Vp, D, H, W) size (on CPU 0.36 instead of 0.54 s per training step at batch 2)
    return u.clamp_(tiny, 1.0 - 1e-7).log_().neg_().log_().neg_()


def vct_fuse(
    pair_corr: torch.Tensor,
    pair_valid: torch.Tensor,
    tau: torch.Tensor | float,
    topk: int | None = 3,
    training: bool = False,
    generator: torch.Generator | None = None,
    gumbel: bool = True,
    return_weights: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """View-pair Correlation Transformer (DESIGN.md section 3, stage 2), parameter-free but tau.

    Per voxel with pair vector c (Vp): S = c c^T / sqrt(Vp); columns of masked
    pairs are excluded; A = softmax(S / tau) row-wise over the kept columns;
    c~ = A c; fused = mean of c~ over the valid pairs (rows).

    * inference (``training=False``): hard top-k per row of S (k = ``topk``,
      all valid columns when fewer than k are valid; ``None``: no top-k).
    * training with ``gumbel``: no hard mask, A = softmax((S + G) / tau) with
      G ~ Gumbel(0, tau) i.e. logits S / tau + Gumbel(0, 1): a Gumbel-softmax
      relaxation whose hard samples follow the inference distribution softmax(S / tau).

    pair_corr: (B, Vp, D, H, W); pair_valid: same shape, bool.
    Returns fused (B, D, H, W) (0 where no pair is valid), voxel_valid
    (B, D, H, W) bool (>= 1 valid pair) and, if ``return_weights``, the
    attention A (B, Vp, Vp, D, H, W) (rows of invalid pairs and masked columns are 0).
    """
    vp = pair_corr.shape[1]
    m = pair_valid
    c = torch.where(m, pair_corr, 0.0)  # (B, Vp, D, H, W), masked pairs -> 0
    tau_t = torch.as_tensor(tau, dtype=c.dtype, device=c.device)
    scale = 1.0 / (math.sqrt(vp) * tau_t)  # s: logits S / tau = s c_i c_j
    if not training and not return_weights:
        k = vp if topk is None else min(topk, vp)
        fused, count = _vct_inference(c, m, scale, k)
        return fused, count > 0, None
    if training and not return_weights:  # the same as below, with a hand-written backward
        return _VctTraining.apply(c, m, tau_t, generator, gumbel), m.any(dim=1), None
    if not training and topk is not None and topk < vp:
        # Row i of S is c_i * c: its k largest entries are the k largest valid c_j when
        # c_i > 0 and the k smallest when c_i < 0, so top-k is taken on c (Vp) once per voxel.
        neg_inf = float("-inf")
        hi = torch.zeros_like(m).scatter_(1, c.masked_fill(~m, neg_inf).topk(topk, dim=1).indices, True)
        lo = torch.zeros_like(m).scatter_(1, (-c).masked_fill(~m, neg_inf).topk(topk, dim=1).indices, True)
        keep = torch.where((c >= 0).unsqueeze(2), hi.unsqueeze(1), lo.unsqueeze(1)) & m.unsqueeze(1)
    else:
        keep = m.unsqueeze(1)  # (B, 1, Vp_j, D, H, W)
    attn = _pair_attention(c, m, scale, keep, generator, gumbel=training and gumbel)  # (B, Vp, Vp, D, H, W)
    refined = torch.linalg.vecdot(attn, c.unsqueeze(1), dim=2) * m  # c~ = A c, invalid rows -> 0
    count = m.sum(dim=1)
    fused = refined.sum(dim=1) / count.clamp(min=1).to(c.dtype)
    weights = attn * (m.unsqueeze(2) & m.unsqueeze(1)) if return_weights else None
    return fused, count > 0, weights


def _pair_attention(
    c: torch.Tensor,
    m: torch.Tensor,
    scale: torch.Tensor,
    keep: torch.Tensor,
    generator: torch.Generator | None,
    gumbel: bool,
) -> torch.Tensor:
    """The VCT attention A = softmax_j(s c_i c_j (+ G_ij)) over the kept columns, for both VCT paths.

    c: (B, Vp, D, H, W), 0 at invalid pairs; m: their validity; scale s = 1 / (sqrt(Vp) tau);
    keep: the columns each row may attend to, (B, 1 or Vp_i, Vp_j, D, H, W) bool; ``gumbel``:
    add Gumbel(0, 1) noise to the logits. Returns A (B, Vp_i, Vp_j, D, H, W).
    """
    # Layout (B, Vp_i, Vp_j, D, H, W): dim 1 = row i (the pair refined), dim 2 = column j (attended).
    # Pair dims lead so that the softmax over j is vectorised over voxels (a last-dim softmax of
    # size Vp is ~8x slower on CPU).
    logits = (c.unsqueeze(2) * (c.unsqueeze(1) * scale)).contiguous()
    if gumbel:
        # in place: logits is the product's fresh result, and the product's backward reads its factors
        _add_gumbel_noise_(logits, m, generator)
    # Every row of a voxel with a valid pair keeps >= 1 column (rows of invalid pairs have c_i = 0,
    # so finite logits, and the callers drop them). A voxel without valid pairs keeps all columns
    # (all c = 0 there) instead of an all -inf row: no NaN, and its result is 0 anyway.
    drop = ~(keep | ~m.any(dim=1, keepdim=True).unsqueeze(1))
    return torch.softmax(logits.masked_fill_(drop, float("-inf")), dim=2)


def _add_gumbel_noise_(logits: torch.Tensor, m: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Add Gumbel(0, 1) noise in place to the contiguous (B, Vp_i, Vp_j, D, H, W) ``logits``, at the
    entries whose row i and column j are valid pairs (``m``, (B, Vp, D, H, W)); returns ``logits``.

    Only those reach the result: rows of invalid pairs are dropped and masked columns are -inf.
    So the Gumbel-softmax is the same for a fraction of the draws: at most 3 of the 6 pairs of a
    4-camera rig are valid at a voxel, about 1 in 12 of the entries. Added by flat index: a
    zero-filled noise volume and an add would be two more passes over the full size.
    """
    where = (m.unsqueeze(2) & m.unsqueeze(1)).view(-1).nonzero().squeeze(1)
    logits.view(-1).index_add_(0, where, sample_gumbel((where.numel(),), logits, generator))
    return logits


class _VctTraining(torch.autograd.Function):
    """The training VCT of :func:`vct_fuse` (no top-k; Gumbel noise if asked) with a hand-written backward.

    Autograd through the (B, Vp, Vp, D, H, W) attention keeps several intermediates of that size
    and walks them about ten times backwards. Here only the attention A is kept, and the backward
    reads it four times, by the closed forms. With s = 1 / (sqrt(Vp) tau), logits
    l_ij = s c_i c_j (+ G_ij), r_i = sum_j A_ij c_j and g_i the gradient reaching r_i
    (g_fused / count at a valid row, 0 at an invalid one):

        dL/dl_ij = A_ij g_i (c_j - r_i)
        dL/dc_j  = sum_i A_ij g_i + s (R_j + K_j),   dL/dtau = -(s / tau) sum_i c_i R_i
        R_i = sum_j dL/dl_ij c_j = g_i (sum_j A_ij c_j^2 - r_i^2)
        K_j = sum_i dL/dl_ij c_i = c_j sum_i A_ij g_i c_i - sum_i A_ij g_i c_i r_i

    c: (B, Vp, D, H, W), 0 at invalid pairs; m: their validity; tau: a 0-dim tensor.
    """

    @staticmethod
    def forward(ctx, c: torch.Tensor, m: torch.Tensor, tau: torch.Tensor,
                generator: torch.Generator | None, gumbel: bool) -> torch.Tensor:
        vp = c.shape[1]
        scale = 1.0 / (math.sqrt(vp) * tau)
        attn = _pair_attention(c, m, scale, m.unsqueeze(1), generator, gumbel)  # (B, Vp_i, Vp_j, D, H, W)
        r = sum_of_products(attn, c.unsqueeze(1), dim=2)  # (B, Vp, D, H, W): sum_j A_ij c_j, every row
        valid = m.to(c.dtype)
        count = valid.sum(dim=1).clamp_(min=1)
        ctx.save_for_backward(c, valid, tau, attn, r, count)
        return sum_of_products(r, valid, dim=1) / count

    @staticmethod
    def backward(ctx, grad_fused: torch.Tensor):
        c, valid, tau, attn, r, count = ctx.saved_tensors
        scale = 1.0 / (math.sqrt(c.shape[1]) * tau)
        g = (grad_fused / count).unsqueeze(1) * valid  # (B, Vp, D, H, W): g_i
        gc = g * c
        rows = g * (sum_of_products(attn, (c * c).unsqueeze(1), dim=2) - r * r)  # R_i
        # column sums: sum over i (dim 1) of A_ij times a per-row factor
        col_g = sum_of_products(attn, g.unsqueeze(2), dim=1)
        col_gc = sum_of_products(attn, gc.unsqueeze(2), dim=1)
        col_gcr = sum_of_products(attn, (gc * r).unsqueeze(2), dim=1)
        grad_c = col_g + scale * (rows + c * col_gc - col_gcr)
        grad_tau = None
        if ctx.needs_input_grad[2]:
            total = torch.sum(c * rows, dtype=torch.promote_types(c.dtype, torch.float32))  # not in bf16
            grad_tau = (-(scale / tau) * total).to(tau.dtype)
        return grad_c, None, grad_tau, None, None


def _vct_inference(
    c: torch.Tensor, m: torch.Tensor, scale: torch.Tensor, k: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The inference VCT of :func:`vct_fuse` from the k kept values per row, without the (Vp, Vp) matrix.

    Row i keeps the k largest valid c_j when c_i >= 0 and the k smallest when c_i < 0 (see
    vct_fuse), so every row attends to one of two candidate sets of k values per voxel, computed
    once per voxel by :func:`_k_largest`; which of tied pairs is kept does not matter, only values
    enter. The softmax over the candidates runs one candidate at a time on (B, Vp, D, H, W)
    tensors, with float masks and finite out-of-set values: no (B, Vp, k, ...) stack, no -inf
    logits and no ``torch.where`` (each of those full-volume passes cost several ms on CPU).
    c: (B, Vp, D, H, W) with invalid pairs 0; m: their validity. Returns fused (B, D, H, W) and the
    valid-pair count (float).
    """
    vp = c.shape[1]
    valid = m.to(c.dtype)
    count = valid.sum(dim=1)  # (B, D, H, W)
    # Logits l_ij = s c_i x_j with s > 0, so a row's largest logit is at its set's largest value
    # x_0 when c_i >= 0 and at its smallest when c_i < 0. With diff_j = x_j - x_0 and
    # e_j = exp(s c_i diff_j) <= 1: sum_j A_ij x_j = x_0 + sum_j e_j diff_j / sum_j e_j.
    positive = (c >= 0).to(c.dtype)  # (B, Vp, D, H, W): 1 = the row attends to the largest values
    row_scale = c * scale
    # c is in [-1, 1] and 0 at invalid pairs, so an invalid pair enters the sorting at -3, below
    # every valid value: sorted slot j is valid iff the voxel has more than j valid pairs.
    out_of_set = (1.0 - valid) * 3.0
    if k < vp:
        largest = _k_largest(c - out_of_set, k)  # k x (B, D, H, W), descending
        smallest = [x.neg() for x in _k_largest(-c - out_of_set, k)]  # ascending
        x0 = _by_sign(smallest[0], largest[0], positive)
        candidates = (
            (_by_sign(smallest[j] - smallest[0], largest[j] - largest[0], positive), (count > j).to(c.dtype))
            for j in range(1, k)
        )
        den = torch.ones_like(c)  # slot 0 is x_0 itself: e_0 = 1
    else:  # every valid pair is kept, in both sets
        x0 = _by_sign((-c - out_of_set).amax(dim=1).neg(), (c - out_of_set).amax(dim=1), positive)
        candidates = ((c_j.unsqueeze(1) - x0, valid_j) for c_j, valid_j in zip(c.unbind(1), valid.unbind(1)))
        den = torch.zeros_like(c)  # the pair at x_0 adds its e = 1 in the loop
    acc = torch.zeros_like(c)
    for diff, ok in candidates:  # diff (B, Vp, D, H, W), ok (B, D, H, W): is this candidate a valid pair
        weight = (row_scale * diff).exp_().mul_(ok.unsqueeze(1))
        den.add_(weight)
        acc.addcmul_(weight, diff)
    # den >= 1 at a valid voxel; 0 only in the all-pairs case where no pair is valid
    refined = (x0 + acc / den.clamp_min_(1.0)) * valid  # c~_i = sum_j A_ij c_j, invalid rows -> 0
    return refined.sum(dim=1) / count.clamp(min=1), count


def _by_sign(when_negative: torch.Tensor, when_positive: torch.Tensor, positive: torch.Tensor) -> torch.Tensor:
    """Per row, one of two per-voxel values: (B, D, H, W) twice and a 0/1 ``positive`` (B, Vp, D, H, W)."""
    return torch.addcmul(when_negative.unsqueeze(1), positive, (when_positive - when_negative).unsqueeze(1))


def _k_largest(x: torch.Tensor, k: int) -> list[torch.Tensor]:
    """The k largest values along dim 1 of x (B, P, ...), as k tensors (B, ...) in descending order.

    An insertion network of elementwise max / min (about 2 P k operations on (B, ...) slices):
    ``torch.topk`` over a short dim 1 of a large volume walks it one voxel at a time and was
    about 5x slower on CPU. Values only (ties are interchangeable).
    """
    slices = x.unbind(1)
    top = [slices[0]]
    for carry in slices[1:]:
        for slot in range(len(top)):
            top[slot], carry = torch.maximum(top[slot], carry), torch.minimum(top[slot], carry)
        if len(top) < k:
            top.append(carry)
    return top


def mean_fuse(pair_corr: torch.Tensor, pair_valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Plain mean of the valid pair correlations: (B, Vp, D, H, W) -> (B, D, H, W) and validity."""
    w = pair_valid.to(pair_corr.dtype)
    count = w.sum(dim=1)
    return (pair_corr * w).sum(dim=1) / count.clamp(min=1), count > 0


class RomniFusion(nn.Module):
    """RomniStereo's reference-centric cost: views 1+3 -> reference, 2+4 -> target.

    Each side mixes its two views with learned per-voxel softmax weights (1x1x1
    conv MLP on the concatenated features; absent/out-of-FOV views masked); the
    cost is <ref, tgt> / sqrt(C). Requires exactly 4 views.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.channels = channels
        self.ref_weights = self._mlp(channels)
        self.tgt_weights = self._mlp(channels)

    @staticmethod
    def _mlp(c: int) -> nn.Module:
        return nn.Sequential(nn.Conv3d(2 * c, c, 1), nn.ReLU(inplace=True), nn.Conv3d(c, 2, 1))

    @staticmethod
    def _mix(mlp: nn.Module, fa: torch.Tensor, fb: torch.Tensor, va: torch.Tensor, vb: torch.Tensor):
        logits = pointwise_mlp(mlp, torch.cat([fa, fb], dim=1).flatten(2)).view(fa.shape[0], 2, *fa.shape[2:])
        m = torch.stack([va, vb], dim=1)
        logits = logits.masked_fill(~m, float("-inf"))
        any_valid = m.any(dim=1, keepdim=True)
        w = torch.softmax(torch.where(any_valid, logits, torch.zeros_like(logits)), dim=1) * m
        return w[:, :1] * fa + w[:, 1:] * fb, any_valid[:, 0]

    def forward(
        self, feats: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """feats (B, 4, C, D, H, W), valid (B, 4, D, H, W) ->
        cost (B, D, H, W), voxel_valid (B, D, H, W), reference (B, C, D, H, W), reference validity."""
        if feats.shape[1] != 4:
            raise ValueError(f"romni fusion needs exactly 4 views, got {feats.shape[1]}")
        ref, ref_ok = self._mix(self.ref_weights, feats[:, 0], feats[:, 2], valid[:, 0], valid[:, 2])
        tgt, tgt_ok = self._mix(self.tgt_weights, feats[:, 1], feats[:, 3], valid[:, 1], valid[:, 3])
        ok = ref_ok & tgt_ok
        cost = (ref * tgt).sum(dim=1) / math.sqrt(self.channels) * ok
        return cost, ok, ref, ref_ok


class CorrPyramid:
    """Multi-level lookup in a consistency volume (B, D, H, W), pooled by 2 along depth per level.

    ``lookup(d)`` with d (B, 1, H, W) a continuous sweep index returns
    (B, levels * (2r + 1), H, W): at level l the window d / 2^l + {-r..r} (bin
    centres aligned with the average pooling), linearly interpolated, zeros outside.
    """

    def __init__(self, volume: torch.Tensor, levels: int, radius: int) -> None:
        self.radius = radius
        self.volumes = [volume.unsqueeze(1)]  # (B, 1, D_l, H, W)
        for _ in range(levels - 1):
            v = self.volumes[-1]
            if v.shape[2] < 2:
                break
            b, _, dl, h, w = v.shape
            pooled = F.avg_pool1d(v.permute(0, 3, 4, 1, 2).reshape(-1, 1, dl), 2, 2)
            self.volumes.append(pooled.view(b, h, w, 1, dl // 2).permute(0, 3, 4, 1, 2))
        self.levels = levels

    @property
    def num_channels(self) -> int:
        return self.levels * (2 * self.radius + 1)

    def lookup(self, d: torch.Tensor) -> torch.Tensor:
        window = 2 * self.radius + 1
        out = []
        for lvl in range(self.levels):
            if lvl < len(self.volumes):
                centre = (d + 0.5) / 2 ** lvl - 0.5  # (B, 1, H, W)
                out.append(_sample_window(self.volumes[lvl][:, 0], centre, self.radius))
            else:  # depth too short for this level: constant zeros keep the channel count fixed
                out.append(d.new_zeros(d.shape[0], window, *d.shape[2:]))
        return torch.cat(out, dim=1)


def _sample_window(volume: torch.Tensor, centre: torch.Tensor, radius: int) -> torch.Tensor:
    """``sample_depth`` of volume (B, D, H, W) at centre + {-r..r}: (B, 2r+1, H, W), zeros outside.

    The 2r + 1 positions are whole bins apart, so they share one interpolation weight and
    2r + 2 neighbours: one gather of those, instead of two neighbours per position.
    """
    depth = volume.shape[1]
    lower = torch.floor(centre)
    frac = centre - lower  # (B, 1, H, W)
    offsets = torch.arange(-radius, radius + 2, device=centre.device).view(1, -1, 1, 1)
    idx = lower.long() + offsets  # (B, 2r+2, H, W)
    inside = ((idx >= 0) & (idx < depth)).to(volume.dtype)
    values = torch.gather(volume, 1, idx.clamp(0, depth - 1)) * inside
    return values[:, :-1] * (1.0 - frac) + values[:, 1:] * frac
