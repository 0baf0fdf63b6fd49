"""Contact sheet of one frame: the fisheye images in a grid above the GT inverse-depth ERP."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np


def colorize_invdepth(invdepth: np.ndarray, max_invdepth: float | None = None) -> np.ndarray:
    """(h, w) inverse depth -> (h, w, 3) uint8 BGR turbo map; inverse depth 0 (sky) is black."""
    top = float(max_invdepth or max(float(invdepth.max()), 1e-6))
    scaled = np.clip(invdepth / top, 0.0, 1.0)
    color = cv2.applyColorMap(np.rint(scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    color[invdepth <= 0] = 0
    return color


def contact_sheet(images: Sequence[np.ndarray], invdepth: np.ndarray, width: int = 800,
                  max_invdepth: float | None = None) -> np.ndarray:
    """BGR uint8 sheet ``width`` pixels wide: images 2 per row (RGB or grey), GT ERP below."""
    cols = 2 if len(images) > 1 else 1
    rows = math.ceil(len(images) / cols)
    h, w = images[0].shape[:2]
    tile_w = width // cols
    tile_h = round(h * tile_w / w)
    sheet_imgs = np.zeros((rows * tile_h, cols * tile_w, 3), np.uint8)
    for i, img in enumerate(images):
        bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        r, c = divmod(i, cols)
        sheet_imgs[r * tile_h : (r + 1) * tile_h, c * tile_w : (c + 1) * tile_w] = cv2.resize(
            bgr, (tile_w, tile_h), interpolation=cv2.INTER_AREA)
    gt = colorize_invdepth(invdepth, max_invdepth)
    gt_w = cols * tile_w
    gt = cv2.resize(gt, (gt_w, gt_w * gt.shape[0] // gt.shape[1]), interpolation=cv2.INTER_NEAREST)
    return np.concatenate([sheet_imgs, gt], 0)


def write_preview(path: str | os.PathLike[str], images: Sequence[np.ndarray], invdepth: np.ndarray,
                  width: int = 800, max_invdepth: float | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), contact_sheet(images, invdepth, width, max_invdepth),
                       [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        from ...cli import OutputError

        raise OutputError(f"cannot write preview {path} (a folder or file there that cannot be written?)")
    return path
