"""``omni_demo``: the package's main job on its embedded default rig.

For now it builds (or loads from the cache) the spherical-sweep lookup table
for the packaged Sunny rig and prints a summary of it.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Sequence


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="omni_demo",
        description="Build the sweep lookup table of the packaged Sunny rig and print a summary.",
    )
    parser.add_argument(
        "--preset",
        default="cpu",
        choices=["cpu", "paper"],
        help="model preset whose sweep resolution is used (default: cpu)",
    )
    parser.add_argument(
        "--rig", default=None, help="rig YAML to use instead of the packaged Sunny rig"
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    # Imported after argument parsing so that --help needs neither numpy,
    # torch nor the geometry modules.
    import numpy as np

    from freeomnimvs_ros.core.config import model_preset
    from freeomnimvs_ros.core.geometry.rig import default_rig_path, load_rig
    from freeomnimvs_ros.core.geometry.sweep import load_or_build_sweep_grid

    model = model_preset(args.preset)
    rig_path = args.rig or default_rig_path()
    rig = load_rig(rig_path)
    erp = model.sweep_erp
    num_invdepth = model.sweep_num_invdepth

    start = time.perf_counter()
    sweep = load_or_build_sweep_grid(rig, erp, num_invdepth)
    seconds = time.perf_counter() - start

    grid, valid = np.asarray(sweep.grid), np.asarray(sweep.valid)
    views = valid.shape[0]
    print(f"rig: {rig_path}")
    print(f"cameras: {views}")
    print(
        f"sweep ERP: {erp.height}x{erp.width} (phi_max {erp.phi_max_deg:g} deg), "
        f"{num_invdepth} inverse-depth hypotheses"
    )
    print(f"grid: {tuple(grid.shape)} {grid.dtype}, valid: {tuple(valid.shape)}")
    for view in range(views):
        print(f"  camera {view}: {float(valid[view].mean()) * 100:.1f}% of samples valid")
    seen = valid.reshape(views, -1).any(axis=0).mean()
    print(f"samples seen by at least one camera: {float(seen) * 100:.1f}%")
    print(f"sweep key: {sweep.key}, built or loaded from the cache in {seconds:.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
