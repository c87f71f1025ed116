"""The C heap of a training process gives freed batch-sized blocks back (core/heap.py).

glibc raises its mmap threshold to the size of every mapped block freed: after one 16 MiB
block, ten 6 MiB blocks come from the heap, and freeing them leaves them resident (a block
in use above them keeps the heap's top from shrinking). With the thresholds fixed they are
mapped, and unmapped when freed; ``release_free`` gives them back after the fact. Blocks
below the training threshold (1 MiB) stay in the heap, except while a program compiles.
Each case runs in a fresh interpreter: the settings are the process's.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from acpo_learner.core import heap

pytestmark = pytest.mark.skipif(heap._LIBC is None, reason="glibc only")

PROBE = """
import ctypes, sys
from acpo_learner.core import heap
mode, size = sys.argv[1], int(sys.argv[2])
if mode == "fixed":
    assert heap.return_large_blocks()
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
def rss_kb():
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) for l in f if l.startswith("VmRSS"))
def touched(n):
    p = libc.malloc(n)
    ctypes.memset(p, 1, n)
    return p
def churn():
    blocks = [touched(size) for _ in range(10)]
    pins.append(touched(64 << 10))  # still in use above them: the heap's top cannot shrink
    for p in reversed(blocks):
        libc.free(p)
pins = []
libc.free(touched(16 << 20))  # a batch-sized tensor, freed
before = rss_kb()
if mode == "compiling":
    with heap.compiling():
        churn()
else:
    churn()
if mode == "trimmed":
    heap.release_free()
print(rss_kb() - before)
"""


def _retained_kb(mode: str, size: int) -> int:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, mode, str(size)],
        capture_output=True,
        text=True,
        check=True,
    )
    return int(out.stdout)


MIB = 1 << 20


def test_freed_blocks_stay_resident_under_glibcs_default_thresholds():
    assert _retained_kb("default", 6 * MIB) > 30 * 1024


def test_with_the_thresholds_fixed_freed_batch_sized_blocks_go_back():
    assert heap.MMAP_THRESHOLD < 6 * MIB
    assert _retained_kb("fixed", 6 * MIB) < 2 * 1024


def test_with_the_thresholds_fixed_block_sized_tensors_are_reused_from_the_heap():
    """The blocked evaluations' tensors are not mapped afresh each time (the update's speed)."""
    assert heap.MMAP_THRESHOLD > 1 * MIB
    assert _retained_kb("fixed", 1 * MIB) > 8 * 1024


def test_while_compiling_small_freed_blocks_go_back_too():
    assert _retained_kb("compiling", 1 * MIB) < 2 * 1024


def test_release_free_gives_the_heaps_free_pages_back():
    assert _retained_kb("trimmed", 6 * MIB) < 2 * 1024
