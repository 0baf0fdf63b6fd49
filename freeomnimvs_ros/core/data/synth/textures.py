"""Texture bank: procedural and photographic textures with mip pyramids and trilinear lookup.

All textures are square, ``S x S`` texels (S a power of two), values in [0, 1],
stored per mip level as ``(T, S_l, S_l, C)`` float32 (C = 1 grey or 3 RGB).
Lookups mirror-repeat, so any texture (also a non-periodic photograph) tiles
without a jump at the borders.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

# scikit-image samples shipped inside the wheel (no download at run time).
PHOTO_NAMES: tuple[str, ...] = (
    "brick", "grass", "gravel", "camera", "astronaut", "coffee", "chelsea", "rocket",
    "coins", "moon", "page", "text", "hubble_deep_field", "retina", "immunohistochemistry",
    "cell", "clock", "horse",
)


@dataclass
class TextureBank:
    """Mip pyramids of ``T`` textures; ``levels[l]`` is (T, S >> l, S >> l, C) float32."""

    levels: list[np.ndarray]

    @property
    def count(self) -> int:
        return self.levels[0].shape[0]

    @property
    def size(self) -> int:
        return self.levels[0].shape[1]

    @property
    def channels(self) -> int:
        return self.levels[0].shape[3]

    @classmethod
    def from_images(cls, images: np.ndarray) -> "TextureBank":
        """``images``: (T, S, S, C) float32 in [0, 1], S a power of two."""
        levels = [np.ascontiguousarray(images, dtype=np.float32)]
        while levels[-1].shape[1] > 1:
            a = levels[-1]
            t, s, _, c = a.shape
            levels.append(a.reshape(t, s // 2, 2, s // 2, 2, c).mean(axis=(2, 4), dtype=np.float32))
        return cls(levels)

    def sample(self, tex: np.ndarray, u: np.ndarray, v: np.ndarray, lod: np.ndarray) -> np.ndarray:
        """Trilinear lookup. tex (N,) int, u/v (N,) in tiles, lod (N,) in log2 texels -> (N, C)."""
        n = tex.shape[0]
        out = np.empty((n, self.channels), np.float32)
        if n == 0:
            return out
        top = len(self.levels) - 1
        lod = np.clip(lod, 0.0, top).astype(np.float32)
        base = np.minimum(lod.astype(np.int32), top)
        frac = (lod - base)[:, None]
        for level in np.unique(base):
            sel = np.flatnonzero(base == level)
            a = _bilinear(self.levels[level], tex[sel], u[sel], v[sel])
            if level < top:
                f = frac[sel]
                b = _bilinear(self.levels[level + 1], tex[sel], u[sel], v[sel])
                a = a * (1 - f) + b * f
            out[sel] = a
        return out


def _mirror(i: np.ndarray, s: int) -> np.ndarray:
    m = np.mod(i, 2 * s)
    return np.where(m >= s, 2 * s - 1 - m, m)


def _bilinear(level: np.ndarray, tex: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """level (T, s, s, C); u, v in tiles (one tile = s texels) -> (N, C)."""
    s = level.shape[1]
    x = u * s - 0.5
    y = v * s - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0).astype(np.float32)[:, None]
    fy = (y - y0).astype(np.float32)[:, None]
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    xa, xb = _mirror(x0, s), _mirror(x0 + 1, s)
    ya, yb = _mirror(y0, s), _mirror(y0 + 1, s)
    top = level[tex, ya, xa] * (1 - fx) + level[tex, ya, xb] * fx
    bot = level[tex, yb, xa] * (1 - fx) + level[tex, yb, xb] * fx
    return top * (1 - fy) + bot * fy


# ------------------------------------------------------------ photographs


@functools.lru_cache(maxsize=4)
def photo_textures(size: int, rgb: bool) -> np.ndarray:
    """The bundled scikit-image photographs, square-cropped and resized: (P, size, size, C) float32."""
    import skimage.data

    out = []
    for name in PHOTO_NAMES:
        img = np.asarray(getattr(skimage.data, name)())
        if img.dtype == bool:
            img = img.astype(np.uint8) * 255
        img = img.astype(np.float32)
        if img.max() > 1.5:
            img /= 255.0
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=-1)
        img = img[..., :3]
        h, w = img.shape[:2]
        m = min(h, w)
        img = img[(h - m) // 2 : (h - m) // 2 + m, (w - m) // 2 : (w - m) // 2 + m]
        img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
        if not rgb:
            img = (img @ np.array([0.299, 0.587, 0.114], np.float32))[..., None]
        out.append(_normalise(img))
    return np.stack(out).astype(np.float32)


# ------------------------------------------------------------ procedural


def _normalise(img: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(img, [1, 99])
    return np.clip((img - lo) / max(hi - lo, 1e-6), 0.0, 1.0).astype(np.float32)


def spectral_noise(rng: np.random.Generator, size: int, beta: float) -> np.ndarray:
    """Periodic 1/f^beta noise (size, size) in [0, 1]: structure at every scale."""
    f = np.fft.fftfreq(size)
    fr = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)
    fr[0, 0] = 1.0
    amp = fr ** (-beta / 2)  # power spectrum ~ 1 / f^beta
    amp[0, 0] = 0.0
    phase = rng.uniform(0, 2 * np.pi, (size, size))
    spec = amp * np.exp(1j * phase) * rng.standard_normal((size, size))
    return _normalise(np.fft.ifft2(spec).real)


def _wave_coords(rng: np.random.Generator, size: int, max_freq: int) -> np.ndarray:
    """Phase of a periodic plane wave with integer frequencies: (size, size) in cycles."""
    kx, ky = 0, 0
    while kx == 0 and ky == 0:
        kx, ky = (int(k) for k in rng.integers(-max_freq, max_freq + 1, 2))
    ys, xs = np.mgrid[0:size, 0:size] / size
    return kx * xs + ky * ys


def stripes(rng: np.random.Generator, size: int) -> np.ndarray:
    phase = _wave_coords(rng, size, 24)
    if rng.random() < 0.5:
        img = 0.5 + 0.5 * np.sin(2 * np.pi * phase)
    else:
        duty = rng.uniform(0.2, 0.8)
        img = (np.mod(phase, 1.0) < duty).astype(np.float64)
    return _mix_noise(rng, img, size)


def checkers(rng: np.random.Generator, size: int) -> np.ndarray:
    n = int(rng.choice([2, 4, 8, 16, 32]))
    ys, xs = np.mgrid[0:size, 0:size] * n // size
    img = ((xs + ys) % 2).astype(np.float64)
    if rng.random() < 0.5:  # tiles of random grey levels instead of two colours
        img = rng.random((n, n))[ys, xs]
    return _mix_noise(rng, img, size)


def blobs(rng: np.random.Generator, size: int) -> np.ndarray:
    """Thresholded noise: patches of paint with sharp edges."""
    noise = spectral_noise(rng, size, rng.uniform(2.0, 3.5))
    img = (noise > rng.uniform(0.35, 0.65)).astype(np.float64)
    return _mix_noise(rng, img, size)


def low_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Almost uniform: faint smooth variation plus a trace of fine grain."""
    base = rng.uniform(0.3, 0.7)
    smooth = spectral_noise(rng, size, 3.5) - 0.5
    fine = spectral_noise(rng, size, 0.5) - 0.5
    return np.clip(base + 0.08 * smooth + 0.02 * fine, 0, 1)


