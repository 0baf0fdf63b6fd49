"""Allocator settings for the network's large CPU tensors (glibc's malloc).

A forward pass allocates and frees sweep-volume tensors of tens of MB. By default glibc returns
such blocks to the kernel as soon as they are freed (anything over its 128 KiB .. 32 MiB dynamic
mmap threshold, and heap tops over 128 KiB), so every pass faults the same memory in afresh:
on a 2-core AVX512 CPU without AMX that was 8-22 % of the fp32 forward pass in 8 of 9
interleaved pairs while the model still wrote more full-size temporaries, 1-7 % since
(``benchmarks/bench_model.py --no-malloc-tuning`` against the default). :func:`keep_large_blocks`
raises both thresholds, so freed blocks stay in the process heap and are reused. The cost is
resident memory: the process keeps up to ``trim_threshold_mib`` of freed heap instead of
returning it.

Only glibc has these knobs (``mallopt``); elsewhere (macOS, musl) nothing changes. Setting
either threshold by hand also switches off glibc's own adjustment of the mmap threshold, which is
why both are set together: a trim threshold alone leaves every block over 128 KiB to mmap and
makes the forward pass about 2x slower.
"""

from __future__ import annotations

import ctypes
import logging
import platform
import sys

_LOG = logging.getLogger(__name__)

_M_TRIM_THRESHOLD = -1  # glibc malloc.h
_M_MMAP_THRESHOLD = -3
_M_MMAP_MAX = -4
MMAP_THRESHOLD_MAX = 32 * 2**20  # glibc's upper bound for M_MMAP_THRESHOLD on 64-bit
DEFAULT_TRIM_THRESHOLD_MIB = 1024


def has_glibc_malloc() -> bool:
    """True where the C library is glibc (Linux), the one whose ``mallopt`` :func:`keep_large_blocks` sets."""
    return sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"


def keep_large_blocks(trim_threshold_mib: int = DEFAULT_TRIM_THRESHOLD_MIB, heap_only: bool = False) -> str | None:
    """Keep freed large blocks in the process heap (glibc); a line saying what was set, or None.

    Blocks up to 32 MiB (glibc's maximum mmap threshold on 64-bit) come from the heap, and the heap
    is trimmed back to the kernel only when more than ``trim_threshold_mib`` MiB are free at its top.
    ``heap_only`` (training): larger blocks come from the heap too (no mmap at all). A training step
    at batch 2 allocates and frees many volumes and gradients over 32 MiB; each one mmapped afresh
    cost about 10^5 page faults and 0.7 s of system time per step on a 2-core CPU, none with
    ``heap_only`` (``benchmarks/bench_model.py --train-step`` prints the faults). Inference allocates
    few such blocks, and there the setting only raised the faults a little, so the node leaves it off.
    Returns None, changing nothing, where the C library is not glibc or ``mallopt`` refuses.
    Process-wide and idempotent; a later call without ``heap_only`` does not bring mmap back.
    """
    if trim_threshold_mib < 1:
        raise ValueError(f"trim_threshold_mib must be >= 1, got {trim_threshold_mib}")
    if not has_glibc_malloc():
        return None
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return None
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    trim = min(trim_threshold_mib * 2**20, 2**31 - 1)  # an int in C
    if not (mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX) and mallopt(_M_TRIM_THRESHOLD, trim)):
        _LOG.warning("glibc mallopt refused the allocator settings; the allocator is unchanged")
        return None
    if heap_only and not mallopt(_M_MMAP_MAX, 0):
        _LOG.warning("glibc mallopt refused M_MMAP_MAX = 0; blocks over 32 MiB are still mmapped")
        heap_only = False
    mmap = "no mmap (every block from the heap)" if heap_only else f"mmap threshold {MMAP_THRESHOLD_MAX // 2**20} MiB"
    return f"glibc malloc: {mmap}, trim threshold {trim // 2**20} MiB (freed tensors stay in the heap)"
