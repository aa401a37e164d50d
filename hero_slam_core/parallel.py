"""Process-wide worker threads for CPU work that releases the GIL (ATen kernels, OpenCV).

On a 2-core machine much per-frame work is a chain of small steps that leaves one core idle;
independent steps (a frame's lookup planes, its keypoints, its dense descriptors) run side by
side on these threads. The pools are shared by every Slam in the process and created on first
use; jobs submitted here must not wait for other jobs of the same pool (no nesting), so a full
pool only delays, never deadlocks.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

_POOLS: dict[int, ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()
_BACKGROUND_WORKERS = 2  # a frame's lookup planes and its dense descriptors at once


def shared_pool(workers: int) -> ThreadPoolExecutor:
    """The process's pool of ``workers`` threads (tracking and a background mapper may ask at once)."""
    with _POOLS_LOCK:
        pool = _POOLS.get(workers)
        if pool is None:
            pool = _POOLS[workers] = ThreadPoolExecutor(workers, thread_name_prefix=f"hero-slam-{workers}")
        return pool


def in_background(job: Callable, *args) -> Future:
    """Start ``job(*args)`` on a worker thread while the caller goes on; ``.result()`` joins it
    (and re-raises what it raised)."""
    return shared_pool(_BACKGROUND_WORKERS).submit(job, *args)
