"""Process-wide worker threads for CPU work that releases the GIL (ATen kernels, OpenCV).

On a 2-core machine much per-frame work is a chain of small steps that leaves one core idle;
independent steps (a frame's lookup planes, its keypoints, its dense descriptors) run side by
side on these threads. The pools are shared by every Slam in the process and created on first
use; jobs submitted here must not wait for other jobs of the same pool (no nesting), so a full
pool only delays, never deadlocks. A thread that already runs beside other heavy work (a live
tracker's prepare thread, next to its track thread) runs its jobs inline instead.
"""

from __future__ import annotations

import ctypes
import sys
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

import cv2
import torch

_POOLS: dict[int, ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()
_THIS_THREAD = threading.local()  # .inline: this thread runs in_background's jobs itself
_BACKGROUND_WORKERS = 2  # a frame's lookup planes and its dense descriptors at once
_PR_SET_NAME = 15  # prctl(2): name the calling thread (15 bytes and a NUL)
_NAME_PREFIX = "hero-slam-"


def named_thread(target: Callable[[], None], name: str, daemon: bool = True) -> threading.Thread:
    """A thread (not started) called ``name`` in Python and, on Linux, for the kernel too (see
    :func:`name_this_thread`)."""
    def run() -> None:
        name_this_thread(name)
        target()

    return threading.Thread(target=run, name=name, daemon=daemon)


def name_this_thread(name: str) -> None:
    """Give the calling thread ``name`` where ``top -H``, ``ps -L`` and /proc/<pid>/task/*/comm
    show it: every thread of a Python process is otherwise "python", and which one of a
    tracker's burns the CPU is then guesswork. The kernel keeps 15 bytes, so the name goes there
    without the common "hero-slam-" prefix ("prepare", "tracker", "mapper-node"). Elsewhere, or
    where libc will not, nothing changes."""
    if sys.platform != "linux":
        return
    short = name.removeprefix(_NAME_PREFIX).encode()[:15]
    try:
        ctypes.CDLL(None).prctl(_PR_SET_NAME, ctypes.c_char_p(short), 0, 0, 0)
    except (OSError, AttributeError):  # no libc to load, or one without prctl
        return


def shared_pool(workers: int) -> ThreadPoolExecutor:
    """The process's pool of ``workers`` threads (tracking and a background mapper may ask at once)."""
    with _POOLS_LOCK:
        pool = _POOLS.get(workers)
        if pool is None:
            name = f"{_NAME_PREFIX}pool{workers}"
            pool = _POOLS[workers] = ThreadPoolExecutor(workers, thread_name_prefix=name, initializer=name_this_thread,
                                                        initargs=(name,))
        return pool


def use_intra_op_threads(threads: int) -> None:
    """Give the calling thread ``threads`` of torch's intra-op threads (0: leave torch's default).
    The count is a per-thread setting (OpenMP's), so each thread that does the work sets it."""
    if threads > 0 and torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


def run_inline_on_this_thread() -> None:
    """Make :func:`in_background` run jobs at once on the calling thread: where this thread
    already shares the two cores with another busy one, more threads only contend for them and
    for the GIL (the live tracker: 29.5 / 29.0 Hz inline against 24.6 / 25.6 Hz with its prepare
    split across workers, 40 s runs at 30 Hz input)."""
    _THIS_THREAD.inline = True


def opencv_on_calling_threads() -> None:
    """Run every OpenCV call on the thread that makes it (``cv2.setNumThreads(1)``; OpenCV's
    setting is process-wide). Where two busy threads already share the cores (a live tracker's
    stages), OpenCV's own pool splitting their keypoint detection and filters only contends
    with them: the tracker node at 30 Hz on two cores used 1.10-1.43 cores against 1.23-1.64,
    latency better in 7 of 10 alternating runs (bench/RESULTS.md). Offline, where
    ``in_background`` runs beside the caller, it gains nothing (ORB 5.2 ms on one thread or two)."""
    cv2.setNumThreads(1)


def in_background(job: Callable, *args) -> Future:
    """Start ``job(*args)`` on a worker thread while the caller goes on (inline on a thread that
    asked for it); ``.result()`` joins it and re-raises what it raised."""
    if getattr(_THIS_THREAD, "inline", False):
        done: Future = Future()
        try:
            done.set_result(job(*args))
        except BaseException as error:  # handed to .result(), as a worker's would be
            done.set_exception(error)
        return done
    return shared_pool(_BACKGROUND_WORKERS).submit(job, *args)
