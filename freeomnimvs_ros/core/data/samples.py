"""Turn OmniMVS frames into model inputs and targets (shared by training, evaluation and inference)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import cv2
import numpy as np

from ..config import ErpConfig, ModelConfig
from ..geometry.erp import InvDepthHypotheses, erp_pixel_of_ray, erp_rays
from .omnimvs import GT_PHI_MAX_DEG, OmniMVSDataset, gt_masks

if TYPE_CHECKING:
    from ..geometry.rig import RigCalibration


def to_gray_unit(image: np.ndarray) -> np.ndarray:
    """Any uint8 / uint16 / float image, grey or RGB(A), -> float32 (H, W) grey in [0, 1].

    Float images are intensities in [0, 1] and are clipped to it: 0..255 data as float would come
    out white (the node and ``omni_bag evaluate`` refuse such images, naming them)."""
    img = np.asarray(image)
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[..., :3]
        if img.shape[2] != 3:
            raise ValueError(f"expected a grey or RGB image, got shape {img.shape}")
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    elif img.ndim != 2:
        raise ValueError(f"expected a 2-D or 3-D image, got shape {img.shape}")
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    if img.dtype == np.uint16:
        return img.astype(np.float32) / 65535.0
    if np.issubdtype(img.dtype, np.floating):
        return np.clip(np.nan_to_num(img.astype(np.float32)), 0.0, 1.0)
    raise ValueError(f"unsupported image dtype {img.dtype}")


def input_masks(rig: "RigCalibration", cfg: ModelConfig) -> list[np.ndarray | None]:
    """Each camera's ``invalid_mask`` at the network's input size (bool, True = no scene), or None."""
    masks: list[np.ndarray | None] = []
    for cam in rig.cameras:
        pixels = cam.invalid_pixels
        if pixels is None:
            masks.append(None)
            continue
        size = (cfg.input_width, cfg.input_height)
        masks.append(cv2.resize(pixels.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0)
    return masks


def prepare_images(
    images: Sequence[np.ndarray | None], cfg: ModelConfig, invalid: Sequence[np.ndarray | None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Images (one per camera, None = absent) -> float32 (V, 1, H_in, W_in) in [0, 1] and present (V,) bool.

    ``invalid``: per camera, the :func:`input_masks` pixels set to 0 (black, like the corners outside
    a fisheye's image circle), so the robot's own body adds no texture to the features."""
    out = np.zeros((len(images), 1, cfg.input_height, cfg.input_width), dtype=np.float32)
    present = np.zeros(len(images), dtype=bool)
    for v, image in enumerate(images):
        if image is None:
            continue
        gray = to_gray_unit(image)
        if gray.shape != (cfg.input_height, cfg.input_width):
            gray = cv2.resize(gray, (cfg.input_width, cfg.input_height), interpolation=cv2.INTER_AREA)
        out[v, 0] = gray
        if invalid is not None and invalid[v] is not None:
            out[v, 0][invalid[v]] = 0.0
        present[v] = True
    return out, present


def erp_resample_coords(src: ErpConfig, dst: ErpConfig) -> np.ndarray:
    """Pixel (x, y) in ``src`` of every ``dst`` ERP pixel centre: float32 (h_dst, w_dst, 2)."""
    return erp_pixel_of_ray(erp_rays(dst), src).astype(np.float32)


@dataclass
class ErpTargets:
    """Ground truth on the model's ERP grid."""

    invdepth: np.ndarray  # float32 (h, w), 1/m
    train_mask: np.ndarray  # bool: supervised pixels (finite or sky, not a hole, not nearer than min depth)
    eval_valid: np.ndarray  # bool: DESIGN.md section 5 valid pixels (finite depth, not a hole)
    sky: np.ndarray  # bool: inverse depth 0, not a hole


def erp_nearest_lookup(src: ErpConfig, dst: ErpConfig) -> tuple[np.ndarray, np.ndarray]:
    """Row and column in ``src`` nearest to every ``dst`` pixel centre: two int64 (h_dst, w_dst)
    arrays (columns wrap in longitude, rows are clipped at the latitude limits)."""
    coords = erp_resample_coords(src, dst)
    cols = np.round(coords[..., 0]).astype(np.int64) % src.width
    rows = np.clip(np.round(coords[..., 1]), 0, src.height - 1).astype(np.int64)
    return rows, cols


