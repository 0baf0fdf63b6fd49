"""An exponential moving average of a model's weights, kept beside the training run.

After each optimiser step, ``average <- decay * average + (1 - decay) * weights`` for every
floating-point entry of the state dict (integer entries are copied). The average starts from
the weights at the step it is created, so the start's share fades as ``decay ** steps``: with
0.999, about 13 % of a 2000-step fine-tune's start remains. Averaged weights are often a
little better than the last ones; ``omni_train --ema-decay`` writes them as ``final_ema.pt``
beside ``final.pt``, and the run is chosen between them on val.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn


class WeightEma:
    """The moving average of ``model``'s state dict (on the model's device)."""

    def __init__(self, model: nn.Module, decay: float, start_step: int = 0) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"EMA decay must be in (0, 1), got {decay}")
        self.decay = float(decay)
        self.start_step = int(start_step)  # the optimiser step the average started at
        self.average = {name: value.detach().clone() for name, value in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """Fold the model's current weights into the average (call after each optimiser step)."""
        for name, value in model.state_dict().items():
            avg = self.average[name]
            if avg.is_floating_point():
                avg.lerp_(value.detach().to(avg.dtype), 1.0 - self.decay)
            else:
                avg.copy_(value)

    def state_dict(self) -> dict[str, Any]:
        """Plain tensors and numbers: loadable with ``torch.load(..., weights_only=True)``."""
        return {"decay": self.decay, "start_step": self.start_step,
                "average": {name: value.detach().cpu() for name, value in self.average.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a saved average (a resumed run); its names and shapes must be the model's."""
        saved = state["average"]
        if set(saved) != set(self.average) or any(saved[k].shape != v.shape for k, v in self.average.items()):
            raise ValueError("the saved EMA does not fit this model's weights")
        for name, value in saved.items():
            self.average[name].copy_(value)
        self.start_step = int(state["start_step"])

    def copy_to(self, model: nn.Module) -> None:
        """Load the average into ``model`` (same architecture)."""
        model.load_state_dict(self.average, strict=True)
