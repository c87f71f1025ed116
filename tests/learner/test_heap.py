"""The C heap of a training process gives freed batch-sized blocks back (core/heap.py).

glibc raises its mmap threshold to the size of every mapped block freed: after one 8 MiB
block, ten 1 MiB blocks come from the heap, and freeing them leaves them resident (the trim
threshold rose with it). With the thresholds fixed they are mapped, and unmapped when freed;
``release_free`` gives them back after the fact.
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
if sys.argv[1] == "fixed":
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
libc.free(touched(8 << 20))  # a batch-sized tensor, freed
before = rss_kb()
blocks = [touched(1 << 20) for _ in range(10)]
for p in reversed(blocks):
    libc.free(p)
if sys.argv[1] == "trimmed":
    heap.release_free()
print(rss_kb() - before)
"""


def _retained_kb(mode: str) -> int:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True
    )
    return int(out.stdout)


def test_freed_blocks_stay_resident_under_glibcs_default_thresholds():
    assert _retained_kb("default") > 8 * 1024


def test_with_the_thresholds_fixed_freed_blocks_go_back():
    assert _retained_kb("fixed") < 2 * 1024


def test_release_free_gives_the_heaps_free_pages_back():
    assert _retained_kb("trimmed") < 2 * 1024
