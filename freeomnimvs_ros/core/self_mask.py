"""Self-occlusion masks from a recording: where a camera sees the robot itself.

While the robot drives and turns, the scene moves through every fisheye image, but the robot's own
body, a mount or another sensor stays where it is. A pixel whose grey level barely changes over
frames spread across a recording is therefore taken as "robot": its regions that reach the edge of
the field of view (a body enters a fisheye from its rim) become the camera's ``invalid_mask``.

Auto exposure changes the body's brightness with the scene's; the frames are first brought to one
gain, measured on the pixels that look still before it (the body's own brightness follows the
exposure, the scene's does not). What cannot be told apart from a still body is a scene part that
looks the same in every frame (a clear sky, a ceiling, a wall the robot drove along): the mask is a
proposal to check on its picture, not a calibration.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import cv2
import numpy as np

from .data.samples import to_gray_unit

__all__ = ["SelfMaskConfig", "SelfMaskError", "SelfMask", "estimate_self_mask", "mask_picture"]

MIN_FRAMES = 8
DARK_LEVEL = 0.02  # a mean grey level below this has no gain to measure (noise, outside the lens)
RIM_PX = 2  # at the working scale: how near the view's edge a region must come to count as entering from it


class SelfMaskError(ValueError):
    """The frames cannot give a mask (too few, sizes that differ, a scene that did not move)."""


@dataclass(frozen=True)
class SelfMaskConfig:
    """How still a pixel must stay to be taken for the robot, and how its regions are cleaned."""

    max_change: float = 0.03  # temporal std of the gain-matched grey level (0..1) below which a pixel is still
    scale: int = 4  # work at 1/scale of the image size: averages the sensor noise, and is fast
    min_area: float = 0.002  # a still region smaller than this share of the view is noise, dropped
    margin_px: int = 4  # grow the mask by this many image pixels: the body's outline blurs and moves a little
    border_only: bool = True  # keep only regions touching the rim of the view (False: lens dirt too)
    max_still_share: float = 0.5  # more of the view still than this: the scene did not move enough

    def __post_init__(self) -> None:
        if not 0.0 < self.max_change < 1.0:
            raise SelfMaskError(f"max_change must be in (0, 1) (a grey-level std), got {self.max_change}")
        if self.scale < 1:
            raise SelfMaskError(f"scale must be >= 1, got {self.scale}")
        if not 0.0 <= self.min_area < 1.0:
            raise SelfMaskError(f"min_area must be in [0, 1) (a share of the view), got {self.min_area}")
        if self.margin_px < 0:
            raise SelfMaskError(f"margin_px must be >= 0, got {self.margin_px}")
        if not 0.0 < self.max_still_share <= 1.0:
            raise SelfMaskError(f"max_still_share must be in (0, 1], got {self.max_still_share}")


@dataclass
class SelfMask:
    """One camera's proposed mask, with what it was made from."""

    invalid: np.ndarray  # bool (H, W), True = the robot (the rig YAML's invalid_mask pixels)
    change: np.ndarray  # float32 (H/scale, W/scale): temporal std of the gain-matched grey level
    mean_image: np.ndarray  # float32 (H, W) in [0, 1]: the frames' mean, for the picture
    in_view: np.ndarray  # bool (H, W): inside the camera's field of view
    regions: int  # connected regions kept
    frames: int

    @property
    def share(self) -> float:
        """Share of the field of view masked."""
        return float(self.invalid[self.in_view].mean()) if self.in_view.any() else 0.0


