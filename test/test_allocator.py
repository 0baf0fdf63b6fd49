"""glibc allocator settings: blocks up to 32 MiB come from the heap after keep_large_blocks()."""

from __future__ import annotations

import ctypes
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from freeomnimvs_ros.core.allocator import MMAP_THRESHOLD_MAX, has_glibc_malloc, keep_large_blocks


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]


def _mmapped_bytes(libc: ctypes.CDLL) -> int:
    return libc.mallinfo2().hblkhd


@pytest.mark.skipif(not has_glibc_malloc(), reason="glibc only")
def test_blocks_under_the_threshold_come_from_the_heap_and_larger_ones_from_mmap():
    libc = ctypes.CDLL(None)
    if not hasattr(libc, "mallinfo2"):
        pytest.skip("glibc without mallinfo2 (< 2.33)")
    libc.mallinfo2.restype = _MallInfo2
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = (ctypes.c_size_t,)
    libc.free.argtypes = (ctypes.c_void_p,)
    line = keep_large_blocks()
    assert line is not None and "32 MiB" in line and "1024 MiB" in line
    assert keep_large_blocks() == line  # idempotent
    for size, mmapped in ((MMAP_THRESHOLD_MAX // 2, False), (MMAP_THRESHOLD_MAX + 2**20, True)):
        before = _mmapped_bytes(libc)
        block = libc.malloc(size)
        assert block
        try:
            grew = _mmapped_bytes(libc) - before
        finally:
            libc.free(block)
        assert (grew >= size) == mmapped, f"{size} bytes: mmapped region grew by {grew}"


def test_trim_threshold_must_be_positive():
    with pytest.raises(ValueError, match="trim_threshold_mib"):
        keep_large_blocks(0)


@pytest.mark.skipif(not has_glibc_malloc(), reason="glibc only")
def test_heap_only_serves_blocks_over_the_threshold_from_the_heap_too():
    """In a child process: mallopt is process-wide, and this setting must not leak into other tests."""
    code = textwrap.dedent("""
        import ctypes
        from freeomnimvs_ros.core.allocator import keep_large_blocks
        libc = ctypes.CDLL(None)
        if not hasattr(libc, "mallinfo2"):
            print("skip"); raise SystemExit
        class MallInfo2(ctypes.Structure):
            _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                        "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]
        libc.mallinfo2.restype = MallInfo2
        libc.malloc.restype = ctypes.c_void_p
        libc.malloc.argtypes = (ctypes.c_size_t,)
        libc.free.argtypes = (ctypes.c_void_p,)
        line = keep_large_blocks(heap_only=True)
        before = libc.mallinfo2()
        block = libc.malloc(64 * 2**20)
        after = libc.mallinfo2()
        libc.free(block)
        print(line)
        print(after.hblkhd - before.hblkhd, after.arena - before.arena)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1]).stdout.splitlines()
    if out == ["skip"]:
        pytest.skip("glibc without mallinfo2 (< 2.33)")
    assert "no mmap" in out[0] and "1024 MiB" in out[0]
    mmapped_growth, heap_growth = map(int, out[1].split())
    assert mmapped_growth == 0 and heap_growth >= 64 * 2**20
