"""The ROS 2 workspace path: ``colcon build`` then ``ros2 run hero_slam_ros EXE``.

ros2cli is not available as a wheel, so the test does what ``ros2 run`` does (REFERENCE.md
section 5): source ``install/setup.bash``, ask ``ament_index_python.get_package_prefix`` for the
package, and run ``<prefix>/lib/hero_slam_ros/<exe>``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from rosgraph import interrupt_when_ready

ROOT = Path(__file__).resolve().parent.parent
COLCON = Path(sys.executable).parent / "colcon"
EXECUTABLES = ("tracker", "mapper", "slam")

pytestmark = pytest.mark.usefixtures("ros_domain")  # the nodes started here get a domain of their own


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A workspace with a copy of the checkout (what git would commit) in src/, built by colcon."""
    assert COLCON.exists(), f"colcon (a test dependency: pip install -e .[test]) is not next to {sys.executable}"
    ws = tmp_path_factory.mktemp("ws")
    files = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout.split()
    for name in files:
        if not (ROOT / name).is_file():  # deleted in the working tree
            continue
        target = ws / "src" / "hero_slam_ros" / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, target)
    listed = subprocess.run([str(COLCON), "list"], cwd=ws, capture_output=True, text=True, check=True).stdout
    assert "hero_slam_ros" in listed and "(ros.ament_python)" in listed, listed  # package.xml understood
    build = subprocess.run([str(COLCON), "build", "--packages-select", "hero_slam_ros"], cwd=ws,
                           capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr
    return ws


def in_workspace(ws: Path, command: str, **kwargs) -> subprocess.Popen:
    """``command`` in bash after sourcing the workspace, as a user's terminal runs it."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "AMENT_PREFIX_PATH")}
    env["PATH"] = f"{Path(sys.executable).parent}:{env['PATH']}"
    return subprocess.Popen(["bash", "-c", f"source install/setup.bash && {command}"], cwd=ws, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kwargs)


@pytest.mark.slow
def test_install_layout_and_the_ament_index(workspace):
    install = workspace / "install" / "hero_slam_ros"
    for exe in EXECUTABLES:
        assert os.access(install / "lib" / "hero_slam_ros" / exe, os.X_OK), exe
    share = install / "share" / "hero_slam_ros"
    assert (share / "package.xml").is_file()
    assert (install / "share" / "ament_index" / "resource_index" / "packages" / "hero_slam_ros").is_file()
    assert {"tracker.yaml", "mapper.yaml", "slam.yaml", "tum.yaml", "cpu.yaml"} <= {p.name for p in
                                                                                   (share / "config").iterdir()}
    launch = {p.name for p in (share / "launch").iterdir()}  # ros2 launch hero_slam_ros slam.launch.xml
    assert launch == {"slam.launch.xml", "tracker_mapper.launch.xml", "replay.launch.xml"}, launch
    probe = in_workspace(workspace, "python -c 'from ament_index_python.packages import get_package_prefix; "
                         "import hero_slam_core.config as c; print(get_package_prefix(\"hero_slam_ros\")); "
                         "print(c.shipped_config_dir())'")
    out, _ = probe.communicate(timeout=60)
    assert probe.returncode == 0, out
    prefix, config = out.split()[-2:]
    assert Path(prefix) == install and Path(config) == share / "config"  # the installed copy, not the checkout


@pytest.mark.slow
@pytest.mark.parametrize("exe, expect", [("tracker", "profile feature_metric on cpu"),
                                         ("mapper", "keyframes from /keyframe/color"),
                                         ("slam", "profile hybrid on cpu")])
def test_ros2_run_starts_and_stops_cleanly(workspace, exe, expect):
    run = ('exec "$(python -c \'from ament_index_python.packages import get_package_prefix; '
           f'print(get_package_prefix("hero_slam_ros"))\')/lib/hero_slam_ros/{exe}" '
           '--ros-args -p device:=cpu')
    process = in_workspace(workspace, run)
    lines, out = interrupt_when_ready(process, expect)
    assert any(expect in line for line in lines), out
    assert process.returncode == 0 and "Traceback" not in out, out
