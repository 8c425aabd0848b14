"""Allocator settings for the batch commands (ingest, features build, predict) and for training (`tune_for_training`).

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


def _mallopt(settings: tuple[tuple[int, int], ...]) -> bool:
    """Gives glibc's malloc each (option, value); True if the C library took them all."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return all(mallopt(option, value) == 1 for option, value in settings)


def tune_for_batch_work() -> bool:
    """Applies the settings; True if the C library took them."""
    return _mallopt(((_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES),
                     (_M_TOP_PAD, TOP_PAD_BYTES)))


_M_MMAP_MAX = -4
TRAINING_TRIM_THRESHOLD_BYTES = 256 * 2**20  # free memory at the top of the heap kept for the next step


def tune_for_training() -> bool:
    """Settings for a training process; True if the C library took them.

    A training step allocates and frees the same tensors every step, and the largest of them are
    above the largest mmap threshold glibc accepts (32 MiB): the lane embedding's per-point
    activations and their gradients are about 40 MiB each at batch 32 of the full-size model. Each
    such block was a fresh mapping, paid for in page faults and zeroed pages on every step
    (measured: a fresh 40 MiB tensor cost 35 ms of CPU to fill against 4 ms for a reused one, and a
    matrix product writing one 25-40% more). With mmap off (``M_MMAP_MAX`` 0) every block comes from
    the heap and is reused by the next step; the heap's free top is kept up to
    ``TRAINING_TRIM_THRESHOLD_BYTES``. The resident memory then stays near the step's peak between
    steps instead of falling back after each."""
    return _mallopt(((_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, TRAINING_TRIM_THRESHOLD_BYTES), (_M_TOP_PAD, TOP_PAD_BYTES)))
