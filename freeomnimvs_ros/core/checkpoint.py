"""Checkpoints: model weights plus the full configuration, loadable with ``weights_only=True``."""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from .config import ConfigError, ErpConfig, ModelConfig, from_dict, to_dict
from .model import FreeOmniMVS

CHECKPOINT_FORMAT = 1
DEFAULT_WEIGHTS = "freeomnimvs_cpu.pt"


class CheckpointError(RuntimeError):
    """A checkpoint cannot be used with this code (missing, corrupt or a config mismatch)."""


def default_checkpoint_path() -> Path:
    """The weights shipped inside the package (``freeomnimvs_ros/weights``)."""
    path = Path(str(resources.files("freeomnimvs_ros") / "weights" / DEFAULT_WEIGHTS))
    if not path.is_file():
        raise CheckpointError(f"packaged default weights not found at {path}")
    return path


def model_config_from_dict(data: dict[str, Any]) -> ModelConfig:
    data = dict(data)
    if isinstance(data.get("erp"), dict):
        data["erp"] = ErpConfig(**data["erp"])
    for key in ("encoder_dilations",):
        if isinstance(data.get(key), list):
            data[key] = tuple(data[key])
    return from_dict(ModelConfig, data, "checkpoint.model_config")


def save_checkpoint(path: str | os.PathLike[str], model: FreeOmniMVS, extra: dict[str, Any] | None = None) -> None:
    """Write weights + model config (+ optional training state) atomically."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model_config": to_dict(model.cfg),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        **(extra or {}),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt file, or pickled objects that weights_only refuses
        raise CheckpointError(f"{path}: not a loadable FreeOmniMVS checkpoint ({exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: unknown checkpoint format {payload.get('format') if isinstance(payload, dict) else type(payload)}")
    return payload


def load_model(path: str | os.PathLike[str], **overrides: Any) -> tuple[FreeOmniMVS, dict[str, Any]]:
    """Model from a checkpoint; ``overrides`` may change inference-only options (iterations, topk)."""
    payload = read_checkpoint(path)
    try:
        cfg_dict = {**payload["model_config"], **overrides}
        cfg = model_config_from_dict(cfg_dict)
    except (ConfigError, TypeError) as exc:
        raise CheckpointError(f"{path}: model config does not match this code: {exc}") from None
    model = FreeOmniMVS(cfg)
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except RuntimeError as exc:  # missing/unexpected keys or shape mismatches
        raise CheckpointError(f"{path}: weights do not match the model built from its config: {exc}") from None
    return model, payload
