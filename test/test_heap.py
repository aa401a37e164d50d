"""Freed image-sized buffers are kept for the next frame: its allocations cost no page faults."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

_ROOT = Path(__file__).resolve().parents[1]
# Buffers of 1-3 MB allocated and freed together twenty times, as tracked frames do; prints the
# page faults the twenty cost and whether keep_freed_buffers() applied its settings.
_FRAMES = textwrap.dedent("""
    import resource, sys
    import numpy as np
    from hero_slam_core.heap import keep_freed_buffers
    applied = keep_freed_buffers() if sys.argv[1] == "keep" else None
    def frame():
        buffers = [np.ones(size, np.uint8) for size in (1 << 20, 3 << 20, 2 << 20, 3 << 20, 1 << 21)]
        return sum(int(b[-1]) for b in buffers)
    frame()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):
        frame()
    print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before, applied)
""")

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="the settings are glibc's (Linux)")


def _faults(mode: str, **env: str) -> tuple[int, str]:
    environment = {key: value for key, value in os.environ.items() if not key.startswith(("MALLOC_", "GLIBC_"))}
    environment.update(env, PYTHONPATH=str(_ROOT))
    out = subprocess.run([sys.executable, "-c", _FRAMES, mode], capture_output=True, text=True, check=True,
                         env=environment, timeout=60).stdout.split()
    return int(out[0]), out[1]


def test_kept_buffers_cost_no_page_faults():
    """20 frames of 11 MB: about 1800 pages each by default (the heap's top goes back to the
    kernel each time), next to none with the buffers kept."""
    default, _ = _faults("default")
    kept, applied = _faults("keep")
    assert applied == "True"
    assert default > 20 * 1000
    assert kept < 200


def test_the_environments_malloc_settings_stand():
    """A user's MALLOC_* setting is theirs: nothing is changed, and the call says so."""
    _, applied = _faults("keep", MALLOC_TRIM_THRESHOLD_="1048576")
    assert applied == "False"