def _small(image: np.ndarray, scale: int) -> np.ndarray:
    h, w = image.shape
    return cv2.resize(image, (max(1, w // scale), max(1, h // scale)), interpolation=cv2.INTER_AREA)


def _gain_matched(stack_thw: np.ndarray, reference_hw: np.ndarray) -> np.ndarray:
    """Each frame divided by its exposure gain: the median ratio of its ``reference_hw`` pixels to
    their mean over time (no change where there is no reference pixel)."""
    if not reference_hw.any():
        return stack_thw
    still_t_n = stack_thw[:, reference_hw]  # (T, N)
    reference_n = np.maximum(still_t_n.mean(axis=0), 1e-3)
    gain_t = np.median(still_t_n / reference_n, axis=1)
    return stack_thw / np.maximum(gain_t, 1e-3)[:, None, None]


def _touches(region_hw: np.ndarray, rim_hw: np.ndarray) -> bool:
    return bool((region_hw & rim_hw).any())


def estimate_self_mask(frames: Iterable[np.ndarray], in_view: np.ndarray | None = None,
                       cfg: SelfMaskConfig = SelfMaskConfig()) -> SelfMask:
    """The still regions of ``frames`` (one camera's images, spread over a recording of the robot
    moving), as a bool mask at the images' size.

    ``in_view``: bool (H, W), the camera's field of view (None: the whole image); pixels outside it
    are never masked (they hold no scene anyway) and do not count in the shares. The frames are
    read one at a time: only their 1/scale copies are kept."""
    small_frames: list[np.ndarray] = []
    sum_hw: np.ndarray | None = None
    size: tuple[int, int] | None = None
    for index, frame in enumerate(frames):
        gray = to_gray_unit(frame)
        if size is None:
            size, sum_hw = gray.shape, np.zeros(gray.shape, dtype=np.float64)
        elif gray.shape != size:
            raise SelfMaskError(f"frame {index} is {gray.shape} (h, w), the first was {size}: "
                                "one camera's images at one size are needed")
        sum_hw += gray
        small_frames.append(_small(gray, cfg.scale))
    if len(small_frames) < MIN_FRAMES:
        raise SelfMaskError(f"{len(small_frames)} frames: at least {MIN_FRAMES} are needed, "
                            "spread over the robot's motion")
    in_view = np.ones(size, dtype=bool) if in_view is None else np.asarray(in_view, dtype=bool)
    if in_view.shape != size:
        raise SelfMaskError(f"in_view is {in_view.shape}, the frames are {size} (h, w)")
    if not in_view.any():
        raise SelfMaskError("in_view marks no pixel: the camera has no field of view")

    stack_thw = np.stack(small_frames)
    h, w = stack_thw.shape[1:]
    view_hw = cv2.resize(in_view.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
    # The exposure gain is first measured on the pixels that change least relative to their level
    # (a body's only change is the gain, so its relative change is the lowest), then again on the
    # pixels still once the frames are matched to that gain.
    mean_hw = stack_thw.mean(axis=0)
    relative_hw = stack_thw.std(axis=0) / np.maximum(mean_hw, 1e-3)
    lit_hw = view_hw & (mean_hw > DARK_LEVEL)
    reference_hw = lit_hw & (relative_hw <= np.percentile(relative_hw[lit_hw], 5)) if lit_hw.any() else lit_hw
    change_hw = _gain_matched(stack_thw, reference_hw).std(axis=0)
    still_hw = (change_hw < cfg.max_change) & view_hw
    if still_hw.any():
        change_hw = _gain_matched(stack_thw, still_hw).std(axis=0)
        still_hw = (change_hw < cfg.max_change) & view_hw
    change_hw = change_hw.astype(np.float32)
    still_share = float(still_hw[view_hw].mean())
    if still_share > cfg.max_still_share:
        raise SelfMaskError(
            f"{100 * still_share:.0f}% of the view stayed still over {len(frames)} frames (more than "
            f"{100 * cfg.max_still_share:.0f}%): the scene did not move enough; record while the robot "
            "drives and turns, and spread the frames over the whole recording")

    # speckle out, small gaps closed, then regions by size and by contact with the view's rim
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    still_u8 = cv2.morphologyEx(still_hw.astype(np.uint8), cv2.MORPH_OPEN, kernel)
    still_u8 = cv2.morphologyEx(still_u8, cv2.MORPH_CLOSE, kernel) & view_hw.astype(np.uint8)
    # the rim: a band two pixels wide inside the view's edge (the image's own border counts too)
    view_u8 = np.pad(view_hw.astype(np.uint8), RIM_PX)
    band = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * RIM_PX + 1, 2 * RIM_PX + 1))
    rim_hw = (view_u8 - cv2.erode(view_u8, band))[RIM_PX:-RIM_PX, RIM_PX:-RIM_PX] > 0
    count, labels = cv2.connectedComponents(still_u8, connectivity=8)
    min_pixels = cfg.min_area * view_hw.sum()
    kept_hw = np.zeros((h, w), dtype=bool)
    regions = 0
    for label in range(1, count):
        region_hw = labels == label
        if region_hw.sum() < min_pixels or (cfg.border_only and not _touches(region_hw, rim_hw)):
            continue
        kept_hw |= region_hw
        regions += 1

    # bilinear, then halfway: the outline falls between the coarse pixels, not on their block edges
    invalid = (cv2.resize(kept_hw.astype(np.float32), (size[1], size[0]), interpolation=cv2.INTER_LINEAR)
               >= 0.5).astype(np.uint8)
    if cfg.margin_px and regions:
        grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.margin_px + 1, 2 * cfg.margin_px + 1))
        invalid = cv2.dilate(invalid, grow)
    mean_image = (sum_hw / len(small_frames)).astype(np.float32)
    return SelfMask(invalid=(invalid > 0) & in_view, change=change_hw, mean_image=mean_image,
                    in_view=in_view, regions=regions, frames=len(small_frames))


def mask_picture(masks: Sequence[SelfMask], width: int = 1600) -> np.ndarray:
    """Each camera's mean image with its mask tinted red and outlined, side by side (BGR uint8)."""
    tile_w = max(1, width // len(masks))
    tiles = []
    for m in masks:
        h, w = m.mean_image.shape
        tile_h = max(1, round(tile_w * h / w))
        grey = cv2.resize((m.mean_image * 255).round().astype(np.uint8), (tile_w, tile_h), interpolation=cv2.INTER_AREA)
        tile = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
        invalid = cv2.resize(m.invalid.astype(np.uint8), (tile_w, tile_h), interpolation=cv2.INTER_NEAREST) > 0
        red = np.array([0, 0, 255], dtype=np.float32)
        tile[invalid] = (0.5 * tile[invalid] + 0.5 * red).astype(np.uint8)
        contours, _ = cv2.findContours(invalid.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(tile, contours, -1, (0, 0, 255), 1)
        tiles.append(tile)
    tile_h = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, tile_h - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
    return np.concatenate(tiles, axis=1)
