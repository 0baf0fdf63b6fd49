"""glibc allocator settings: blocks up to 32 MiB come from the heap after keep_large_blocks(), every
block with heap_only. Each check runs in a child process: mallopt is process-wide, and other tests
(omni_train's main) set it too."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from freeomnimvs_ros.core.allocator import MMAP_THRESHOLD_MAX, has_glibc_malloc, keep_large_blocks

_PRELUDE = """
import ctypes
from freeomnimvs_ros.core.allocator import MMAP_THRESHOLD_MAX, keep_large_blocks
libc = ctypes.CDLL(None)
if not hasattr(libc, "mallinfo2"):
    print("skip")
    raise SystemExit
class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]
libc.mallinfo2.restype = MallInfo2
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
def growth(size):
    '''(mmapped, heap) bytes by which one malloc(size) grew glibc's regions.'''
    before = libc.mallinfo2()
    block = libc.malloc(size)
    assert block
    after = libc.mallinfo2()
    libc.free(block)
    return after.hblkhd - before.hblkhd, after.arena - before.arena
"""


def _run_child(code: str) -> list[str]:
    """Run the prelude + ``code`` in a fresh interpreter; its stdout lines (skips without mallinfo2)."""
    out = subprocess.run([sys.executable, "-c", _PRELUDE + textwrap.dedent(code)], capture_output=True, text=True,
                         check=True, cwd=Path(__file__).resolve().parents[1]).stdout.splitlines()
    if out == ["skip"]:
        pytest.skip("glibc without mallinfo2 (< 2.33)")
    return out


@pytest.mark.skipif(not has_glibc_malloc(), reason="glibc only")
def test_blocks_under_the_threshold_come_from_the_heap_and_larger_ones_from_mmap():
    out = _run_child("""
        line = keep_large_blocks()
        print(line)
        print(keep_large_blocks() == line)  # idempotent
        for size in (MMAP_THRESHOLD_MAX // 2, MMAP_THRESHOLD_MAX + 2**20):
            print(size, *growth(size))
    """)
    assert "32 MiB" in out[0] and "1024 MiB" in out[0] and out[1] == "True"
    (small, small_mmapped, _), (large, large_mmapped, _) = (map(int, row.split()) for row in out[2:4])
    assert small == MMAP_THRESHOLD_MAX // 2 and small_mmapped < small  # from the heap
    assert large == MMAP_THRESHOLD_MAX + 2**20 and large_mmapped >= large  # mmapped


@pytest.mark.skipif(not has_glibc_malloc(), reason="glibc only")
def test_heap_only_serves_blocks_over_the_threshold_from_the_heap_too():
    out = _run_child("""
        print(keep_large_blocks(heap_only=True))
        print(*growth(64 * 2**20))
    """)
    assert "no mmap" in out[0] and "1024 MiB" in out[0]
    mmapped_growth, heap_growth = map(int, out[1].split())
    assert mmapped_growth == 0 and heap_growth >= 64 * 2**20


def test_trim_threshold_must_be_positive():
    with pytest.raises(ValueError, match="trim_threshold_mib"):
        keep_large_blocks(0)
