"""The C heap of a training process: memory it frees goes back to the system.

A training process's resident set is mostly torch's and the compiler's, and what glibc's
``malloc`` keeps after they free it (``bench/RESULTS.md``, peak RSS):

- glibc serves a block of 128 KiB or more by its own mapping, but raises that threshold to
  the size of every such block freed, up to 32 MiB. After the first epoch's batch-sized
  tensors are freed, blocks of their size come from the heap, and the heap's free pages stay
  resident. :func:`return_large_blocks` fixes the threshold at 4 MiB: a batch's activations
  (20 000 rows of 64 floats: 5 MB) are mapped and unmapped, while the blocked evaluations'
  tensors (2048- and 4096-row blocks: 0.5-1 MiB) are reused from the heap. A threshold of
  256 KiB, measured, made each of those a fresh mapping, faulted in page by page, and CPO's
  update ~40 % slower (``bench/RESULTS.md``, 2026-12-24).
- ``torch.compile`` builds and frees tens of MB of Python objects and C++ buffers. While it
  runs (:func:`compiling`) the threshold is 256 KiB, so that what it frees goes back, and
  afterwards the heap's free pages are given back (``malloc_trim``) by :func:`release_free`.

None of this changes a value the process computes. Elsewhere than glibc it does nothing.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import sys
from collections.abc import Iterator

#: ``mallopt`` parameters (glibc's ``malloc.h``).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: Blocks of at least this many bytes get their own mapping, unmapped when freed.
MMAP_THRESHOLD = 4 << 20
#: The heap's top is given back once this much of it is free.
TRIM_THRESHOLD = 8 << 20
#: The same two while a program compiles: its buffers, however small, go back.
COMPILE_MMAP_THRESHOLD = 256 << 10
COMPILE_TRIM_THRESHOLD = 512 << 10


def _glibc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None)  # the symbols the process has loaded, libc's among them
    except OSError:
        return None
    if not (hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim")):
        return None  # musl and others: no such calls
    return libc


_LIBC = _glibc()


def return_large_blocks(
    mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD
) -> bool:
    """Fix glibc's mmap and trim thresholds for this process (see the module text); True
    where they were set."""
    if _LIBC is None:
        return False
    ok = _LIBC.mallopt(_M_MMAP_THRESHOLD, mmap_threshold) == 1
    return _LIBC.mallopt(_M_TRIM_THRESHOLD, trim_threshold) == 1 and ok


@contextlib.contextmanager
def compiling() -> Iterator[None]:
    """A compilation's heap: the low thresholds while it runs; then its free pages given
    back (:func:`release_free`) and the training thresholds fixed, whatever they were."""
    return_large_blocks(COMPILE_MMAP_THRESHOLD, COMPILE_TRIM_THRESHOLD)
    try:
        yield
    finally:
        release_free()
        return_large_blocks()


def release_free() -> None:
    """Collect Python's garbage cycles and give the heap's free pages back to the system
    (``malloc_trim(0)``). A full collection: for once-a-run moments, not a loop."""
    gc.collect()
    if _LIBC is not None:
        _LIBC.malloc_trim(0)
