"""The shared worker threads that let a frame's independent steps use a second core."""

import threading
from pathlib import Path

import numpy as np
import pytest

from hero_slam_core.features.base import to_gray_uint8
from hero_slam_core.features.orb import OrbFrontEnd, normalised_patch_descriptors
from hero_slam_core.parallel import (
    in_background,
    named_thread,
    run_inline_on_this_thread,
    shared_pool,
)


def test_background_job_runs_beside_the_caller():
    """The job waits for an event only the caller sets: run in line it would time out (False)."""
    started = threading.Event()
    go = threading.Event()

    def job() -> tuple[bool, int]:
        started.set()
        return go.wait(5.0), threading.get_ident()

    future = in_background(job)
    assert started.wait(5.0)
    go.set()
    released, ident = future.result(timeout=5.0)
    assert released and ident != threading.get_ident()


def test_background_errors_reach_the_caller():
    future = in_background(int, "not a number")
    with pytest.raises(ValueError, match="not a number"):
        future.result(timeout=5.0)


def test_pools_are_shared_by_size():
    assert shared_pool(2) is shared_pool(2)
    assert shared_pool(3) is not shared_pool(2)


def test_orb_dense_descriptors_from_the_background_equal_the_direct_ones():
    rng = np.random.default_rng(3)
    color = rng.random((120, 160, 3)).astype(np.float32)
    front_end = OrbFrontEnd(max_keypoints=200)
    features = front_end.detect(color)
    direct = normalised_patch_descriptors(to_gray_uint8(color), front_end.dense_stride, front_end.device)
    assert np.array_equal(features.dense.values.numpy(), direct.values.numpy())


def test_a_thread_that_asked_runs_its_jobs_inline():
    """The live tracker's prepare thread: jobs run at once on it (same thread), errors still
    surface at .result(); other threads keep the workers."""
    seen = {}

    def body():
        run_inline_on_this_thread()
        seen["ident"] = threading.get_ident()
        seen["job"] = in_background(threading.get_ident).result(timeout=5.0)
        seen["error"] = in_background(int, "x")

    thread = threading.Thread(target=body)
    thread.start()
    thread.join(5.0)
    assert seen["job"] == seen["ident"]
    with pytest.raises(ValueError):
        seen["error"].result(timeout=5.0)
    assert in_background(threading.get_ident).result(timeout=5.0) != threading.get_ident()


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="thread names are read from Linux's /proc")
def test_threads_carry_their_names_where_top_and_ps_show_them():
    """The kernel's name of a thread (top -H, ps -L) is the Python one without the common prefix,
    cut to the kernel's 15 bytes; the shared pool's workers are named too."""
    seen = {}

    def record():
        seen[threading.current_thread().name] = Path(f"/proc/self/task/{threading.get_native_id()}/comm").read_text()

    for name in ("hero-slam-tracker", "hero-slam-map-publisher-and-more"):
        thread = named_thread(record, name)
        thread.start()
        thread.join()
    pooled = shared_pool(2).submit(lambda: Path(f"/proc/self/task/{threading.get_native_id()}/comm").read_text())
    assert seen == {"hero-slam-tracker": "tracker\n", "hero-slam-map-publisher-and-more": "map-publisher-a\n"}
    assert pooled.result() == "pool2\n"
