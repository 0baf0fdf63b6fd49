"""Self-occlusion masks from a recording: where a camera sees the robot itself.

While the robot drives and turns, the scene moves through every fisheye image, but the robot's own
body, a mount or another sensor stays where it is. A pixel whose grey level barely changes over
frames spread across a recording is therefore taken as "robot": its regions that reach the edge of
the field of view (a body enters a fisheye from its rim) become the camera's ``invalid_mask``.

Auto exposure changes the body's brightness with the scene's; the frames are first brought to one
gain, measured on lit, unclipped pixels that look still (the body's own brightness follows the
exposure, the scene's does not). What cannot be told apart from a still body is a scene part that
looks the same in every frame (a clear sky, a ceiling, a wall the robot drove along, a dark corner):
the mask is a proposal to check on its picture, not a calibration.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import cv2
import numpy as np

from .config import SELF_MASK_MIN_FRAMES, SelfMaskConfig

__all__ = ["SelfMask", "SelfMaskError", "StillPixels", "estimate_self_mask", "mask_picture"]

DARK_LEVEL = 0.02  # grey levels (0..1) below this carry no gain to measure (noise, outside the lens)
CLIP_LEVEL = 0.98  # ... and above this, clipped (an over-exposed sky keeps its level whatever the gain)
REPEAT_TOLERANCE = 0.1  # a pixel changed from the last kept frame by more than this x (its level + the mean level)
REPEAT_SHARE = 0.05  # ... in fewer than this share of the view: the frame repeats it (the robot stood still)
RIM_PX = 2  # at the working scale: how near the view's edge a region must come to count as entering from it


class SelfMaskError(ValueError):
    """The frames cannot give a mask (too few, sizes that differ, a scene that did not move)."""


@dataclass
class SelfMask:
    """One camera's proposed mask, with what it was made from."""

    invalid: np.ndarray  # bool (H, W), True = the robot (the rig YAML's invalid_mask pixels)
    change: np.ndarray  # float32 (H/scale, W/scale): temporal std of the gain-matched grey level
    mean_image: np.ndarray  # float32 (H, W) in [0, 1]: the frames' mean, for the picture
    in_view: np.ndarray  # bool (H, W): inside the camera's field of view
    regions: int  # connected regions kept
    frames: int  # used
    repeats: int = 0  # left out: the scene had not changed since the last frame kept (the robot stood still)

    @property
    def share(self) -> float:
        """Share of the field of view masked."""
        return float(self.invalid[self.in_view].mean()) if self.in_view.any() else 0.0


def _gain_matched(stack_thw: np.ndarray, reference_hw: np.ndarray) -> np.ndarray:
    """Each frame divided by its exposure gain: the median ratio of its ``reference_hw`` pixels to
    their mean over time (no change where there is no reference pixel)."""
    if not reference_hw.any():
        return stack_thw
    still_t_n = stack_thw[:, reference_hw]  # (T, N)
    reference_n = np.maximum(still_t_n.mean(axis=0), 1e-3)
    gain_t = np.median(still_t_n / reference_n, axis=1)
    return stack_thw / np.maximum(gain_t, 1e-3)[:, None, None]


def _changed_share(before_hw: np.ndarray, after_hw: np.ndarray, view_hw: np.ndarray) -> float:
    """Share of the view's unclipped pixels that changed from one working-size frame to the next,
    the exposure gain between them matched first (a parked robot's auto exposure still drifts).

    A pixel has changed when it moved by more than ``REPEAT_TOLERANCE`` x (its level + the frame's
    mean level): relative, so dark images and 12-bit data without its white level compare as
    bright ones do, and with the mean level added, so the noise of a dark pixel is not a change."""
    a, b = before_hw[view_hw], after_hw[view_hw]
    unclipped = (a < CLIP_LEVEL) & (b < CLIP_LEVEL)  # a clipped sky keeps its level whatever the gain
    a, b = a[unclipped], b[unclipped]
    if not a.size:
        return 1.0  # nothing to compare: keep the frame
    lit = (a > 1e-4) & (b > 1e-4)
    gain = float(np.median(b[lit] / a[lit])) if lit.any() else 1.0
    tolerance = REPEAT_TOLERANCE * (gain * a + gain * float(a.mean()))
    return float((np.abs(b - gain * a) > tolerance).mean())


