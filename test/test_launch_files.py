"""The shipped launch files (hero_slam_ros/launch/*.launch.xml), without ``launch`` (no wheel).

``ros2 launch`` turns each ``<node>`` into a process: the package's executable, then
``--ros-args``, ``--params-file`` for each ``<param from>``, the ``<param name value>`` pairs
(launch_ros writes them into a parameters file; ``-p`` types the value by the same YAML rules)
and ``-r`` for each ``<remap>``. The tests do that translation for the part of the XML frontend
the files use (arg, let, include, node, param, remap; ``$(var)``, ``$(find-pkg-share)``) and
fail on anything else, then check what a user's robot would find out: executables that exist,
parameters the nodes declare, topics they use, files that are installed; and one file is
started as launch would start it.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from hero_slam_core.bags.convert import convert_sequence
from hero_slam_core.datasets.synthetic import SyntheticSequence, generate_sequence
from hero_slam_core.io import read_mesh, read_tum_trajectory
from hero_slam_ros.mapper import MAPPER_SPECS
from hero_slam_ros.replay import REPLAY_SPECS
from hero_slam_ros.slam import MAPPER_PARAMETERS, TRACKER_PARAMETERS
from hero_slam_ros.tracker import TRACKER_SPECS

ROOT = Path(__file__).resolve().parent.parent
LAUNCH_DIR = ROOT / "hero_slam_ros" / "launch"
PACKAGE = "hero_slam_ros"
# What the nodes of each executable declare (a -p without a node name reaches every node of the
# process) and the input topics they subscribe; use_sim_time is every node's.
PARAMETERS = {
    "tracker": {s.name for s in TRACKER_SPECS},
    "mapper": {s.name for s in MAPPER_SPECS},
    "slam": set(TRACKER_PARAMETERS) | set(MAPPER_PARAMETERS),
    "replay": {s.name for s in REPLAY_SPECS},
}
CAMERA_TOPICS = {"color/image", "depth/image", "color/camera_info"}
INPUTS = {"tracker": CAMERA_TOPICS, "slam": CAMERA_TOPICS, "mapper": set(), "replay": set()}
_SUBSTITUTION = re.compile(r"\$\((var|find-pkg-share) ([^)\s]+)\)")


@dataclass
class LaunchedNode:
    exec: str
    params_files: list[Path] = field(default_factory=list)
    params: dict[str, str] = field(default_factory=dict)
    remaps: dict[str, str] = field(default_factory=dict)

    def command(self) -> list[str]:
        """The node's process as launch_ros starts it (``python -m`` here for the installed script)."""
        args = [sys.executable, "-m", f"{PACKAGE}.{self.exec}", "--ros-args"]
        for path in self.params_files:
            args += ["--params-file", str(path)]
        for name, value in self.params.items():
            args += ["-p", f"{name}:={value}"]
        for old, new in self.remaps.items():
            args += ["-r", f"{old}:={new}"]
        return args


def expand(path: Path, share: Path, arguments: dict[str, str] | None = None,
           scope: dict[str, str] | None = None) -> tuple[list[LaunchedNode], dict[str, str]]:
    """The nodes a launch file starts with these ``arguments`` (as ``ros2 launch FILE name:=value``;
    ``share`` stands for the installed share/hero_slam_ros), and the launch configurations it set."""
    config = dict(scope or {})
    arguments = dict(arguments or {})

    def resolve(text: str) -> str:
        def one(match: re.Match) -> str:
            kind, name = match.groups()
            if kind == "var":
                assert name in config, f"{path.name}: $(var {name}) is not declared before its use"
                return config[name]
            assert name == PACKAGE, f"{path.name}: $(find-pkg-share {name}): not this package"
            return str(share)
        resolved = _SUBSTITUTION.sub(one, text)
        assert "$(" not in resolved, f"{path.name}: a substitution this test does not know: {text}"
        return resolved

    root = ET.parse(path).getroot()
    assert root.tag == "launch", path
    nodes: list[LaunchedNode] = []
    for element in root:
        attrs = element.attrib
        if element.tag == "arg":
            assert set(attrs) <= {"name", "default", "description"}, (path.name, attrs)
            assert "description" in attrs, f"{path.name}: argument {attrs['name']} has no description"
            name = attrs["name"]
            if name in arguments:
                config[name] = arguments.pop(name)
            else:
                assert "default" in attrs, f"{path.name}: argument {name} is required"
                config[name] = resolve(attrs["default"])
        elif element.tag == "let":
            assert set(attrs) == {"name", "value"}, (path.name, attrs)
            config[attrs["name"]] = resolve(attrs["value"])
        elif element.tag == "include":
            assert set(attrs) == {"file"}, (path.name, attrs)
            passed = {}
            for arg in element:
                assert arg.tag == "arg" and set(arg.attrib) == {"name", "value"}, (path.name, arg.attrib)
                passed[arg.attrib["name"]] = resolve(arg.attrib["value"])
            included = Path(resolve(attrs["file"]))
            assert included.is_file(), f"{path.name} includes {included}, which is not installed"
            more, _ = expand(included, share, passed, {k: v for k, v in config.items() if k == "sigterm_timeout"})
            nodes += more
        elif element.tag == "node":
            assert set(attrs) <= {"pkg", "exec", "output"} and attrs["pkg"] == PACKAGE, (path.name, attrs)
            node = LaunchedNode(attrs["exec"])
            for item in element:
                if item.tag == "param" and set(item.attrib) == {"from"}:
                    node.params_files.append(Path(resolve(item.attrib["from"])))
                elif item.tag == "param":
                    assert set(item.attrib) == {"name", "value"}, (path.name, item.attrib)
                    node.params[item.attrib["name"]] = resolve(item.attrib["value"])
                else:
                    assert item.tag == "remap" and set(item.attrib) == {"from", "to"}, (path.name, item.attrib)
                    node.remaps[item.attrib["from"]] = resolve(item.attrib["to"])
            nodes.append(node)
        else:
            raise AssertionError(f"{path.name}: <{element.tag}> is not used by this project's launch files")
    assert not arguments, f"{path.name} has no argument {', '.join(arguments)}"
    return nodes, config