def _mix_noise(rng: np.random.Generator, img: np.ndarray, size: int) -> np.ndarray:
    w = rng.uniform(0.05, 0.35)
    return (1 - w) * img + w * spectral_noise(rng, size, rng.uniform(1.0, 2.0))


PROCEDURAL = (
    lambda rng, s: spectral_noise(rng, s, rng.uniform(1.0, 2.5)),
    stripes,
    checkers,
    blobs,
    low_texture,
)


def procedural_textures(rng: np.random.Generator, count: int, size: int, rgb: bool) -> np.ndarray:
    """``count`` random procedural textures (count, size, size, C) float32; the kinds cycle."""
    out = []
    for i in range(count):
        grey = PROCEDURAL[i % len(PROCEDURAL)](rng, size).astype(np.float32)
        if rgb:  # a random two-colour ramp keeps every structure visible in all channels
            c0, c1 = rng.uniform(0.0, 1.0, (2, 3)).astype(np.float32)
            img = c0 + grey[..., None] * (c1 - c0)
        else:
            img = grey[..., None]
        out.append(img)
    return np.stack(out).astype(np.float32)


def make_bank(rng: np.random.Generator, num_procedural: int, size: int, rgb: bool, photos: bool = True) -> TextureBank:
    """Per-frame bank: fresh procedural textures (ids first), then the photographs."""
    parts = [procedural_textures(rng, num_procedural, size, rgb)]
    if photos:
        parts.append(photo_textures(size, rgb))
    return TextureBank.from_images(np.concatenate(parts))
