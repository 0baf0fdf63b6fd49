"""FreeOmniMVS network (PyTorch): see freeomnimvs.py and DESIGN.md section 3."""

from .corr import CorrPyramid, RomniFusion, mean_fuse, pair_correlation, pair_index, vct_fuse
from .freeomnimvs import FreeOmniMVS, ModelOutput, sequence_loss, volume_loss
from .layers import ErpConv2d, convex_upsample, sample_depth

__all__ = [
    "FreeOmniMVS",
    "ModelOutput",
    "sequence_loss",
    "volume_loss",
    "vct_fuse",
    "mean_fuse",
    "pair_correlation",
    "pair_index",
    "RomniFusion",
    "CorrPyramid",
    "ErpConv2d",
    "convex_upsample",
    "sample_depth",
]