@pytest.fixture(scope="module")
def share(tmp_path_factory) -> Path:
    """share/hero_slam_ros as setup.py installs it (config/ and the launch files), as links into the checkout."""
    folder = tmp_path_factory.mktemp("share") / PACKAGE
    folder.mkdir()
    (folder / "config").symlink_to(ROOT / "config")
    (folder / "launch").symlink_to(LAUNCH_DIR)
    return folder


LAUNCH_FILES = sorted(p.name for p in LAUNCH_DIR.glob("*.launch.xml"))


def test_the_launch_files_are_installed():
    setup = (ROOT / "setup.py").read_text()
    assert 'f"share/{PACKAGE}/launch", sorted(glob("hero_slam_ros/launch/*.launch.xml"))' in setup
    assert LAUNCH_FILES == ["replay.launch.xml", "slam.launch.xml", "tracker_mapper.launch.xml"]


@pytest.mark.parametrize("name", LAUNCH_FILES)
def test_each_launch_file_starts_installed_executables_with_declared_parameters(name, share):
    required = {"replay.launch.xml": {"bag": "/bags/room"}}.get(name, {})
    nodes, config = expand(share / "launch" / name, share, required)
    assert nodes
    assert float(config["sigterm_timeout"]) >= 30  # launch's default 5 s would cut the map's save short
    for node in nodes:
        assert node.exec in PARAMETERS, node.exec
        for path in node.params_files:
            assert path.is_file() and path.parent == share / "config", path
        unknown = set(node.params) - PARAMETERS[node.exec] - {"use_sim_time"}
        assert not unknown, f"{name}: {node.exec} declares no parameter {unknown}"
        assert set(node.remaps) <= INPUTS[node.exec], f"{name}: {node.exec} uses no topic {set(node.remaps)}"
        if node.exec in ("tracker", "slam"):
            assert set(node.remaps) == CAMERA_TOPICS  # every camera input placed by an argument
    execs = sorted(node.exec for node in nodes)
    assert execs == {"slam.launch.xml": ["slam"], "tracker_mapper.launch.xml": ["mapper", "tracker"],
                     "replay.launch.xml": ["replay", "slam"]}[name]
    with pytest.raises(AssertionError, match="has no argument"):
        expand(share / "launch" / name, share, {**required, "colour": "/x"})  # a typo is an error


@pytest.mark.slow
@pytest.mark.usefixtures("ros_domain")
def test_the_replay_launch_file_maps_a_bag_and_saves_the_map_on_ctrl_c(share, tmp_path):
    """replay.launch.xml as ros2 launch starts it (HOME in a scratch folder, so the default
    save_dir ~/.ros/hero_slam lands there): the replay waits for the slam process, plays the bag
    on /clock and exits; Ctrl-C then makes the slam process save the map where the arguments say."""
    root = generate_sequence(tmp_path / "room", n_frames=60, width=160, height=120, seed=0, pace=0.1)
    bag = tmp_path / "bag"
    convert_sequence(SyntheticSequence(root), bag, progress=False, source={"dataset": "synthetic"})
    # A quarter of real time (8 s): the hybrid tracker on a CPU tracks a few frames a second.
    nodes, _ = expand(share / "launch" / "replay.launch.xml", share, {"bag": str(bag), "device": "cpu", "rate": "0.25"})
    replay, slam = sorted(nodes, key=lambda n: n.exec)
    env = dict(os.environ, HOME=str(tmp_path / "home"), PYTHONPATH=str(ROOT))
    slam_process = subprocess.Popen(slam.command(), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    text=True)
    try:
        player = subprocess.run(replay.command(), env=env, capture_output=True, text=True, timeout=180)
        assert player.returncode == 0 and "done: " in player.stdout + player.stderr, player.stdout + player.stderr
        time.sleep(2.0)  # the last frames reach the tracker
        slam_process.send_signal(signal.SIGINT)  # launch's first signal on Ctrl-C
        out, _ = slam_process.communicate(timeout=120)
    finally:
        if slam_process.poll() is None:
            slam_process.kill()
    assert slam_process.returncode == 0, out
    saved = tmp_path / "home" / ".ros" / "hero_slam"
    stamps, poses = read_tum_trajectory(saved / "keyframe_trajectory.txt")
    frames = SyntheticSequence(root)
    # Keyframes from the bag's frames (3 on an idle machine, 2 beside a CPU-bound process).
    assert len(stamps) >= 1 and set(np.round(stamps, 6)) <= set(np.round(frames.timestamps, 6)), out
    mesh = read_mesh(saved / "mesh.ply")
    assert len(mesh.faces) > 100, out
