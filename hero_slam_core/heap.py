"""The C heap of a process that allocates and frees image-sized buffers every frame.

A tracked frame allocates dozens of buffers of 0.3-5 MB (decoded images, float planes, the
keypoint detector's pyramid, tensors) and frees them before the next. glibc's malloc serves
large requests with fresh pages from the kernel and gives the top of its heap back as soon as
enough of it is free, so every frame pays for its buffers' pages again: on this 2-core VM about
500 page faults and 1.4-1.6 ms of kernel time a feature_metric frame (25.6 ms), none once
freed memory is kept for reuse. The process then holds a little more (its high-water mark,
up to 64 MB more a heap) instead of shrinking between frames.
"""

from __future__ import annotations

import ctypes
import os
import sys

# mallopt(3) parameters and glibc's largest mmap threshold on 64-bit (HEAP_MAX_SIZE / 2).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_MMAP_THRESHOLD_BYTES = 32 * 2**20
_TRIM_THRESHOLD_BYTES = 64 * 2**20  # a frame frees a few MB at a time; 16 MB served as well
# The environment's own malloc settings (glibc reads these at start-up) are left to stand.
_USER_SETTINGS = ("GLIBC_TUNABLES", "MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TOP_PAD_")


def keep_freed_buffers() -> bool:
    """Have malloc serve requests up to 32 MB from its heaps and keep up to 64 MB of freed
    memory at the top of each for the next requests (``mallopt``). Both settings together:
    setting the trim threshold alone would also fix the mmap threshold at its 128 KB start,
    where every image buffer comes from the kernel. True when they were applied; False on a C
    library without ``mallopt`` (not glibc, as on macOS: nothing changes) or where the
    environment sets malloc's parameters itself."""
    if sys.platform != "linux" or any(name in os.environ for name in _USER_SETTINGS):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD,
                                                                                     _TRIM_THRESHOLD_BYTES))
