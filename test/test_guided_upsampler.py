"""Guided upsampling: the candidate geometry, the photo-consistency score, growth and training."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from freeomnimvs_ros.core.checkpoint import grow_checkpoint, load_model, save_checkpoint
from freeomnimvs_ros.core.config import ConfigError, ErpConfig, ModelConfig, SynthConfig
from freeomnimvs_ros.core.data.synth.raycast import cast
from freeomnimvs_ros.core.data.synth.render import SynthRenderer
from freeomnimvs_ros.core.data.synth.scene import random_scene
from freeomnimvs_ros.core.data.synth.textures import make_bank
from freeomnimvs_ros.core.geometry import build_sweep_grid, default_rig_path, erp_rays, load_rig
from freeomnimvs_ros.core.geometry.erp import InvDepthHypotheses
from freeomnimvs_ros.core.model import FreeOmniMVS, sequence_loss
from freeomnimvs_ros.core.model.corr import pair_correlation
from freeomnimvs_ros.core.model.layers import coarse_windows, convex_upsample
from freeomnimvs_ros.core.model.upsample import (
    candidate_camera_coords, fine_to_coarse_units, sweep_table, to_coarse, to_fine,
)
from freeomnimvs_ros.core.train import select_trainable

torch.set_num_threads(1)
COARSE = ErpConfig(10, 40, 45.0)
FINE = ErpConfig(20, 80, 45.0)
NUM_SWEEP = 12


def tiny_guided(**kw) -> ModelConfig:
    base = dict(
        input_height=24, input_width=28, erp=ErpConfig(8, 32, 45.0), num_invdepth=8, feature_channels=8,
        encoder_width=8, encoder_dilations=(1, 2), hidden_channels=16, context_channels=16, iterations=2,
        corr_levels=2, corr_radius=1, upsampler="guided", guide_channels=4,
    )
    return ModelConfig(**{**base, **kw})


def fine_pixel_centres(fine: ErpConfig, factor: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """Every fine pixel on the coarse grid, row-major: (P,), (P,)."""
    r, c = torch.meshgrid(torch.arange(fine.height, dtype=torch.float32),
                          torch.arange(fine.width, dtype=torch.float32), indexing="ij")
    return fine_to_coarse_units(r.reshape(-1), c.reshape(-1), fine.height // factor, factor)


@pytest.fixture(scope="module")
def rig():
    return load_rig(default_rig_path())


def test_interpolated_table_matches_the_exact_fine_sweep(rig):
    """Rays of fine pixels looked up in the half-resolution table land where the exact
    projection puts them (the table is smooth inside a field of view), seam included."""
    coarse = build_sweep_grid(rig, COARSE, NUM_SWEEP)
    fine = build_sweep_grid(rig, FINE, NUM_SWEEP)
    table = sweep_table(torch.from_numpy(coarse.grid), torch.from_numpy(coarse.valid), torch.float32)
    rows, cols = fine_pixel_centres(FINE)
    width = rig.cameras[0].camera.width
    errors, seam_errors, kept = [], [], 0
    for d in (0, 5, NUM_SWEEP - 1):
        coords, valid = candidate_camera_coords(table, rows, cols, torch.full_like(rows, float(d)))
        exact = torch.from_numpy(fine.grid[:, d].reshape(rig.num_views, -1, 2))
        exact_valid = torch.from_numpy(fine.valid[:, d].reshape(rig.num_views, -1))
        assert not (valid & ~exact_valid).any()  # valid only where the camera really sees the point
        kept += int(valid.sum())
        err_px = (coords - exact).norm(dim=-1) * width / 2  # normalised -> pixels
        errors.append(err_px[valid])
        seam = torch.zeros(FINE.height, FINE.width, dtype=torch.bool)
        seam[:, [0, FINE.width - 1]] = True
        seam_errors.append(err_px[valid & seam.reshape(1, -1)])
    errors, seam_errors = torch.cat(errors), torch.cat(seam_errors)
    assert kept > 0.8 * int(torch.from_numpy(fine.valid[:, [0, 5, NUM_SWEEP - 1]]).sum())
    assert errors.median() < 0.5 and torch.quantile(errors, 0.99) < 3.0, (errors.median(), errors.max())
    assert seam_errors.numel() > 0 and seam_errors.max() < 3.0


def test_true_depth_scores_higher_than_a_wrong_one(rig):
    """On a rendered scene, patch features sampled at the ray's true depth agree across the
    cameras better than at a depth a few bins off: the score the guide learns from."""
    cfg = SynthConfig(image_height=192, image_width=200, gt_height=40, gt_width=160, texture_size=64,
                      num_procedural=5, exposure_jitter=0.0, vignetting=0.0, noise_std=0.0, blur_sigma=0.0)
    renderer = SynthRenderer(rig, cfg)
    rng = np.random.default_rng(np.random.SeedSequence([3, 1]))
    scene = random_scene(rng, renderer.cfg, renderer.free, renderer.num_textures, kind="things")
    frame = renderer.render_scene(scene, make_bank(rng, 5, 64, rgb=False), rng)
    rays = erp_rays(FINE).reshape(-1, 3)
    invdepth = 1.0 / cast(scene, np.zeros(3), rays).t  # (P,) along each fine ray from the rig centre
    hyps = InvDepthHypotheses(NUM_SWEEP, renderer.rig.min_depth)
    true_idx = torch.from_numpy(np.clip(invdepth / hyps.max_invdepth * (NUM_SWEEP - 1), 0, NUM_SWEEP - 1))
    true_idx = true_idx.float()
    wrong_idx = torch.where(true_idx > NUM_SWEEP / 2, true_idx - 4, true_idx + 4)

    images = torch.from_numpy(np.stack(frame.images)).float()[:, None] / 255.0  # (V, 1, H, W)
    patches = F.unfold(images, 5, padding=2).view(images.shape[0], 25, *images.shape[-2:])
    patches = patches - patches.mean(dim=1, keepdim=True)  # zero-mean 5x5 patches: cosine = ZNCC
    coarse = build_sweep_grid(renderer.rig, COARSE, NUM_SWEEP)
    table = sweep_table(torch.from_numpy(coarse.grid), torch.from_numpy(coarse.valid), torch.float32)
    rows, cols = fine_pixel_centres(FINE)
    scores = {}
    for name, idx in (("true", true_idx), ("wrong", wrong_idx)):
        coords, valid = candidate_camera_coords(table, rows, cols, idx)
        sampled = F.grid_sample(patches, coords.unsqueeze(1), align_corners=False)[:, :, 0]  # (V, 25, P)
        corr, pair_valid = pair_correlation(sampled[None, :, :, None, :, None], valid[None, :, None, :, None])
        scores[name] = corr.sum(dim=1).flatten() / pair_valid.sum(dim=1).flatten().clamp_min(1)
        seen = valid.sum(dim=0) >= 2
    margin = (scores["true"] - scores["wrong"])[seen]
    assert seen.float().mean() > 0.5
    assert margin.median() > 0.2 and (margin > 0).float().mean() > 0.75, (margin.median(), (margin > 0).float().mean())


def test_fine_layout_is_the_one_convex_upsampling_reads():
    """to_fine puts each fine pixel's 9 logits where convex_upsample applies them; to_coarse inverts it."""
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 1, 5, 8, generator=g)
    mask = torch.randn(2, 9 * 4, 5, 8, generator=g)
    weights = torch.softmax(to_fine(mask, 2), dim=1)  # (2, 9, 10, 16)
    values = coarse_windows(x)[:, 0].repeat_interleave(2, dim=2).repeat_interleave(2, dim=3)
    torch.testing.assert_close((weights * values).sum(dim=1, keepdim=True), convex_upsample(x, mask, 2))
    assert torch.equal(to_coarse(to_fine(mask, 2), 2), mask)


