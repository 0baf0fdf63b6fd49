"""Reduced precision: choosing it per device, bf16 autocast on the CPU, the estimator and training."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

import freeomnimvs_ros.core.precision as precision_mod
from freeomnimvs_ros.core.config import ConfigError, ErpConfig, ModelConfig, NodeConfig, TrainConfig
from freeomnimvs_ros.core.inference import DepthEstimator
from freeomnimvs_ros.core.model import FreeOmniMVS
from freeomnimvs_ros.core.precision import autocast, resolve_precision

torch.set_num_threads(1)
CPU = torch.device("cpu")
TINY = ModelConfig(
    preset="cpu", input_height=48, input_width=50, erp=ErpConfig(8, 32, 45.0), num_invdepth=8,
    feature_channels=8, encoder_width=8, encoder_dilations=(1,), hidden_channels=8, context_channels=8,
    iterations=2, corr_levels=1, corr_radius=1,
)


def test_resolve_precision_per_device(monkeypatch, caplog):
    with pytest.raises(ValueError, match=r"one of auto\|fp32\|bf16\|fp16, got 'fp64'"):
        resolve_precision("fp64", CPU)
    monkeypatch.setattr(precision_mod, "native_bf16", lambda device: True)
    assert resolve_precision("auto", CPU) == "bf16"
    assert resolve_precision("fp32", CPU) == "fp32"
    monkeypatch.setattr(precision_mod, "native_bf16", lambda device: False)
    assert resolve_precision("auto", CPU) == "fp32"
    with caplog.at_level(logging.WARNING, logger=precision_mod.__name__):
        assert resolve_precision("fp16", CPU) == "fp32"  # fp16 is CUDA-only
        assert resolve_precision("bf16", CPU) == "bf16"  # asked for explicitly: runs, emulated
    assert "fp16 runs on CUDA only" in caplog.text and "emulated" in caplog.text


def test_native_bf16_on_cuda_needs_ampere_on_that_very_device(monkeypatch):
    """Volta/Turing GPUs only emulate bf16 (torch's is_bf16_supported() says True there): fp32 is
    the faster choice; and a cuda:1 of another generation than GPU 0 is judged by itself."""
    capability = {0: (7, 5), 1: (8, 6)}
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: capability[torch.device(device).index])
    assert precision_mod.native_bf16(torch.device("cuda:0")) is False
    assert precision_mod.native_bf16(torch.device("cuda:1")) is True


def test_native_bf16_is_false_where_torch_cannot_tell(monkeypatch):
    monkeypatch.delattr(torch.cpu, "_is_amx_tile_supported", raising=False)
    assert precision_mod.native_bf16(CPU) is False
    assert precision_mod.native_bf16(torch.device("meta")) is False


def test_bf16_autocast_keeps_the_sweep_coordinates_in_fp32():
    """Rounded to bf16, the sampling coordinates would be off by up to 0.004 of the map width."""
    from freeomnimvs_ros.core.model.extractor import SweepCache, sweep_features

    g = torch.Generator().manual_seed(3)
    feats = torch.randn(1, 2, 4, 40, 48, generator=g).to(torch.bfloat16)
    grid = torch.rand(2, 3, 5, 6, 2, generator=g) * 1.8 - 0.9
    valid = torch.ones(2, 3, 5, 6, dtype=torch.bool)
    exact = sweep_features(feats.float(), grid, valid)  # the bf16 features, sampled at the exact points
    for cache in (None, SweepCache()):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got = sweep_features(feats, grid, valid, cache=cache)
        torch.testing.assert_close(got.float(), exact, rtol=0, atol=1e-5)


def test_bf16_autocast_runs_the_convolutions_in_bf16_close_to_fp32():
    torch.manual_seed(0)
    model = FreeOmniMVS(TINY).eval()
    g = torch.Generator().manual_seed(1)
    d, h, w = TINY.sweep_num_invdepth, TINY.sweep_erp.height, TINY.sweep_erp.width
    images = torch.rand(1, 4, 1, 48, 50, generator=g)
    grid = torch.rand(4, d, h, w, 2, generator=g) * 2 - 1
    valid = torch.ones(4, d, h, w, dtype=torch.bool)
    seen: list[torch.dtype] = []
    hook = model.encoder.register_forward_hook(lambda mod, inp, out: seen.append(out.dtype))
    with torch.no_grad():
        ref = model(images, grid, valid)
        with autocast(CPU, "bf16"):
            low = model(images, grid, valid)
    hook.remove()
    assert seen == [torch.float32, torch.bfloat16]
    # the depth state stays fp32 (bf16 would round an index near 20 to 1/8 bin), and the diagnostics
    # that numpy reads (coarse index, upsampling logits) come out fp32 too
    assert low.index_predictions[-1].dtype == low.coarse_index.dtype == low.confidence.dtype == torch.float32
    assert low.upsample_logits.dtype == torch.float32
    ref_idx, low_idx = ref.index_predictions[-1], low.index_predictions[-1].float()
    assert torch.isfinite(low_idx).all() and low_idx.min() >= 0 and low_idx.max() <= TINY.num_invdepth - 1
    assert (low_idx - ref_idx).abs().mean() < 0.05 * TINY.num_invdepth  # bf16 rounding, not another answer
    with torch.no_grad(), autocast(CPU, "fp32"):  # fp32 autocast is no autocast at all
        assert torch.equal(model(images, grid, valid).index_predictions[-1], ref_idx)


def test_estimator_in_bf16_returns_float32_maps_near_the_fp32_ones(tmp_path):
    images = [np.random.default_rng(v).integers(0, 255, (96, 100), dtype=np.uint8) for v in range(4)]
    torch.manual_seed(0)
    fp32 = DepthEstimator(TINY, checkpoint=None, device="cpu", precision="fp32", cache_dir=tmp_path)
    bf16 = DepthEstimator(TINY, checkpoint=None, device="cpu", precision="bf16", cache_dir=tmp_path)
    bf16.model.load_state_dict(fp32.model.state_dict())
    assert (fp32.precision, bf16.precision) == ("fp32", "bf16")
    a, b = fp32.estimate(images), bf16.estimate(images)
    assert b.invdepth.dtype == np.float32 and b.confidence.dtype == np.float32
    span = 1.0 / fp32.rig.min_depth
    assert np.abs(a.invdepth - b.invdepth).mean() < 0.05 * span
    auto = DepthEstimator(TINY, checkpoint=None, device="cpu", cache_dir=tmp_path)  # the default
    assert auto.precision == resolve_precision("auto", CPU)


def test_node_config_precision_default_and_refusal():
    assert NodeConfig().precision == "auto"
    with pytest.raises(ConfigError, match="precision must be auto\\|fp32\\|bf16\\|fp16, got 'double'"):
        NodeConfig(precision="double")


def test_training_autocasts_where_bf16_is_native(monkeypatch, tmp_path, capsys):
    import freeomnimvs_ros.core.train as train_module

    seen: list[TrainConfig] = []
    monkeypatch.setattr(train_module, "train", lambda cfg, model_cfg, resume: seen.append(cfg) or tmp_path / "f.pt")
    base = ["--data", str(tmp_path), "--out", str(tmp_path / "run")]
    assert train_module.main(base) == 0 and seen[0].mixed_precision
    assert train_module.main(base + ["--no-mixed-precision"]) == 0 and not seen[1].mixed_precision
