"""Write rendered frames as an OmniMVS-format dataset folder (config, images, GT, splits)."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Callable, Iterable, Sequence

import yaml

from ...geometry import RigCalibration
from ..omnimvs import DEFAULT_IMG_FMT, gt_path, write_config, write_sample, write_splits
from .render import SynthRenderer

SPLITS_FILE = "splits.yaml"


def dataset_rig(renderer: SynthRenderer) -> RigCalibration:
    """The rig as written to config.yaml: rendered size, no invalid-mask files."""
    rig = renderer.rig
    cams = [dataclasses.replace(c, invalid_mask=None) for c in rig.cameras]
    return dataclasses.replace(rig, cameras=cams, dataset={})


def frame_complete(root: Path, index: int, num_views: int, gt_width: int, img_fmt: str = DEFAULT_IMG_FMT) -> bool:
    """All images and the GT (written last) of frame ``index`` exist."""
    files = [root / (img_fmt % (v + 1, index)) for v in range(num_views)] + [gt_path(root, index, gt_width)]
    return all(f.is_file() and f.stat().st_size > 0 for f in files)


def _merged_range(root: Path, start: int, end: int) -> tuple[int, int]:
    config = root / "config.yaml"
    if config.is_file():
        ds = (yaml.safe_load(config.read_text()) or {}).get("dataset") or {}
        if "start" in ds and "end" in ds:
            return min(start, int(ds["start"])), max(end, int(ds["end"]))
    return start, end


def _record_split(root: Path, name: str, indices: Sequence[int]) -> None:
    path = root / SPLITS_FILE
    table = yaml.safe_load(path.read_text()) if path.is_file() else {}
    table = dict(table or {})
    merged = sorted(set(int(i) for i in table.get(name, [])) | set(indices))
    table[name] = merged
    write_splits(root, table)


def generate(
    renderer: SynthRenderer,
    out: str | os.PathLike[str],
    seed: int,
    indices: Sequence[int],
    resume: bool = False,
    split_name: str | None = None,
    progress: Callable[[Iterable[int]], Iterable[int]] = lambda it: it,
) -> list[int]:
    """Render and write frames ``indices``; returns the indices rendered now (skipped ones excluded)."""
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    start, end = _merged_range(root, min(indices), max(indices))
    write_config(root, dataset_rig(renderer), start, end, generator="freeomnimvs_ros synth",
                 scene=renderer.cfg.scene, seed=int(seed))
    if split_name:
        _record_split(root, split_name, indices)
    done = []
    for index in progress(indices):
        if resume and frame_complete(root, index, renderer.rig.num_views, renderer.cfg.gt_width):
            continue
        frame = renderer.render(seed, index)
        write_sample(root, index, frame.images, frame.invdepth)
        done.append(index)
    return done
