"""Allocator settings for the batch commands (ingest, predict).

Batch work allocates and frees the same large buffers over and over (Arrow columns, numpy
temporaries, tensors). glibc's malloc serves blocks above a dynamic threshold with fresh mmap
pages and gives freed memory back to the system eagerly, so every batch pays page faults and
page zeroing again (measured: a sixth of ingest's CPU was in the kernel, and the inference fast
path ran ~20% slower standalone than in a warm process). Keeping such blocks in the heap, with
a bounded amount held for reuse, removes most of that; peak memory is unchanged, because the
same buffers are reused rather than new ones mapped.

Only glibc has these knobs; elsewhere this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD_BYTES = 32 * 2**20  # blocks below this come from the heap, which is reused
TRIM_THRESHOLD_BYTES = 128 * 2**20  # free memory at the top of the heap kept for reuse
TOP_PAD_BYTES = 32 * 2**20  # heap growth per system call


def tune_for_batch_work() -> bool:
    """Applies the settings; True if the C library took them."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return all(
        mallopt(option, value) == 1
        for option, value in (
            (_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES),
            (_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES),
            (_M_TOP_PAD, TOP_PAD_BYTES),
        )
    )
