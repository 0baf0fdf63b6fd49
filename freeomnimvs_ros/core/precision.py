"""Reduced-precision inference and training: where bf16 runs natively and how to enter it.

bf16 autocast runs the convolutions and matrix products in bfloat16 (parameters stay
fp32). On a CUDA GPU with bf16 support, or a CPU with AMX or AVX512-BF16 instructions
(Intel Sapphire Rapids and later, AMD Zen 4 and later), the development CPU ran this
network's inference 1.2-1.3x and its training steps about 1.5x faster, at a cost of about
0.01 bins of MAE (README, "Precision"). On a CPU without them bf16 is emulated and expected to be slower
than fp32, which is why ``auto`` checks.
"""

from __future__ import annotations

import contextlib
import logging
from typing import ContextManager

import torch

from .config import PRECISIONS, Precision

_LOG = logging.getLogger(__name__)

_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def native_bf16(device: torch.device) -> bool:
    """True when ``device`` computes bf16 in hardware (CUDA with bf16; CPU with AMX or AVX512-BF16)."""
    if device.type == "cuda":
        # compute capability 8.0 (Ampere) and later: is_bf16_supported() also says True where bf16 is
        # only emulated (Volta, Turing, Jetson Xavier), and it asks the current device, not this one
        return torch.cuda.is_available() and torch.cuda.get_device_capability(device) >= (8, 0)
    if device.type != "cpu":
        return False
    try:  # private helpers of torch.cpu; absent or False on other architectures
        return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())
    except AttributeError:
        return False


def resolve_precision(precision: str, device: torch.device) -> str:
    """The precision to run on ``device``: ``auto`` -> bf16 where it is native (:func:`native_bf16`), else fp32.

    fp16 runs on CUDA only; asked for elsewhere it falls back to fp32 with a warning. bf16
    asked for where it is not native runs (emulated), with a warning that it is slow.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {'|'.join(PRECISIONS)}, got {precision!r}")
    if precision == "auto":
        return "bf16" if native_bf16(device) else "fp32"
    if precision == "fp16" and device.type != "cuda":
        _LOG.warning("precision fp16 runs on CUDA only; running fp32 on %s", device)
        return "fp32"
    if precision == "bf16" and not native_bf16(device):
        _LOG.warning("precision bf16 is emulated on %s (no AMX / AVX512-BF16 / CUDA bf16): expect it to be "
                     "slower than fp32", device)
    return precision


def autocast(device: torch.device, precision: str) -> ContextManager[object]:
    """Autocast context for a resolved precision (``fp32``: no autocast)."""
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=_DTYPES[precision])
