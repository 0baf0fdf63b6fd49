"""Render one synthetic frame: V fisheye images through the rig calibration + ERP ground truth.

Frame ``index`` of seed ``seed`` draws everything from
``numpy.random.SeedSequence([seed, index])``, so frames are independent of
each other (parallel generation, resuming) and reproducible bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ...config import ErpConfig, SynthConfig
from ...geometry import RigCalibration, erp_rays
from .primitives import Scene
from .raycast import cast
from .scene import free_radius, random_scene
from .shading import shade
from .textures import PHOTO_NAMES, TextureBank, make_bank


@dataclass
class CameraRays:
    """Precomputed rays of one camera: only the pixels (x supersamples) inside its field of view."""

    origin: np.ndarray  # (3,) camera centre, rig frame
    dirs: np.ndarray  # (M, 3) float32 unit rays, rig frame
    pixel: np.ndarray  # (M,) flat pixel index of each ray
    angle: np.ndarray  # (M,) float32 angular footprint of one sample (radians)
    off_axis: np.ndarray  # (H*W,) float32 angle from the optical axis / half FOV (vignetting)
    valid: np.ndarray  # (H, W) bool pixel inside the field of view
    samples: int  # rays per valid pixel


@dataclass
class Frame:
    images: list[np.ndarray]  # V x (H, W) or (H, W, 3) uint8
    invdepth: np.ndarray  # (gt_h, gt_w) float32 inverse depth from the rig centre, 0 = sky
    scene: Scene


def camera_rays(rig_cam, supersample: int) -> CameraRays:
    """Rays of every valid pixel; ``supersample`` x ``supersample`` jitter-free subsamples each."""
    cam = rig_cam.camera
    h, w = cam.height, cam.width
    grid = cam.pixel_grid()  # (H, W, 2)
    _, valid = cam.unproject(grid)
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    sub = np.stack(np.meshgrid(offs, offs, indexing="xy"), -1).reshape(-1, 2)  # (s*s, 2) as (x, y)
    flat = np.flatnonzero(valid.ravel())
    pts = grid.reshape(-1, 2)[flat][:, None, :] + sub[None]  # (M', s*s, 2)
    rays_cam, _ = cam.unproject(pts)
    right, _ = cam.unproject(pts + np.array([1.0 / supersample, 0.0]))
    down, _ = cam.unproject(pts + np.array([0.0, 1.0 / supersample]))
    ang = 0.5 * (np.arccos(np.clip((rays_cam * right).sum(-1), -1, 1))
                 + np.arccos(np.clip((rays_cam * down).sum(-1), -1, 1)))
    centre_rays, _ = cam.unproject(grid.reshape(-1, 2))
    off_axis = np.arccos(np.clip(centre_rays[:, 2], -1, 1)) / cam.half_fov_rad
    dirs = rays_cam.reshape(-1, 3) @ rig_cam.rotation.T
    return CameraRays(
        origin=np.asarray(rig_cam.translation, np.float64),
        dirs=dirs.astype(np.float32),
        pixel=np.repeat(flat, supersample * supersample),
        angle=ang.reshape(-1).astype(np.float32),
        off_axis=off_axis.astype(np.float32),
        valid=valid,
        samples=supersample * supersample,
    )


class SynthRenderer:
    """Renders frames of random scenes for one rig (calibration scaled to the configured size)."""

    def __init__(self, rig: RigCalibration, cfg: SynthConfig) -> None:
        cam0 = rig.cameras[0].camera
        if (cam0.height, cam0.width) != (cfg.image_height, cfg.image_width):
            rig = rig.scaled(cfg.image_height, cfg.image_width)
        self.rig = rig
        self.cfg = cfg
        self.cams = [camera_rays(c, cfg.supersample) for c in rig.cameras]
        gt = ErpConfig(cfg.gt_height, cfg.gt_width, 90.0)
        self.gt_dirs = erp_rays(gt).reshape(-1, 3).astype(np.float32)
        self.gt_angle = np.full(len(self.gt_dirs), 2 * np.pi / cfg.gt_width, np.float32)
        centres = np.stack([c.translation for c in rig.cameras])
        self.free = free_radius(rig.min_depth, centres, cfg.depth_margin)
        self.num_textures = cfg.num_procedural + len(PHOTO_NAMES)

    def scene(self, rng: np.random.Generator) -> tuple[Scene, TextureBank]:
        scene = random_scene(rng, self.cfg, self.free, self.num_textures)
        bank = make_bank(rng, self.cfg.num_procedural, self.cfg.texture_size, self.cfg.rgb)
        return scene, bank

    def render(self, seed: int, index: int) -> Frame:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))
        scene, bank = self.scene(rng)
        return self.render_scene(scene, bank, rng)

    def render_scene(self, scene: Scene, bank: TextureBank, rng: np.random.Generator) -> Frame:
        """Images of ``scene`` in every camera plus the ERP ground truth."""
        cfg = self.cfg
        images = []
        for cam in self.cams:
            gain = 1.0 + rng.uniform(-cfg.exposure_jitter, cfg.exposure_jitter)
            vignette = rng.uniform(0.0, cfg.vignetting)
            hits = cast(scene, cam.origin, cam.dirs)
            radiance = shade(scene, bank, cam.dirs, hits, cam.angle)
            images.append(self._develop(cam, radiance, gain, vignette, rng))
        hits = cast(scene, np.zeros(3), self.gt_dirs)
        with np.errstate(divide="ignore"):
            inv = np.where(np.isfinite(hits.t), 1.0 / hits.t, 0.0).astype(np.float32)
        return Frame(images, inv.reshape(cfg.gt_height, cfg.gt_width), scene)

    def _develop(
        self, cam: CameraRays, radiance: np.ndarray, gain: float, vignette: float, rng: np.random.Generator
    ) -> np.ndarray:
        """Linear radiance per ray -> uint8 image: box-filter supersamples, exposure, vignetting,
        gamma, optical blur, sensor noise."""
        cfg = self.cfg
        h, w = cam.valid.shape
        c = radiance.shape[1]
        img = np.zeros((h * w, c), np.float32)
        per_pixel = radiance.reshape(-1, cam.samples, c).mean(1)
        img[cam.pixel[:: cam.samples]] = per_pixel
        img *= (gain * (1.0 - vignette * np.clip(cam.off_axis, 0, 1) ** 2))[:, None]
        img = np.power(np.clip(img, 0.0, 1.0), 1.0 / cfg.gamma) * 255.0
        img = img.reshape(h, w, c)
        if cfg.blur_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), cfg.blur_sigma).reshape(h, w, c)
        if cfg.noise_std > 0:
            img = img + rng.normal(0.0, cfg.noise_std, img.shape).astype(np.float32)
        img = np.where(cam.valid[..., None], img, 0.0)
        out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        return out[..., 0] if c == 1 else out
