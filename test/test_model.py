"""FreeOmniMVS network: contract, symmetry, seam, variants, gradients (tiny sizes, CPU)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from freeomnimvs_ros.core.config import ConfigError, ErpConfig, ModelConfig, model_preset
from freeomnimvs_ros.core.model import FreeOmniMVS, ModelOutput, sequence_loss, volume_loss
from freeomnimvs_ros.core.model.layers import convex_upsample

torch.set_num_threads(1)


def tiny_cfg(**kw) -> ModelConfig:
    base = dict(
        input_height=24, input_width=28, erp=ErpConfig(8, 32, 45.0), num_invdepth=8,
        feature_channels=8, encoder_width=8, encoder_dilations=(1, 2), hidden_channels=16,
        context_channels=16, iterations=2, corr_levels=2, corr_radius=1,
    )
    base.update(kw)
    return ModelConfig(**base)


def inputs(cfg: ModelConfig, views: int = 4, batch: int = 1, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    d, h, w = cfg.sweep_num_invdepth, cfg.sweep_erp.height, cfg.sweep_erp.width
    images = torch.rand(batch, views, cfg.in_channels, cfg.input_height, cfg.input_width, generator=g)
    grid = torch.rand(views, d, h, w, 2, generator=g) * 2 - 1
    valid = torch.rand(views, d, h, w, generator=g) > 0.25
    return images, grid, valid


def make(cfg: ModelConfig, seed: int = 0) -> FreeOmniMVS:
    torch.manual_seed(seed)
    return FreeOmniMVS(cfg)


def test_contract_shapes_ranges_train_and_eval():
    cfg = tiny_cfg()
    model = make(cfg)
    images, grid, valid = inputs(cfg, batch=2)
    model.train()
    out = model(images, grid, valid)
    assert isinstance(out, ModelOutput)
    assert len(out.index_predictions) == cfg.iterations
    for p in out.index_predictions:
        assert p.shape == (2, cfg.erp.height, cfg.erp.width)
        assert torch.isfinite(p).all() and p.min() >= 0 and p.max() <= cfg.num_invdepth - 1
    model.eval()
    with torch.no_grad():
        out = model(images, grid, valid, iters=3)
    assert len(out.index_predictions) >= 1
    assert out.index_predictions[-1].shape == (2, cfg.erp.height, cfg.erp.width)
    assert out.confidence.shape == (2, cfg.erp.height, cfg.erp.width)
    assert out.confidence.min() >= 0 and out.confidence.max() <= 1
    assert out.consistency.shape == (2, cfg.sweep_num_invdepth, cfg.sweep_erp.height, cfg.sweep_erp.width)
    assert out.consistency.abs().max() <= 1.0 + 1e-6


def test_coarse_index_is_what_the_convex_upsampling_mixes():
    """Each output pixel lies within the range of its 3x3 coarse window (wrapping in longitude)."""
    cfg = tiny_cfg()
    model = make(cfg).eval()
    images, grid, valid = inputs(cfg, batch=2)
    with torch.no_grad():
        out = model(images, grid, valid)
    coarse = out.coarse_index
    assert coarse.shape == (2, cfg.sweep_erp.height, cfg.sweep_erp.width)
    padded = torch.nn.functional.pad(torch.cat([coarse[..., -1:], coarse, coarse[..., :1]], -1)[:, None],
                                     (0, 0, 1, 1), mode="replicate")[:, 0]
    lo = -torch.nn.functional.max_pool2d(-padded[:, None], 3, stride=1)[:, 0]
    hi = torch.nn.functional.max_pool2d(padded[:, None], 3, stride=1)[:, 0]
    up = lambda x: x.repeat_interleave(2, 1).repeat_interleave(2, 2)  # noqa: E731
    final = out.index_predictions[-1]
    assert (final >= up(lo) - 1e-4).all() and (final <= up(hi) + 1e-4).all()
    assert (hi - lo).max() > 1e-3  # a non-flat coarse map, so the bound is a real check


def test_upsample_logits_rebuild_the_final_prediction():
    """coarse_index convex-upsampled with upsample_logits is the last prediction, and the logits
    are not uniform (so they carry the mix, not a constant)."""
    cfg = tiny_cfg()
    model = make(cfg).eval()
    images, grid, valid = inputs(cfg, batch=2)
    with torch.no_grad():
        out = model(images, grid, valid)
    assert out.upsample_logits.shape == (2, 9 * 4, cfg.sweep_erp.height, cfg.sweep_erp.width)
    rebuilt = convex_upsample(out.coarse_index[:, None], out.upsample_logits, 2)[:, 0]
    torch.testing.assert_close(rebuilt.clamp(0, cfg.num_invdepth - 1), out.index_predictions[-1], atol=1e-4, rtol=0)
    assert out.upsample_logits.std(dim=1).max() > 1e-3


def test_view_permutation_invariance_eval():
    cfg = tiny_cfg()
    model = make(cfg).eval()
    images, grid, valid = inputs(cfg)
    with torch.no_grad():
        ref = model(images, grid, valid)
        perm = [2, 0, 3, 1]
        out = model(images[:, perm], grid[perm], valid[perm])
    torch.testing.assert_close(out.index_predictions[-1], ref.index_predictions[-1], atol=1e-4, rtol=0)
    torch.testing.assert_close(out.confidence, ref.confidence, atol=1e-5, rtol=0)


def test_absent_camera_equals_removed_camera():
    cfg = tiny_cfg()
    model = make(cfg).eval()
    images, grid, valid = inputs(cfg)
    present = torch.tensor([[True, True, False, True]])
    keep = [0, 1, 3]
    with torch.no_grad():
        masked = model(images, grid, valid, view_present=present)
        removed = model(images[:, keep], grid[keep], valid[keep])
        full = model(images, grid, valid)
    torch.testing.assert_close(masked.index_predictions[-1], removed.index_predictions[-1], atol=2e-3, rtol=0)
    assert not torch.allclose(full.index_predictions[-1], masked.index_predictions[-1], atol=1e-4)


@pytest.mark.parametrize("views", [2, 3, 6])
@pytest.mark.parametrize("fusion", ["vct", "mean"])
def test_any_number_of_cameras(views, fusion):
    cfg = tiny_cfg(fusion=fusion, iterations=1)
    model = make(cfg).eval()
    images, grid, valid = inputs(cfg, views=views)
    with torch.no_grad():
        out = model(images, grid, valid)
    assert out.index_predictions[-1].shape == (1, cfg.erp.height, cfg.erp.width)
    assert torch.isfinite(out.index_predictions[-1]).all()


def test_romni_requires_four_views_and_one_view_rejected():
    cfg = tiny_cfg(fusion="romni", iterations=1)
    images, grid, valid = inputs(cfg, views=3)
    with pytest.raises(ValueError):
        make(cfg)(images, grid, valid)
    cfg = tiny_cfg()
    images, grid, valid = inputs(cfg, views=1)
    with pytest.raises(ValueError):
        make(cfg)(images, grid, valid)


def test_seam_model_commutes_with_longitude_roll():
    """Rolling the sweep (= the ERP grid) by s columns rolls the output by 2 s: no seam anywhere."""
    cfg = tiny_cfg()
    model = make(cfg).eval()
    images, grid, valid = inputs(cfg)
    s = 4  # even: the stride-2 context branch samples the same phase
    with torch.no_grad():
        ref = model(images, grid, valid)
        out = model(images, grid.roll(s, dims=3), valid.roll(s, dims=3))
    torch.testing.assert_close(
        out.index_predictions[-1], ref.index_predictions[-1].roll(2 * s, dims=-1), atol=1e-4, rtol=0
    )
    torch.testing.assert_close(out.confidence, ref.confidence.roll(2 * s, dims=-1), atol=1e-5, rtol=0)


VARIANTS = [
    dict(fusion="vct"),
    dict(fusion="vct", topk=None, context_fuser=False),
    dict(fusion="vct", learn_tau=False, gumbel_train=False),
    dict(fusion="mean"),
    dict(fusion="romni"),
]


@pytest.mark.parametrize("variant", VARIANTS, ids=lambda v: "-".join(f"{k}={x}" for k, x in v.items()))
def test_gradients_reach_every_parameter(variant):
    cfg = tiny_cfg(**variant)
    model = make(cfg).train()
    names = [n for n, _ in model.named_parameters()]
    assert any(n.startswith("romni.") for n in names) == (cfg.fusion == "romni")
    assert ("tau_raw" in names) == (cfg.fusion == "vct" and cfg.learn_tau)
    assert any(n.startswith("fuser.") for n in names) == (cfg.context_fuser and cfg.fusion != "romni")
    images, grid, valid = inputs(cfg)
    out = model(images, grid, valid)
    gt = torch.rand(1, cfg.erp.height, cfg.erp.width) * (cfg.num_invdepth - 1)
    loss = sequence_loss(out.index_predictions, gt, torch.ones_like(gt, dtype=torch.bool))
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_romni_fusion_uses_the_romni_weights():
    cfg = tiny_cfg(fusion="romni", iterations=1)
    model = make(cfg).eval()
    images, grid, valid = inputs(cfg)
    with torch.no_grad():
        a = model(images, grid, valid).consistency
        for p in model.romni.ref_weights.parameters():
            p.add_(torch.randn_like(p))
        b = model(images, grid, valid).consistency
    assert not torch.allclose(a, b)


def test_training_is_stochastic_eval_is_deterministic():
    cfg = tiny_cfg()
    model = make(cfg)
    images, grid, valid = inputs(cfg)
    model.train()
    a = model(images, grid, valid).consistency
    b = model(images, grid, valid).consistency
    assert not torch.allclose(a, b)
    model.eval()
    with torch.no_grad():
        torch.testing.assert_close(model(images, grid, valid).consistency, model(images, grid, valid).consistency)


def test_tau_positive_and_learned():
    cfg = tiny_cfg(tau_init=0.2)
    model = make(cfg)
    assert abs(float(model.tau.detach()) - 0.2) < 1e-6
    with torch.no_grad():
        model.tau_raw.fill_(-30.0)
    assert float(model.tau.detach()) > 0


def test_sequence_loss_values():
    gt = torch.tensor([[[1.0, 2.0, float("nan")]]])
    valid = torch.tensor([[[True, True, False]]])
    preds = [torch.tensor([[[0.0, 0.0, 5.0]]]), torch.tensor([[[1.0, 3.0, 5.0]]])]
    # gamma^(M-i): first prediction weighted 0.9, last 1.0; means over the 2 valid pixels
    expect = 0.9 * (1.0 + 2.0) / 2 + 1.0 * (0.0 + 1.0) / 2
    assert abs(float(sequence_loss(preds, gt, valid, gamma=0.9)) - expect) < 1e-6
    assert float(sequence_loss(preds, gt, torch.zeros_like(valid))) == 0.0


def _peaked_volume(peak: torch.Tensor, num: int) -> torch.Tensor:
    """Cosine-like (B, D', h', w') volume: 1 at hypothesis ``peak`` (B, h', w'), falling to -1 away from it."""
    d = torch.arange(num, dtype=torch.float32)[None, :, None, None]
    return (1.0 - 0.5 * (d - peak[:, None].float()).abs()).clamp(-1, 1)


def test_volume_loss_prefers_a_volume_peaked_at_the_truth():
    b, dsw, hs, ws, num_out = 1, 8, 2, 3, 15  # output index j = 2 * sweep index (D - 1 = 2 (D' - 1))
    gt_sweep = torch.tensor([[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]])
    gt_out = (gt_sweep * 2).repeat_interleave(2, 1).repeat_interleave(2, 2)  # (1, 4, 6) at ERP resolution
    mask = torch.ones_like(gt_out, dtype=torch.bool)
    ok = torch.ones(b, dsw, hs, ws, dtype=torch.bool)
    right = volume_loss(_peaked_volume(gt_sweep, dsw), ok, gt_out, mask, num_out)
    wrong = volume_loss(_peaked_volume((gt_sweep + 3) % dsw, dsw), ok, gt_out, mask, num_out)
    assert float(right) < float(wrong) - 1.0
    # halfway between two hypotheses the two-hot target favours neither side
    half = (gt_out + 1.0).clamp(max=num_out - 1)
    lo = volume_loss(_peaked_volume(gt_sweep, dsw), ok, half, mask, num_out)
    hi = volume_loss(_peaked_volume((gt_sweep + 1).clamp(max=dsw - 1), dsw), ok, half, mask, num_out)
    assert abs(float(lo) - float(hi)) < 0.05


def test_volume_loss_masks_and_stays_finite():
    dsw, num_out = 6, 11
    cost = torch.randn(1, dsw, 2, 2, requires_grad=True)
    ok = torch.ones(1, dsw, 2, 2, dtype=torch.bool)
    ok[0, :, 0, 0] = False  # a pixel no pair sees: excluded, and no NaN from its empty softmax
    ok[0, 3:, 1, 1] = False  # target voxel invalid: excluded
    gt = torch.full((1, 4, 4), 8.0)  # sweep index 4 (output 8)
    mask = torch.ones_like(gt, dtype=torch.bool)
    mask[0, 2, 0] = False  # one ERP pixel of the 2x2 block of sweep pixel (1, 0): whole block excluded
    loss = volume_loss(cost, ok, gt, mask, num_out)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(cost.grad).all()
    touched = cost.grad.abs().sum(dim=1)[0] > 0
    assert touched.tolist() == [[False, True], [False, False]]  # only sweep pixel (0, 1) counts
    # nothing valid: 0, still attached
    zero = volume_loss(cost, ok, gt, torch.zeros_like(mask), num_out)
    assert float(zero.detach()) == 0.0 and zero.requires_grad


def test_volume_loss_of_a_bf16_volume_matches_fp32():
    """Under CPU/CUDA bf16 autocast the volume arrives in bf16: the loss must still count every pixel."""
    dsw, num_out = 6, 11
    cost = torch.randn(2, dsw, 2, 3, generator=torch.Generator().manual_seed(0)).tanh()
    ok = torch.ones_like(cost, dtype=torch.bool)
    gt = torch.rand(2, 4, 6, generator=torch.Generator().manual_seed(1)) * (num_out - 1)
    mask = torch.ones_like(gt, dtype=torch.bool)
    ref = volume_loss(cost.bfloat16().float(), ok, gt, mask, num_out)
    low = volume_loss(cost.bfloat16(), ok, gt, mask, num_out)
    assert float(ref) > 0.5
    torch.testing.assert_close(low.float(), ref, atol=1e-4, rtol=1e-4)


def test_index_scaling_half_to_full_resolution():
    """Sweep index i -> output index i (D-1)/(D'-1): the last sweep hypothesis is the last output bin."""
    cfg = tiny_cfg(iterations=1)
    model = make(cfg).eval()
    images, grid, valid = inputs(cfg)
    with torch.no_grad():
        for p in model.update.delta[-1].parameters():
            p.zero_()
        model.update.delta[-1].bias.fill_(100.0)  # push d to the far end: clamped at D'-1
        out = model(images, grid, valid)
    torch.testing.assert_close(out.index_predictions[-1], torch.full_like(out.index_predictions[-1], cfg.num_invdepth - 1.0))


def test_config_validation_and_presets():
    paper = model_preset("paper")
    assert (paper.input_height, paper.input_width, paper.num_invdepth, paper.feature_channels) == (768, 800, 192, 32)
    assert (paper.erp.height, paper.erp.width, paper.iterations) == (160, 640, 12)
    cpu = model_preset("cpu")
    assert cpu.erp.width % 8 == 0 and cpu.erp.width >= 256
    with pytest.raises(ConfigError):
        dataclasses.replace(cpu, num_invdepth=2)
    with pytest.raises(ConfigError):
        dataclasses.replace(cpu, erp=ErpConfig(64, 250, 45.0))
    with pytest.raises(ConfigError):
        model_preset("nope")
    with pytest.raises(ConfigError, match="in_channels must be 1"):  # the input pipeline is grey
        dataclasses.replace(cpu, in_channels=3)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA not available")
def test_cuda_matches_cpu():
    cfg = tiny_cfg()
    model = make(cfg).eval()
    images, grid, valid = inputs(cfg)
    with torch.no_grad():
        ref = model(images, grid, valid)
        gpu = model.cuda()(images.cuda(), grid.cuda(), valid.cuda())
    torch.testing.assert_close(gpu.index_predictions[-1].cpu(), ref.index_predictions[-1], atol=1e-2, rtol=0)
    torch.testing.assert_close(gpu.confidence.cpu(), ref.confidence, atol=1e-3, rtol=0)


def test_sweep_features_zero_out_of_view_and_absent_views_exactly_like_masking():
    """Moving out-of-view samples off the image gives the masked volume and gradient, no mask pass."""
    import torch.nn.functional as F

    from freeomnimvs_ros.core.model.extractor import sweep_features

    g = torch.Generator().manual_seed(5)
    b, v, c, hf, wf, d, h, w = 2, 3, 4, 6, 7, 3, 4, 5
    feats = torch.randn(b, v, c, hf, wf, generator=g, dtype=torch.float64, requires_grad=True)
    grid = torch.rand(v, d, h, w, 2, generator=g, dtype=torch.float64) * 2.4 - 1.2  # some just off the image
    grid_valid = torch.rand(v, d, h, w, generator=g) > 0.4
    grid_valid[0, 0, 0, 0] = True
    grid[0, 0, 0, 0] = torch.tensor([1.05, 0.0])  # in view but half a pixel past the border: partial sample
    present = torch.tensor([[True, True, True], [True, False, True]])
    out = sweep_features(feats, grid, grid_valid, present)

    feats_ref = feats.detach().clone().requires_grad_(True)
    src = feats_ref.transpose(0, 1).reshape(v, b * c, hf, wf)
    ref = F.grid_sample(src, grid.reshape(v, d * h, w, 2), mode="bilinear", padding_mode="zeros",
                        align_corners=False).view(v, b, c, d, h, w).transpose(0, 1)
    mask = grid_valid.unsqueeze(0) & present[:, :, None, None, None]
    ref = ref * mask.unsqueeze(2)
    torch.testing.assert_close(out, ref, atol=1e-12, rtol=0)
    assert out[1, 1].abs().max() == 0 and out[0, 0, :, 0, 0, 0].abs().max() > 0
    weights = torch.randn(out.shape, generator=g, dtype=torch.float64)
    (out * weights).sum().backward()
    (ref * weights).sum().backward()
    torch.testing.assert_close(feats.grad, feats_ref.grad, atol=1e-12, rtol=0)
    assert feats.grad[1, 1].abs().max() == 0


def test_sweep_backward_by_sparse_products_equals_grid_sample_backward():
    """SweepCache: the same forward, the gradient of grid_sample to float rounding; built once per grid."""
    from freeomnimvs_ros.core.model.extractor import SweepCache, sweep_features

    g = torch.Generator().manual_seed(6)
    b, v, c, hf, wf, d, h, w = 2, 3, 4, 6, 7, 3, 4, 5
    grid = torch.rand(v, d, h, w, 2, generator=g, dtype=torch.float64) * 2.4 - 1.2  # some off the image
    grid[0, 0, 0, :3] = torch.tensor([[1.05, 0.0], [-1.05, 0.3], [0.2, 1.04]], dtype=torch.float64)  # partial taps
    grid_valid = torch.rand(v, d, h, w, generator=g) > 0.4
    present = torch.tensor([[True, True, True], [True, False, True]])
    cache = SweepCache()
    for step in range(3):
        feats = torch.randn(b, v, c, hf, wf, generator=g, dtype=torch.float64, requires_grad=True)
        out = sweep_features(feats, grid, grid_valid, present, cache)
        ref = sweep_features(feats, grid, grid_valid, present)  # grid_sample's own backward
        assert torch.equal(out, ref)
        weights = torch.randn(out.shape, generator=g, dtype=torch.float64)
        got, = torch.autograd.grad((out * weights).sum(), feats)
        expected, = torch.autograd.grad((ref * weights).sum(), feats)
        torch.testing.assert_close(got, expected, atol=1e-12, rtol=0)
        assert got.abs().max() > 0 and got[1, 1].abs().max() == 0
        matrices = cache.matrices(grid, grid_valid, hf, wf, torch.float64)  # what the backward used
        if step == 0:
            first = matrices
        elif step == 1:
            assert matrices is first  # the same grid: not rebuilt
            with torch.no_grad():
                grid[1] *= 0.9  # modified in place: rebuilt for the next step
        else:
            assert matrices is not first


def test_sweep_cache_keeps_the_masked_grid_until_the_grid_changes():
    """The masked grid is built once per grid (every pass used to mask it again) and is exactly the
    uncached one; inference through the cache equals inference without it."""
    from freeomnimvs_ros.core.model.extractor import SweepCache, _masked_grid, sweep_features

    g = torch.Generator().manual_seed(7)
    v, d, h, w = 3, 4, 5, 6
    grid = torch.rand(v, d, h, w, 2, generator=g) * 2.2 - 1.1
    grid_valid = torch.rand(v, d, h, w, generator=g) > 0.3
    cache = SweepCache()
    first = cache.masked_grid(grid, grid_valid, torch.float32)
    assert torch.equal(first, _masked_grid(grid, grid_valid, torch.float32)) and first.shape == (v, d * h, w, 2)
    assert (first[~grid_valid.reshape(v, d * h, w)] == 4.0).all()  # out of view: off the image
    assert cache.masked_grid(grid, grid_valid, torch.float32) is first  # not rebuilt
    grid_valid[0, 0, 0, 0] = not bool(grid_valid[0, 0, 0, 0])  # modified in place: rebuilt
    second = cache.masked_grid(grid, grid_valid, torch.float32)
    assert second is not first and torch.equal(second, _masked_grid(grid, grid_valid, torch.float32))
    assert cache.masked_grid(grid, grid_valid, torch.float64).dtype == torch.float64  # another dtype: rebuilt
    feats = torch.randn(2, v, 4, 7, 8, generator=g)
    with torch.inference_mode():
        assert torch.equal(sweep_features(feats, grid, grid_valid, None, cache), sweep_features(feats, grid, grid_valid))


def test_sweep_cache_keeps_the_last_grids_it_can_hold():
    """Training with calibration jitter sweeps with a few grids in turn: a cache that holds them all
    builds each grid's matrices once; one grid fewer and every change rebuilds."""
    from freeomnimvs_ros.core.model.extractor import SweepCache

    g = torch.Generator().manual_seed(8)
    grids = [(torch.rand(2, 3, 4, 5, 2, generator=g) * 2 - 1, torch.rand(2, 3, 4, 5, generator=g) > 0.3)
             for _ in range(3)]
    for capacity, rebuilt in ((3, 3), (2, 9)):
        cache, built = SweepCache(capacity), 0
        seen: dict[int, list] = {}
        for k in range(9):  # 0, 1, 2, 0, 1, 2, ...
            grid, valid = grids[k % 3]
            matrices = cache.matrices(grid, valid, 6, 7, torch.float32)
            built += matrices is not seen.get(k % 3)
            seen[k % 3] = matrices
        assert built == rebuilt, capacity
    with pytest.raises(ValueError, match="capacity must be >= 1"):
        SweepCache(0)


def test_inference_path_equals_the_autograd_path_in_eval():
    """No-grad inference (channels-last buffers, in-place GRU) computes what the recorded path does."""
    cfg = tiny_cfg(iterations=3)
    model = make(cfg).eval()
    images, grid, valid = inputs(cfg, batch=2)
    with torch.no_grad():
        fast = model(images, grid, valid)
    recorded = model(images, grid, valid)
    assert recorded.index_predictions[-1].requires_grad
    torch.testing.assert_close(fast.index_predictions[-1], recorded.index_predictions[-1].detach(), atol=1e-4, rtol=0)
    torch.testing.assert_close(fast.confidence, recorded.confidence, atol=1e-5, rtol=0)
