"""Colour maps, colour bars and contact sheets shared by ``omni_evaluate`` and ``omni_demo`` (BGR uint8, OpenCV)."""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

__all__ = [
    "colorize_invdepth", "colorize_depth", "colorize_error", "colorize_confidence", "frame_panel",
    "colorbar", "depth_ticks", "labelled", "contact_sheet",
]

_FONT = cv2.FONT_HERSHEY_SIMPLEX


def colorize_invdepth(invdepth: np.ndarray, max_invdepth: float) -> np.ndarray:
    """Inverse depth -> BGR uint8 colour map (near = warm, far/sky = dark)."""
    scaled = np.clip(np.nan_to_num(invdepth) / max_invdepth, 0, 1)
    return cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)


def colorize_depth(depth_m: np.ndarray, min_depth: float) -> np.ndarray:
    """Depth in metres -> BGR uint8 colour map of its inverse (``colorize_invdepth`` scaled to
    1 / ``min_depth``): +inf (sky) is the far end of the map, NaN (no estimate) is black."""
    depth_m = np.asarray(depth_m)
    if not min_depth > 0:
        raise ValueError(f"min_depth must be > 0, got {min_depth}")
    with np.errstate(divide="ignore", invalid="ignore"):
        invdepth = np.where(depth_m > 0, 1.0 / depth_m, np.nan)
    img = colorize_invdepth(invdepth, 1.0 / min_depth)
    img[np.isnan(invdepth)] = 0
    return img


def colorize_error(error_bins: np.ndarray, valid: np.ndarray, max_error: float = 10.0) -> np.ndarray:
    """|index error| -> BGR colour map (black where not evaluated)."""
    scaled = np.clip(np.nan_to_num(error_bins) / max_error, 0, 1)
    img = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    img[~valid] = 0
    return img


def colorize_confidence(confidence: np.ndarray) -> np.ndarray:
    """Confidence in [0, 1] -> BGR colour map (viridis: dark = unsure)."""
    scaled = np.clip(np.nan_to_num(confidence), 0, 1)
    return cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)


def frame_panel(images_u8: np.ndarray, pred: np.ndarray, gt: np.ndarray, err_img: np.ndarray, max_inv: float) -> np.ndarray:
    """Fisheyes on top, then prediction / GT / error ERPs stacked."""
    w = pred.shape[1] * 3
    fish = np.concatenate(list(images_u8), axis=1)
    fish = cv2.cvtColor(cv2.resize(fish, (w, int(fish.shape[0] * w / fish.shape[1]))), cv2.COLOR_GRAY2BGR)
    up = lambda img: cv2.resize(img, (w, img.shape[0] * 3), interpolation=cv2.INTER_NEAREST)  # noqa: E731
    return np.concatenate([fish, up(colorize_invdepth(pred, max_inv)), up(colorize_invdepth(gt, max_inv)), up(err_img)], 0)


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.5) -> None:
    cv2.putText(img, text, org, _FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)


def colorbar(width: int, colormap: int, ticks: Sequence[tuple[float, str]], height: int = 30) -> np.ndarray:
    """Horizontal colour bar (BGR) of ``colormap`` with ``ticks``: (position in [0, 1], label)."""
    bar = np.zeros((height, width, 3), np.uint8)
    ramp = np.linspace(0, 255, width).astype(np.uint8)[None]
    bar[:10] = cv2.applyColorMap(np.repeat(ramp, 10, 0), colormap)
    for pos, label in ticks:
        x = int(round(np.clip(pos, 0, 1) * (width - 1)))
        cv2.line(bar, (x, 8), (x, 13), (255, 255, 255), 1)
        (tw, _), _ = cv2.getTextSize(label, _FONT, 0.4, 1)
        cv2.putText(bar, label, (int(np.clip(x - tw / 2, 0, width - tw)), height - 4), _FONT, 0.4, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return bar


def depth_ticks(max_invdepth: float, depths_m: Sequence[float] = (1, 2, 3, 5, 10)) -> list[tuple[float, str]]:
    """Colour-bar ticks of an inverse-depth map scaled to ``max_invdepth``, labelled in metres (``inf`` at 0)."""
    ticks = [(0.0, "inf")]
    ticks += [(1.0 / d / max_invdepth, f"{d:g} m") for d in depths_m if 1.0 / d < max_invdepth * 0.95]
    ticks.append((1.0, f"{1.0 / max_invdepth:.2g} m"))
    return ticks


def labelled(image: np.ndarray, title: str, bar: np.ndarray | None = None) -> np.ndarray:
    """``image`` with a title strip above and an optional colour bar below (all the same width)."""
    w = image.shape[1]
    strip = np.zeros((22, w, 3), np.uint8)
    _text(strip, title, (6, 16))
    parts = [strip, image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)]
    if bar is not None:
        parts.append(cv2.resize(bar, (w, bar.shape[0])) if bar.shape[1] != w else bar)
    return np.concatenate(parts, 0)


def _fit_width(image: np.ndarray, width: int, nearest: bool) -> np.ndarray:
    height = max(1, int(round(image.shape[0] * width / image.shape[1])))
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


def _to_bgr_u8(image: np.ndarray) -> np.ndarray:
    """A camera image (grey or RGB; uint8, uint16 or float in [0, 1]) -> BGR uint8."""
    img = np.asarray(image)
    if img.dtype == np.uint16:
        img = (img // 257).astype(np.uint8)
    elif img.dtype != np.uint8:
        img = np.clip(np.nan_to_num(img.astype(np.float32)) * 255, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    return cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2BGR)


def contact_sheet(
    fisheyes: Sequence[np.ndarray | None],
    panels: Sequence[tuple[str, np.ndarray, np.ndarray | None]],
    width: int = 1024,
    title: str = "",
    labels: Sequence[str] | None = None,
) -> np.ndarray:
    """One BGR picture: the fisheye images (grey or RGB, None = absent) in a row, each named by its
    ``labels`` entry (the rig's ``cam<cam_id>``; default ``cam1``, ``cam2``, ... by position), then
    each ERP panel (title, BGR map, colour bar or None) below.

    ERP maps are enlarged with nearest-neighbour sampling so that model pixels stay visible.
    """
    tile = width // max(1, len(fisheyes))
    row = []
    for v, img in enumerate(fisheyes):
        if img is None:
            h = tile * 24 // 25
            cell = np.zeros((h, tile, 3), np.uint8)
            _text(cell, "absent", (tile // 3, h // 2))
        else:
            img = _to_bgr_u8(img)
            cell = _fit_width(img, tile, nearest=False)
        _text(cell, labels[v] if labels is not None else f"cam{v + 1}", (6, 18))
        row.append(cell)
    height = max(c.shape[0] for c in row)
    row = [np.pad(c, ((0, height - c.shape[0]), (0, 0), (0, 0))) for c in row]
    fish = np.concatenate(row, 1)
    fish = np.pad(fish, ((0, 0), (0, width - fish.shape[1]), (0, 0)))
    parts = []
    if title:
        parts.append(labelled(np.zeros((0, width, 3), np.uint8), title))
    parts.append(fish)
    for name, image, bar in panels:
        parts.append(labelled(_fit_width(image, width, nearest=True), name, bar))
    return np.concatenate(parts, 0)

