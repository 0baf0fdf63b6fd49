"""Spherical-sweep lookup table: where every (hypothesis, ERP pixel) lands in every camera.

Built once per calibration and configuration and cached on disk, keyed by a hash
of both, so a node or a training run never rebuilds it per frame.
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import ErpConfig
from .erp import InvDepthHypotheses, erp_rays
from .rig import RigCalibration

_LOG = logging.getLogger(__name__)
SWEEP_FORMAT_VERSION = 1  # bump when the table's meaning changes


@dataclass
class SweepGrid:
    """Sampling coordinates of the sweep volume.

    ``grid``: float32 (V, D, h, w, 2), (x, y) normalised for ``grid_sample(align_corners=False)``.
    ``valid``: bool (V, D, h, w), the point is inside camera v's field of view and image, and
    not on its ``invalid_mask``.
    """

    grid: np.ndarray
    valid: np.ndarray
    erp: ErpConfig
    hypotheses: InvDepthHypotheses
    key: str

    @property
    def num_views(self) -> int:
        return self.grid.shape[0]


def sweep_key(rig: RigCalibration, erp: ErpConfig, num_invdepth: int) -> str:
    text = f"v{SWEEP_FORMAT_VERSION}|{rig.fingerprint()}|{erp.height}x{erp.width}@{erp.phi_max_deg}|{num_invdepth}"
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def build_sweep_grid(rig: RigCalibration, erp: ErpConfig, num_invdepth: int) -> SweepGrid:
    """Project ``invdepth_d * ray`` points of every ERP pixel into every camera."""
    hyps = InvDepthHypotheses(num_invdepth, rig.min_depth)
    rays_hw3 = erp_rays(erp)  # (h, w, 3)
    invdepth_d = hyps.invdepths()  # (D,)
    grids, valids = [], []
    for cam in rig.cameras:
        # point / depth = ray - invdepth * t in the rig frame keeps the direction and stays finite at
        # inverse depth 0 (a point at infinity projects along the ray, independent of the baseline)
        scaled_pts = rays_hw3[None] - invdepth_d[:, None, None, None] * cam.translation  # (D, h, w, 3)
        pts_cam = scaled_pts @ cam.rotation  # R^T applied to row vectors
        px, valid = cam.camera.project(pts_cam)
        valid = valid & ~cam.invalid_at(px)  # the rig's own body, a mount: no scene to match there
        norm_x = (px[..., 0] + 0.5) / cam.camera.width * 2 - 1
        norm_y = (px[..., 1] + 0.5) / cam.camera.height * 2 - 1
        grids.append(np.stack([norm_x, norm_y], -1).astype(np.float32))
        valids.append(valid)
    return SweepGrid(
        grid=np.stack(grids), valid=np.stack(valids), erp=erp, hypotheses=hyps,
        key=sweep_key(rig, erp, num_invdepth),
    )


# Tables kept in the cache, the most recently used: each is several MB (8 MB at the packaged
# preset), and a CameraInfo that drifts would otherwise write a new one at every change, for good.
SWEEP_CACHE_MAX_FILES = 32
STALE_TMP_S = 3600.0  # a table being written for longer than this was left by a writer that died


def _check_cached(sweep: SweepGrid, num_views: int, num_invdepth: int) -> None:
    """ValueError unless a table read from the cache has the layout this rig, ERP and hypothesis
    count give (a foreign or hand-edited file that kept our key names)."""
    expected = (num_views, num_invdepth, sweep.erp.height, sweep.erp.width)
    if (sweep.grid.dtype != np.float32 or sweep.grid.shape != (*expected, 2) or sweep.valid.dtype != np.bool_
            or sweep.valid.shape != expected):
        raise ValueError(f"grid {sweep.grid.dtype} {sweep.grid.shape} and valid {sweep.valid.dtype} "
                         f"{sweep.valid.shape}, not float32 {(*expected, 2)} and bool {expected}")


def default_cache_dir() -> Path:
    env = os.environ.get("FREEOMNIMVS_CACHE")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "freeomnimvs_ros" / "sweep"


def load_or_build_sweep_grid(
    rig: RigCalibration, erp: ErpConfig, num_invdepth: int, cache_dir: str | os.PathLike[str] | None = None
) -> SweepGrid:
    """The sweep table from the on-disk cache, or built and stored there on a miss."""
    key = sweep_key(rig, erp, num_invdepth)
    directory = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = directory / f"sweep_{key}.npz"
    hyps = InvDepthHypotheses(num_invdepth, rig.min_depth)
    if path.is_file():
        try:
            with np.load(path) as data:  # a .npy file gives an array: no context manager (TypeError)
                sweep = SweepGrid(data["grid"], data["valid"], erp, hyps, key)
            _check_cached(sweep, len(rig.cameras), num_invdepth)
            _touch(path)  # used now: the last to be pruned
            return sweep
        except FileNotFoundError:  # pruned by another process meanwhile: a plain miss
            pass
        # a truncated (BadZipFile), empty (EOFError), bare .npy (TypeError; AttributeError before
        # Python 3.11), foreign or wrong-shaped file: rebuild it
        except (OSError, KeyError, ValueError, EOFError, TypeError, AttributeError, zipfile.BadZipFile) as exc:
            _LOG.warning("ignoring unreadable sweep cache %s (%s)", path, exc)
    sweep = build_sweep_grid(rig, erp, num_invdepth)
    tmp: Path | None = None
    try:
        directory.mkdir(parents=True, exist_ok=True)
        # a name of its own per writer (not per process id: two threads, or two containers sharing
        # the cache, build the same table at once), matched by prune_sweep_cache's ".tmp." rule
        fd, name = tempfile.mkstemp(dir=directory, prefix=f"sweep_{key}.", suffix=".tmp.npz")
        tmp = Path(name)
        with os.fdopen(fd, "wb") as f:
            np.savez(f, grid=sweep.grid, valid=sweep.valid)
        os.replace(tmp, path)  # atomic: concurrent readers never see a partial file
    except OSError as exc:  # a read-only home or a full disk must not stop the node
        _LOG.warning("cannot write sweep cache %s (%s); continuing without it", path, exc)
        if tmp is not None:
            tmp.unlink(missing_ok=True)  # a partial table would hold the last of a full disk
    else:
        prune_sweep_cache(directory, SWEEP_CACHE_MAX_FILES)
    return sweep


def _touch(path: Path) -> None:
    try:
        os.utime(path)
    except OSError:  # a read-only cache still serves
        pass


def prune_sweep_cache(directory: str | os.PathLike[str], keep: int) -> list[Path]:
    """Delete all but the ``keep`` most recently used (modified) sweep tables in ``directory``;
    returns those deleted. Files it cannot delete are left (another user's, a read-only disk)."""
    tables, stale = [], []
    now = time.time()
    for path in Path(directory).glob("sweep_*.npz"):
        try:
            mtime = path.stat().st_mtime
        except OSError:  # deleted meanwhile by another process
            continue
        if ".tmp." not in path.name:
            tables.append((mtime, path))
        elif now - mtime > STALE_TMP_S:  # else another process's table, being written
            stale.append((mtime, path))
    tables.sort(reverse=True)
    deleted = []
    for _, path in tables[keep:] + stale:
        try:
            path.unlink()
            deleted.append(path)
        except OSError:
            continue
    return deleted
