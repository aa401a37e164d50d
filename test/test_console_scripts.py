"""The pip install's console scripts start the nodes (the quick start's venv has no ros2 command)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

_BIN = Path(sys.executable).parent


@pytest.mark.parametrize("script, node", [("hero-slam-tracker", "tracker"), ("hero-slam-mapper", "mapper"),
                                          ("hero-slam-slam", "slam")])
def test_each_console_script_runs_its_node(script, node, tmp_path):
    """A ROS argument reaches the node it starts: an unknown parameter is the node's one-line
    startup error (exit 2), naming the parameter, with no traceback."""
    path = _BIN / script
    if not path.exists():  # run from a checkout on PYTHONPATH, not installed
        if os.environ.get("CI") == "true":
            pytest.fail(f"{script} is not installed next to {sys.executable} on CI")
        pytest.skip(f"{script} is not installed next to {sys.executable} (pip install -e .)")
    done = subprocess.run([str(path), "--ros-args", "-p", "device:=cpu", "-p", "no_such_parameter:=1"],
                          cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=120)
    assert done.returncode == 2, done.stdout
    assert f"[{node}]" in done.stdout and "no_such_parameter" in done.stdout, done.stdout
    assert "Traceback" not in done.stdout, done.stdout