def _inputs(cfg: ModelConfig, batch: int = 2, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    d, h, w = cfg.sweep_num_invdepth, cfg.sweep_erp.height, cfg.sweep_erp.width
    images = torch.rand(batch, 4, 1, cfg.input_height, cfg.input_width, generator=g)
    grid = torch.rand(4, d, h, w, 2, generator=g) * 2 - 1
    valid = torch.rand(4, d, h, w, generator=g) > 0.25
    return images, grid, valid


def test_growing_the_guide_keeps_the_function_and_the_guide_trains(tmp_path):
    torch.manual_seed(0)
    convex = FreeOmniMVS(tiny_guided(upsampler="convex")).eval()
    save_checkpoint(tmp_path / "convex.pt", convex)
    grown, _ = grow_checkpoint(tmp_path / "convex.pt", tmp_path / "guided.pt", upsampler="guided")
    model, _ = load_model(tmp_path / "guided.pt")
    assert model.cfg.upsampler == "guided" and hasattr(model, "guide")
    images, grid, valid = _inputs(model.cfg)
    with torch.no_grad():
        before = convex(images, grid, valid).index_predictions[-1]
        after = model.eval()(images, grid, valid).index_predictions[-1]
    assert torch.allclose(before, after, atol=1e-6)  # the zero-initialised head is a no-op

    trainable = select_trainable(model, ["guide."])
    assert {id(p) for p in trainable} == {id(p) for p in model.guide.parameters()}
    frozen = {n: p.detach().clone() for n, p in model.named_parameters() if not n.startswith("guide.")}
    opt = torch.optim.Adam(trainable, lr=1e-2)
    model.train()
    gt = torch.rand(2, model.cfg.erp.height, model.cfg.erp.width) * (model.cfg.num_invdepth - 1)
    ok = torch.ones_like(gt, dtype=torch.bool)
    for _ in range(3):
        loss = sequence_loss(model(images, grid, valid).index_predictions, gt, ok)
        opt.zero_grad()
        loss.backward()
        opt.step()
    for name, p in model.named_parameters():
        if name.startswith("guide."):
            assert p.grad is not None and p.grad.abs().sum() > 0, name  # every guide layer learns
        else:
            assert p.grad is None and torch.equal(p, frozen[name]), name
    with torch.no_grad():
        moved = model.eval()(images, grid, valid).index_predictions[-1]
    assert not torch.allclose(moved, before)
    with pytest.raises(ValueError, match="matches no parameter"):
        select_trainable(model, ["nonexistent."])


def test_guided_model_properties():
    """With a guide that acts, view order does not matter and an absent camera is a removed one."""
    cfg = tiny_guided()
    torch.manual_seed(1)
    model = FreeOmniMVS(cfg).eval()
    with torch.no_grad():
        for p in model.guide.head[-1].parameters():
            p.normal_(0, 1.0)  # a guide that acts
    images, grid, valid = _inputs(cfg, batch=1)
    perm = torch.tensor([2, 0, 3, 1])
    with torch.no_grad():
        out = model(images, grid, valid).index_predictions[-1]
        out_perm = model(images[:, perm], grid[perm], valid[perm]).index_predictions[-1]
        present = torch.tensor([[True, True, False, True]])
        absent = model(images, grid, valid, view_present=present).index_predictions[-1]
        keep = torch.tensor([0, 1, 3])
        removed = model(images[:, keep], grid[keep], valid[keep]).index_predictions[-1]
        convex = FreeOmniMVS(dataclasses.replace(cfg, upsampler="convex"))
        convex.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("guide.")})
        plain = convex.eval()(images, grid, valid).index_predictions[-1]
    assert torch.allclose(out, out_perm, atol=1e-4)
    assert torch.allclose(absent, removed, atol=2e-3)  # the tolerance of the convex model's own test
    assert not torch.allclose(out, plain, atol=1e-3)  # the guide acts


def test_guided_config_validation():
    with pytest.raises(ConfigError, match="upsampler"):
        tiny_guided(upsampler="bicubic")
    with pytest.raises(ConfigError, match="guide_channels"):
        tiny_guided(guide_channels=0)
