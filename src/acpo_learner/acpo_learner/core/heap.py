"""The C heap of a training process: memory it frees goes back to the system.

A training process's resident set is mostly torch's and the compiler's, and what glibc's
``malloc`` keeps after they free it (``bench/RESULTS.md``, peak RSS):

- glibc serves a block of 128 KiB or more by its own mapping, but raises that threshold to
  the size of every such block freed, up to 32 MiB. After the first epoch's batch-sized
  tensors are freed, blocks of their size come from the heap, and the heap's free pages stay
  resident. :func:`return_large_blocks` fixes the threshold at 256 KiB.
- ``torch.compile`` builds and frees tens of MB of Python objects and C++ buffers. Freed
  pages in the middle of the heap stay resident until ``malloc_trim``:
  :func:`release_free` collects the cycles and trims, once after a compilation.

Neither changes a value the process computes. Elsewhere than glibc both do nothing.
"""

from __future__ import annotations

import ctypes
import gc
import sys

#: ``mallopt`` parameters (glibc's ``malloc.h``).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
#: Blocks of at least this many bytes get their own mapping, unmapped when freed.
MMAP_THRESHOLD = 256 * 1024
#: The heap's top is given back once this much of it is free.
TRIM_THRESHOLD = 512 * 1024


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


def return_large_blocks() -> bool:
    """Fix glibc's mmap and trim thresholds for this process (see the module text); True
    where they were set."""
    if _LIBC is None:
        return False
    ok = _LIBC.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
    return _LIBC.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1 and ok


def release_free() -> None:
    """Collect Python's garbage cycles and give the heap's free pages back to the system
    (``malloc_trim(0)``). A full collection: for once-a-run moments, not a loop."""
    gc.collect()
    if _LIBC is not None:
        _LIBC.malloc_trim(0)
