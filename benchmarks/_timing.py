"""What the timing benchmarks (bench_model.py, bench_sweep_ops.py, ab_checkouts.py) share: the
allocator option. Imported by sibling scripts run as ``python benchmarks/<script>.py``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a source checkout

from freeomnimvs_ros.core.allocator import keep_large_blocks  # noqa: E402


def add_malloc_tuning_option(ap: argparse.ArgumentParser) -> None:
    """``--no-malloc-tuning``: time with glibc malloc as it is, instead of as the model's entry points set it."""
    ap.add_argument("--no-malloc-tuning", action="store_true",
                    help="leave glibc malloc as it is (the node, omni_evaluate and omni_train keep freed large "
                         "blocks in the heap, omni_train all of them: freeomnimvs_ros.core.allocator)")


def tune_malloc(args: argparse.Namespace, training: bool = False) -> str | None:
    """Set the allocator as the node (or, ``training``, omni_train) does unless ``--no-malloc-tuning``;
    what was set, or None."""
    return None if args.no_malloc_tuning else keep_large_blocks(heap_only=training)
