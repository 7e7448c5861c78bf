"""The process's heap (glibc): keeping large numpy arrays in their own mappings, and giving freed
pages back. Both are no-ops off glibc."""

from __future__ import annotations

import os
import sys


def fixed_mmap_threshold(nbytes: int = 8 << 20) -> None:
    """glibc raises its mmap threshold (up to 32 MB) each time a large block is freed, after which
    the tens-of-MB numpy arrays of one estimator come from the heap and their memory is not given
    back when freed: the peak then grows with every estimator run. A fixed 8 MB threshold keeps
    the large arrays in their own mappings (returned to the system on free) while the reader's
    chunk-sized buffers stay on the heap (1 MB made the read 2 s slower: page faults). Measured on
    1 h at 200 Hz with ins + ekf-closed + ogg: peak RSS 993 -> 949 MB.

    Also one malloc arena for all threads: the reader's worker thread allocates the inflated chunks,
    the main thread frees them, and a second arena kept those pages through the estimators
    (peak 938 -> 918 MB measured). No-op off glibc."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        if not os.environ.get("MALLOC_MMAP_THRESHOLD_"):
            libc.mallopt(-3, int(nbytes))  # M_MMAP_THRESHOLD (setting it disables the dynamic rule)
        if not os.environ.get("MALLOC_ARENA_MAX"):
            libc.mallopt(-8, 1)            # M_ARENA_MAX
    except (OSError, AttributeError):
        pass


def trim() -> None:
    """Give the heap's free pages back to the system (glibc ``malloc_trim``). The reader's many
    chunk-sized buffers are freed in an order that leaves the heap fragmented, and glibc returns
    only its top on its own: after reading 1 h at 200 Hz, 360 MB were resident for 150 MB of
    arrays, 166 MB after this call (measured). A few ms; no-op off glibc."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
