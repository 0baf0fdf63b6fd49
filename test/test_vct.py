"""Properties of the pair correlation and the View-pair Correlation Transformer (DESIGN.md 3 and 7)."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
import torch.nn.functional as F

from freeomnimvs_ros.core.model import mean_fuse, pair_correlation, pair_index, vct_fuse
from freeomnimvs_ros.core.model.corr import sample_gumbel

torch.set_num_threads(1)


def _pairs_from_values(values: list[float], n_vox: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    c = torch.tensor(values).view(1, -1, 1, 1, 1).expand(1, -1, 1, 1, n_vox).contiguous()
    return c, torch.ones_like(c, dtype=torch.bool)


def test_pair_index_and_cosine():
    assert pair_index(4).tolist() == [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]
    assert pair_index(6).shape == (15, 2)
    with pytest.raises(ValueError):
        pair_index(1)
    g = torch.Generator().manual_seed(0)
    f = torch.randn(2, 4, 8, 3, 2, 5, generator=g)
    valid = torch.rand(2, 4, 3, 2, 5, generator=g) > 0.3
    corr, pv = pair_correlation(f, valid)
    for p, (i, j) in enumerate(pair_index(4).tolist()):
        ref = torch.cosine_similarity(f[:, i], f[:, j], dim=1)
        ok = valid[:, i] & valid[:, j]
        assert torch.equal(pv[:, p], ok)
        torch.testing.assert_close(corr[:, p], ref * ok, atol=1e-5, rtol=0)
    assert corr.abs().max() <= 1.0


def test_pair_correlation_gradient_is_the_cosine_gradient():
    """The hand-written backward matches finite differences and autograd through the cosine formula."""
    g = torch.Generator().manual_seed(3)
    f = torch.randn(2, 3, 5, 2, 2, 3, generator=g, dtype=torch.float64, requires_grad=True)
    valid = torch.ones(2, 3, 2, 2, 3, dtype=torch.bool)
    torch.autograd.gradcheck(lambda x: pair_correlation(x, valid)[0], (f,))

    # zero feature vectors (out-of-view voxels) and norms under eps (clamped) included:
    # the same gradient as autograd through the formula
    f = torch.randn(2, 4, 6, 3, 2, 5, generator=g, dtype=torch.float64)
    valid = torch.rand(2, 4, 3, 2, 5, generator=g, dtype=torch.float64) > 0.3
    f = f * valid.unsqueeze(2)
    f[0, 1, :, 0] *= 1e-8
    f.requires_grad_(True)
    f_ref = f.detach().clone().requires_grad_(True)
    weights = torch.randn(2, 6, 3, 2, 5, generator=g, dtype=torch.float64)
    (pair_correlation(f, valid)[0] * weights).sum().backward()
    inv_norm = (f_ref * f_ref).sum(dim=2).clamp_min(1e-12).rsqrt()
    ref = torch.stack([(f_ref[:, i] * f_ref[:, j]).sum(dim=1) * inv_norm[:, i] * inv_norm[:, j]
                       * (valid[:, i] & valid[:, j]) for i, j in pair_index(4).tolist()], dim=1)
    (ref * weights).sum().backward()
    assert f.grad.abs().max() > 0.1
    torch.testing.assert_close(f.grad, f_ref.grad, atol=1e-9, rtol=1e-7)


@pytest.mark.parametrize("topk", [3, None])
def test_view_permutation_invariance(topk):
    g = torch.Generator().manual_seed(1)
    f = torch.randn(1, 4, 8, 4, 3, 6, generator=g)
    valid = torch.rand(1, 4, 4, 3, 6, generator=g) > 0.2
    ref, ref_ok, _ = vct_fuse(*pair_correlation(f, valid), 0.1, topk, training=False)
    for perm in ([2, 0, 3, 1], [3, 2, 1, 0], [1, 0, 2, 3]):
        out, ok, _ = vct_fuse(*pair_correlation(f[:, perm], valid[:, perm]), 0.1, topk, training=False)
        assert torch.equal(ok, ref_ok)
        torch.testing.assert_close(out, ref, atol=1e-6, rtol=0)


def test_disagreeing_pair_gets_less_weight():
    c, m = _pairs_from_values([0.9, 0.85, 0.8, 0.88, 0.92, -0.4])
    for topk in (3, None):
        _, _, w = vct_fuse(c, m, 0.1, topk, training=False, return_weights=True)
        w = w[0, :, :, 0, 0, 0]  # (Vp rows, Vp columns)
        agreeing_rows = w[:5]
        assert agreeing_rows[:, 5].max() < 0.02  # outlier column nearly ignored
        assert (agreeing_rows[:, :5].sum(dim=1) > 0.98).all()
        # against the plain mean's uniform weight 1/6
        assert agreeing_rows[:, 5].max() < 0.1 * (1 / 6)


def test_noisy_pair_moves_fused_score_less_than_mean():
    g = torch.Generator().manual_seed(2)
    n_vox = 512
    clean = 0.8 + 0.1 * torch.rand(1, 6, 1, 1, n_vox, generator=g)  # all pairs agree at the true depth
    noisy = clean.clone()
    noisy[:, 3] = torch.rand(1, 1, 1, n_vox, generator=g) * 2 - 1  # one pair replaced by noise
    m = torch.ones_like(clean, dtype=torch.bool)
    vct_shift = (vct_fuse(noisy, m, 0.1, 3)[0] - vct_fuse(clean, m, 0.1, 3)[0]).abs().mean()
    mean_shift = (mean_fuse(noisy, m)[0] - mean_fuse(clean, m)[0]).abs().mean()
    # A noisy pair's own row (c_i < 0 attends to the most negative entries, itself first) still
    # moves, but the agreeing rows ignore it: clearly less than the plain mean's 1/Vp share.
    assert vct_shift < 0.8 * mean_shift
    positive = noisy[0, 3, 0, 0] > 0  # noise with c_i > 0: its row attends to the agreeing pairs
    vct_pos = (vct_fuse(noisy, m, 0.1, 3)[0] - vct_fuse(clean, m, 0.1, 3)[0]).abs()[0, 0, 0, positive]
    mean_pos = (mean_fuse(noisy, m)[0] - mean_fuse(clean, m)[0]).abs()[0, 0, 0, positive]
    assert vct_pos.mean() < 0.25 * mean_pos.mean()


@pytest.mark.parametrize("k", [1, 2, 3])
def test_topk_keeps_exactly_k_per_row(k):
    g = torch.Generator().manual_seed(3)
    c = torch.rand(2, 6, 3, 4, 5, generator=g) * 2 - 1
    m = torch.ones_like(c, dtype=torch.bool)
    _, _, w = vct_fuse(c, m, 0.1, k, training=False, return_weights=True)
    nonzero = (w > 0).sum(dim=2)  # kept columns per row: (B, Vp, D, H, W)
    assert (nonzero == k).all()
    # the kept columns are the k largest entries of the row of S = c c^T / sqrt(Vp)
    cv = c.movedim(1, -1)
    s = cv.unsqueeze(-1) * cv.unsqueeze(-2)
    top = s.topk(k, dim=-1).indices
    kept = (w.permute(0, 3, 4, 5, 1, 2) > 0)
    assert torch.equal(kept, torch.zeros_like(kept).scatter_(-1, top, True))


def test_fewer_valid_than_k_keeps_all_valid_and_masked_get_zero():
    c, m = _pairs_from_values([0.9, 0.1, -0.3, 0.5, 0.7, 0.2])
    m = m.clone()
    m[:, [1, 2, 4, 5]] = False  # only pairs 0 and 3 valid
    fused, ok, w = vct_fuse(c, m, 0.1, 3, training=False, return_weights=True)
    w = w[0, :, :, 0, 0, 0]
    assert ok.all()
    assert (w[:, [1, 2, 4, 5]] == 0).all() and (w[[1, 2, 4, 5]] == 0).all()
    assert ((w[[0, 3]][:, [0, 3]] > 0).sum(dim=1) == 2).all()
    torch.testing.assert_close(w[[0, 3]].sum(dim=1), torch.ones(2))
    # result depends only on the valid pairs' values
    c2 = c.clone()
    c2[:, [1, 2, 4, 5]] = torch.tensor([5.0, -7.0, 3.0, 9.0]).view(1, 4, 1, 1, 1)
    torch.testing.assert_close(vct_fuse(c2, m, 0.1, 3)[0], fused)


@pytest.mark.parametrize("training", [False, True])
def test_all_masked_voxel_is_zero_invalid_no_nan(training):
    tau = torch.tensor(0.1, requires_grad=True)
    c = (torch.rand(1, 6, 2, 2, 2) * 2 - 1).requires_grad_(True)
    m = torch.ones_like(c, dtype=torch.bool)
    m[:, :, 0] = False  # depth 0: no valid pair anywhere
    m[:, 1:, 1, 0] = False  # one valid pair only
    fused, ok, w = vct_fuse(c, m, tau, 3, training=training, return_weights=True)
    assert torch.isfinite(fused).all() and torch.isfinite(w).all()
    assert (fused[:, 0] == 0).all() and not ok[:, 0].any() and ok[:, 1:].all()
    torch.testing.assert_close(fused[:, 1, 0], c[:, 0, 1, 0].detach())  # single pair: itself
    fused.sum().backward()
    assert torch.isfinite(c.grad).all() and torch.isfinite(tau.grad)
    assert (c.grad[:, :, 0] == 0).all()


def test_training_and_inference_agree_in_expectation():
    """Gumbel-softmax (training) relaxes sampling from softmax(S / tau); top-k (inference) truncates
    the same distribution. On average they must be close, much closer than the plain mean."""
    g = torch.Generator().manual_seed(4)
    n_vox = 4000
    # (rows of pairs with |c_i| ~ 0 are near-uniform in training but truncated at inference: the
    # two paths drift apart when many pairs are near 0; tau is learned to keep that small.)
    cases = ([0.8, 0.75, 0.7, 0.85, 0.2, -0.3], [0.6, 0.65, 0.55, 0.62, 0.58, 0.6])
    for values in cases:
        c, m = _pairs_from_values(values, n_vox)
        infer = float(vct_fuse(c, m, 0.1, 3, training=False)[0].mean())
        train = vct_fuse(c, m, 0.1, 3, training=True, generator=g)[0]
        assert train.std() > 0  # stochastic
        gap = abs(float(train.mean()) - infer)
        assert gap < 0.05
        spread = max(values) - min(values)
        if spread > 0.5:  # pairs disagree: both paths are far from the plain mean
            assert gap < 0.5 * abs(sum(values) / len(values) - infer)


def test_gumbel_generator_reproducible_and_tau_positive_effect():
    c = torch.rand(1, 6, 2, 3, 4) * 2 - 1
    m = torch.ones_like(c, dtype=torch.bool)
    a = vct_fuse(c, m, 0.1, 3, training=True, generator=torch.Generator().manual_seed(7))[0]
    b = vct_fuse(c, m, 0.1, 3, training=True, generator=torch.Generator().manual_seed(7))[0]
    torch.testing.assert_close(a, b)
    # large tau, no top-k -> uniform attention -> fused equals the plain mean
    torch.testing.assert_close(vct_fuse(c, m, 1e4, None)[0], mean_fuse(c, m)[0], atol=1e-4, rtol=0)


def test_training_noise_is_drawn_for_valid_rows_and_columns_only():
    """The Gumbel-softmax of the training path, by hand: S / tau plus Gumbel noise at every entry with a
    valid row and a valid column (the only ones that reach the result), drawn in their memory order."""
    torch.manual_seed(11)
    c = torch.rand(2, 6, 3, 4, 5) * 2 - 1
    m = torch.rand(2, 6, 3, 4, 5) < 0.5
    m[0, :, 0, 0, 0] = False  # a voxel without valid pairs
    tau = 0.2
    _, _, attn = vct_fuse(c, m, tau, 3, training=True, generator=torch.Generator().manual_seed(5), return_weights=True)
    need = m.unsqueeze(2) & m.unsqueeze(1)
    draws = torch.Generator().manual_seed(5)
    noise = torch.zeros(need.shape)
    noise[need] = sample_gumbel((int(need.sum()),), noise, draws)
    cm = torch.where(m, c, 0.0)
    logits = cm.unsqueeze(2) * cm.unsqueeze(1) / (math.sqrt(6) * tau) + noise
    logits = logits.masked_fill(~m.unsqueeze(1), float("-inf"))
    expected = torch.softmax(logits, dim=2).nan_to_num(0.0) * need
    torch.testing.assert_close(attn, expected)
    # no more draws than those: the generators are at the same state afterwards
    after = torch.Generator().manual_seed(5)
    vct_fuse(c, m, tau, 3, training=True, generator=after)
    assert torch.equal(torch.rand(4, generator=after), torch.rand(4, generator=draws))


@pytest.mark.parametrize("gumbel", [True, False])
def test_training_path_backward_equals_autograd(gumbel):
    """The training VCT's hand-written backward against autograd through the full attention
    (the ``return_weights`` path), same noise: values and gradients w.r.t. the pair correlations
    and tau, in float64, with invalid pairs and a voxel without any."""
    torch.manual_seed(12)
    corr = (torch.rand(2, 6, 3, 4, 5, dtype=torch.float64) * 2 - 1).requires_grad_()
    m = torch.rand(2, 6, 3, 4, 5) < 0.6
    m[1, :, 2, 3, 4] = False
    raw = torch.tensor(-2.0, dtype=torch.float64, requires_grad=True)
    g_out = torch.randn(2, 3, 4, 5, dtype=torch.float64)
    results = []
    for weights in (False, True):
        fused, ok, _ = vct_fuse(corr, m, F.softplus(raw), 3, training=True, gumbel=gumbel,
                                generator=torch.Generator().manual_seed(9), return_weights=weights)
        results.append((fused, ok, *torch.autograd.grad(fused, (corr, raw), g_out)))
    (fast, ok_fast, dc_fast, dt_fast), (ref, ok_ref, dc_ref, dt_ref) = results
    torch.testing.assert_close(fast, ref, atol=1e-12, rtol=0)
    assert torch.equal(ok_fast, ok_ref)
    torch.testing.assert_close(dc_fast, dc_ref, atol=1e-10, rtol=0)
    torch.testing.assert_close(dt_fast, dt_ref, atol=1e-10, rtol=1e-9)
    assert dt_ref.abs() > 1e-6 and (dc_ref != 0).any()  # both gradients are exercised
    assert torch.autograd.gradcheck(  # and against finite differences, without the noise
        lambda c, t: vct_fuse(c, m, t, 3, training=True, gumbel=False)[0], (corr, F.softplus(raw).detach().requires_grad_()))


def test_sample_gumbel_is_the_textbook_transform_of_uniform_samples():
    like = torch.zeros(1)
    g = sample_gumbel((200_000,), like, torch.Generator().manual_seed(3))
    u = torch.rand(200_000, generator=torch.Generator().manual_seed(3))
    assert torch.equal(g, -torch.log(-torch.log(u.clamp(torch.finfo(torch.float32).tiny, 1.0 - 1e-7))))
    assert torch.isfinite(g).all()
    assert abs(g.mean().item() - 0.5772) < 0.01  # Gumbel(0, 1): mean = Euler-Mascheroni constant
    assert abs(g.var().item() - math.pi ** 2 / 6) < 0.03


def test_mean_fuse_matches_masked_mean():
    c = torch.rand(1, 3, 2, 2, 2)
    m = torch.rand(1, 3, 2, 2, 2) > 0.4
    fused, ok = mean_fuse(c, m)
    for idx in itertools.product(range(2), range(2), range(2)):
        sel = m[0, :, idx[0], idx[1], idx[2]]
        expect = c[0, sel, idx[0], idx[1], idx[2]].mean() if sel.any() else torch.tensor(0.0)
        assert math.isclose(float(fused[0, idx[0], idx[1], idx[2]]), float(expect), abs_tol=1e-6)
        assert bool(ok[0, idx[0], idx[1], idx[2]]) == bool(sel.any())


@pytest.mark.parametrize("vp", [6, 15])
@pytest.mark.parametrize("topk", [1, 2, 3, None])
def test_inference_path_equals_the_full_attention_matrix(vp, topk):
    """The model's inference VCT (k kept values per row) is the (Vp, Vp) attention of return_weights."""
    g = torch.Generator().manual_seed(vp + (topk or 0))
    c = torch.rand(2, vp, 3, 4, 50, generator=g) * 2 - 1
    c[:, :2, 0, 0, :5] = 0.25  # ties
    c[:, 1, 1, 0, :5] = 0.0  # an exact zero on a valid pair
    m = torch.rand(c.shape, generator=g) < 0.7
    m[:, :, 0, 1, :10] = False  # voxels without a valid pair
    m[:, 1:, 0, 2, :10] = False  # one valid pair only: fewer than k
    fast, ok_fast, w_none = vct_fuse(c, m, 0.1, topk, training=False)
    full, ok_full, w = vct_fuse(c, m, 0.1, topk, training=False, return_weights=True)
    assert w_none is None and w is not None
    assert torch.equal(ok_fast, ok_full) and bool(ok_fast.logical_not().any())
    torch.testing.assert_close(fast, full, atol=1e-6, rtol=1e-5)
    assert torch.isfinite(fast).all() and (fast[~ok_fast] == 0).all()
