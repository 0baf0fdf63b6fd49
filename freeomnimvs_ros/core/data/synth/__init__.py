"""Deterministic multi-fisheye scene renderer writing the OmniMVS dataset format.

``SynthRenderer(rig, SynthConfig(...)).render(seed, index)`` -> ``Frame`` (images +
ERP inverse-depth GT); ``writer.generate`` writes a dataset folder; ``cli`` is the
command line (docs/synthetic_data.md).
"""

from .render import Frame, SynthRenderer
from .writer import generate

__all__ = ["Frame", "SynthRenderer", "generate"]