class StillPixels:
    """One camera's frames, added one at a time (only a 1/scale copy and a running sum are kept),
    then :meth:`estimate` gives its mask.

    ``in_view``: bool (H, W), the camera's field of view (None: the whole image); pixels outside it
    are never masked (they hold no scene anyway), do not count in the shares, and are left out of
    the 1/scale copies (a working pixel on the rim averages the pixels inside the view only: with
    the black outside mixed in, its change would look smaller than the scene's)."""

    def __init__(self, cfg: SelfMaskConfig = SelfMaskConfig(), in_view: np.ndarray | None = None,
                 min_frames: int = SELF_MASK_MIN_FRAMES) -> None:
        self.cfg = cfg
        self.min_frames = min_frames  # lower only to look at a folder of a few frames (a rough estimate)
        self.in_view = None if in_view is None else np.asarray(in_view, dtype=bool)
        self._small: list[np.ndarray] = []  # float32 (H/scale, W/scale) per frame
        self._sum_hw: np.ndarray | None = None
        self._view_share_hw: np.ndarray | None = None  # per working pixel, the share of it inside the view
        self.size: tuple[int, int] | None = None  # (H, W) of the first frame
        self.repeats = 0  # frames left out: the same scene as the last frame kept

    @property
    def frames(self) -> int:
        return len(self._small)

    def _shrink(self, image: np.ndarray) -> np.ndarray:
        h, w = image.shape
        return cv2.resize(image, (max(1, w // self.cfg.scale), max(1, h // self.cfg.scale)),
                          interpolation=cv2.INTER_AREA)

    def add(self, frame: np.ndarray) -> None:
        """A grey or colour image (uint8, uint16 or float in [0, 1]) of this camera."""
        from .data.samples import to_gray_unit  # the data package imports torch: only when used

        gray = to_gray_unit(frame)
        if self.size is None:
            if self.in_view is None:
                self.in_view = np.ones(gray.shape, dtype=bool)
            if self.in_view.shape != gray.shape:
                raise SelfMaskError(f"in_view is {self.in_view.shape}, the frames are {gray.shape} (h, w)")
            if not self.in_view.any():
                raise SelfMaskError("in_view marks no pixel: the camera has no field of view")
            self.size, self._sum_hw = gray.shape, np.zeros(gray.shape, dtype=np.float64)
            self._view_share_hw = self._shrink(self.in_view.astype(np.float32))
        elif gray.shape != self.size:
            raise SelfMaskError(f"frame {self.frames + self.repeats} is {gray.shape} (h, w), the first was "
                                f"{self.size}: one camera's images at one size are needed")
        small = self._shrink(np.where(self.in_view, gray, 0.0).astype(np.float32))
        small /= np.maximum(self._view_share_hw, 1e-6)
        # While the robot stands still every pixel looks still: such frames would pass the scene
        # for the robot, so a frame that repeats the last one kept is left out.
        if self._small and _changed_share(self._small[-1], small, self._view_share_hw >= 0.5) < REPEAT_SHARE:
            self.repeats += 1
            return
        self._sum_hw += gray
        self._small.append(small)

    def estimate(self) -> SelfMask:
        """The still regions, as a bool mask at the frames' size."""
        cfg = self.cfg
        if self.frames < self.min_frames:
            stood = f" ({self.repeats} more left out: the same scene as the last frame kept, the robot stood " \
                    "still)" if self.repeats else ""
            raise SelfMaskError(f"{self.frames} frames{stood}: at least {self.min_frames} are needed, "
                                "spread over the robot's motion")
        size, in_view = self.size, self.in_view

        stack_thw = np.stack(self._small)
        h, w = stack_thw.shape[1:]
        view_hw = self._view_share_hw >= 0.5  # working pixels mostly inside the view
        # Only lit, unclipped pixels measure the gain: black ones (a lens circle smaller than its
        # calibration) and clipped ones (an over-exposed sky) stay put whatever the exposure.
        mean_hw = stack_thw.mean(axis=0)
        gauge_hw = view_hw & (mean_hw > DARK_LEVEL) & (stack_thw.max(axis=0) < CLIP_LEVEL)
        # The gain is first measured on the pixels that change least relative to their level (a
        # body's only change is the gain), then again on those still once matched to that gain.
        relative_hw = stack_thw.std(axis=0) / np.maximum(mean_hw, 1e-3)
        reference_hw = gauge_hw & (relative_hw <= np.percentile(relative_hw[gauge_hw], 5)) if gauge_hw.any() \
            else gauge_hw
        change_hw = _gain_matched(stack_thw, reference_hw).std(axis=0)
        for _ in range(2):  # twice: the second gain comes from many more pixels than the first
            reference_hw = (change_hw < cfg.max_change) & gauge_hw
            if reference_hw.any():
                change_hw = _gain_matched(stack_thw, reference_hw).std(axis=0)
        still_hw = (change_hw < cfg.max_change) & view_hw
        change_hw = change_hw.astype(np.float32)
        still_share = float(still_hw[view_hw].mean())
        if still_share > cfg.max_still_share:
            raise SelfMaskError(
                f"{100 * still_share:.0f}% of the view stayed still over {self.frames} frames (more than "
                f"{100 * cfg.max_still_share:.0f}%): the scene did not move enough; record while the robot "
                "drives and turns, and spread the frames over the whole recording")

        # small gaps closed, then regions kept by size (speckle is small) and by contact with the
        # view's rim; no opening, which would erase a mast one or two working pixels wide
        kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))
        still_u8 = cv2.morphologyEx(still_hw.astype(np.uint8), cv2.MORPH_CLOSE, kernel) & view_hw.astype(np.uint8)
        # the rim: a band RIM_PX wide inside the view's edge (the image's own border counts too)
        view_u8 = np.pad(view_hw.astype(np.uint8), RIM_PX)
        band = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * RIM_PX + 1, 2 * RIM_PX + 1))
        rim_hw = (view_u8 - cv2.erode(view_u8, band))[RIM_PX:-RIM_PX, RIM_PX:-RIM_PX] > 0
        count, labels = cv2.connectedComponents(still_u8, connectivity=8)
        min_pixels = cfg.min_area * view_hw.sum()
        kept_hw = np.zeros((h, w), dtype=bool)
        regions = 0
        for label in range(1, count):
            region_hw = labels == label
            if region_hw.sum() < min_pixels or (cfg.border_only and not (region_hw & rim_hw).any()):
                continue
            kept_hw |= region_hw
            regions += 1

        # bilinear, then halfway: the outline falls between the coarse pixels, not on their block edges
        invalid = (cv2.resize(kept_hw.astype(np.float32), (size[1], size[0]), interpolation=cv2.INTER_LINEAR)
                   >= 0.5).astype(np.uint8)
        if cfg.margin_px and regions:
            grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cfg.margin_px + 1, 2 * cfg.margin_px + 1))
            invalid = cv2.dilate(invalid, grow)
        mean_image = (self._sum_hw / self.frames).astype(np.float32)
        return SelfMask(invalid=(invalid > 0) & in_view, change=change_hw, mean_image=mean_image,
                        in_view=in_view, regions=regions, frames=self.frames, repeats=self.repeats)


def estimate_self_mask(frames: Iterable[np.ndarray], in_view: np.ndarray | None = None,
                       cfg: SelfMaskConfig = SelfMaskConfig(), min_frames: int = SELF_MASK_MIN_FRAMES) -> SelfMask:
    """The still regions of ``frames`` (one camera's images, spread over a recording of the robot
    moving) inside ``in_view``: :class:`StillPixels` fed every frame, then estimated."""
    still = StillPixels(cfg, in_view, min_frames)
    for frame in frames:
        still.add(frame)
    return still.estimate()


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
