"""The C allocator's settings for large tensors on the CPU (glibc's malloc).

glibc serves blocks above its mmap threshold (128 KiB at start, raised as they are freed) with fresh
``mmap`` pages and gives freed memory at the heap's top back to the kernel beyond its trim threshold, so
a training step that allocates and frees the same tens of megabytes every step pays a page fault per
4 KiB each time: a fresh (8000, 15, 37) float32 sum took 9-12 ms instead of 4-5 ms on this machine's
cores (docs/SPEED.md). :func:`tune_allocator` keeps such blocks in the heap and the heap's free memory
mapped, as ``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` would at start-up. It changes where
memory comes from, not how much the process holds at its peak.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import sys

# mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's largest (DEFAULT_MMAP_THRESHOLD_MAX on 64-bit)
_TRIM_THRESHOLD = 1024 * 1024 * 1024  # free memory kept mapped at the heap's top


@functools.cache
def tune_allocator() -> bool:
    """Raise glibc's mmap and trim thresholds for this process; True when they were set.

    A no-op (False) off Linux/glibc, or when the user set ``MALLOC_MMAP_THRESHOLD_`` or
    ``MALLOC_TRIM_THRESHOLD_`` (their settings win). Safe to call more than once.
    """
    if not sys.platform.startswith("linux"):
        return False
    if "MALLOC_MMAP_THRESHOLD_" in os.environ or "MALLOC_TRIM_THRESHOLD_" in os.environ:
        return False
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl or another libc without mallopt
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)) and bool(
        mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD)
    )


__all__ = ["tune_allocator"]