def gt_erp(gt_full: np.ndarray, phi_max_deg: float) -> ErpConfig:
    """The GT file's own grid, cut to the latitude band +-``phi_max_deg`` (160 x 640 for +-45 deg
    of a 320 x 640 GT): the grid the published evaluation uses."""
    rows = max(2, int(round(gt_full.shape[0] * phi_max_deg / GT_PHI_MAX_DEG)))
    return ErpConfig(rows, gt_full.shape[1], phi_max_deg)


def erp_targets(gt_full: np.ndarray, erp: ErpConfig, min_depth: float) -> ErpTargets:
    """Nearest-neighbour resampling of a +-90 deg GT map (masks computed on the full map)."""
    valid_full, sky_full, _ = gt_masks(gt_full)
    src = ErpConfig(gt_full.shape[0], gt_full.shape[1], GT_PHI_MAX_DEG)
    iy, ix = erp_nearest_lookup(src, erp)
    invdepth = gt_full[iy, ix].astype(np.float32)
    valid = valid_full[iy, ix]
    sky = sky_full[iy, ix]
    in_range = invdepth <= 1.0 / min_depth + 1e-6
    return ErpTargets(invdepth, (valid & in_range) | sky, valid, sky)


def invdepth_to_model_index(invdepth: np.ndarray, cfg: ModelConfig, min_depth: float) -> np.ndarray:
    hyps = InvDepthHypotheses(cfg.num_invdepth, min_depth)
    return np.clip(hyps.invdepth_to_index(invdepth), 0, cfg.num_invdepth - 1).astype(np.float32)


@dataclass
class ModelSample:
    """One frame ready for the network (numpy; collated into tensors by the caller)."""

    images_u8: np.ndarray  # uint8 (V, H_in, W_in) grey, kept compact for the in-memory cache
    invdepth: np.ndarray  # float32 (h, w)
    gt_index: np.ndarray  # float32 (h, w) in the model's index domain
    train_mask: np.ndarray
    eval_valid: np.ndarray
    sky: np.ndarray
    frame: int


class ModelSampleSet:
    """An :class:`OmniMVSDataset` resized to a model configuration, optionally cached in RAM."""

    def __init__(self, dataset: OmniMVSDataset, cfg: ModelConfig, cache_in_memory: bool = False) -> None:
        if dataset.rig.num_views < 2:
            raise ValueError(f"{dataset.root}: need at least 2 cameras")
        if not dataset.has_gt:
            from .omnimvs import gt_widths

            others = gt_widths(dataset.root)
            raise ValueError(f"{dataset.root}: no ground truth (omnidepth_gt_{dataset.gt_width}) for training/"
                             "evaluation" + (f"; it has omnidepth_gt_ of widths {others}" if others else ""))
        self.dataset = dataset
        self.cfg = cfg
        self.rig = dataset.rig
        self._invalid = input_masks(self.rig, cfg)
        self._cache: dict[int, ModelSample] | None = {} if cache_in_memory else None

    def __len__(self) -> int:
        return len(self.dataset)

    def load(self, i: int) -> ModelSample:
        if self._cache is not None and i in self._cache:
            return self._cache[i]
        return self.load_with_gt_full(i)[0]

    def load_with_gt_full(self, i: int) -> tuple[ModelSample, np.ndarray]:
        """Sample ``i`` and its uncropped GT map, read from disk once (the cache keeps only the sample)."""
        frame = self.dataset.indices[i]
        images, _ = prepare_images(self.dataset.load_images(frame), self.cfg, self._invalid)
        gt_full = self.dataset.load_gt_full(frame)
        targets = erp_targets(gt_full, self.cfg.erp, self.rig.min_depth)
        sample = ModelSample(
            images_u8=np.round(images[:, 0] * 255).astype(np.uint8),
            invdepth=targets.invdepth,
            gt_index=invdepth_to_model_index(targets.invdepth, self.cfg, self.rig.min_depth),
            train_mask=targets.train_mask,
            eval_valid=targets.eval_valid,
            sky=targets.sky,
            frame=frame,
        )
        if self._cache is not None:
            self._cache[i] = sample
        return sample, gt_full
