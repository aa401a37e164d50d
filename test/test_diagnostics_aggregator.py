"""The shipped diagnostic_aggregator configuration groups every status our nodes publish.

diagnostic_aggregator has no wheel, so its GenericAnalyzer's matching (ROS 2 Jazzy: a status
belongs to an analyzer when its name fully matches one ``regex``, equals one ``name`` or
``expected``, starts with one ``startswith`` or contains one ``contains``) is applied here to the
status names the nodes build (``"<node>: <worker_role>"``).
"""

from __future__ import annotations

import re

import pytest
import yaml

from hero_slam_core.config import shipped_config_dir
from hero_slam_ros.mapper import MapperNode
from hero_slam_ros.replay import ReplayNode
from hero_slam_ros.tracker import TrackerNode

GENERIC_KEYS = {"type", "path", "regex", "name", "expected", "startswith", "contains", "remove_prefix",
                "find_and_remove_prefix", "timeout", "num_items", "discard_stale"}
GROUP_KEYS = {"type", "path", "analyzers"}


def generic_analyzers(params: dict, path: str = "") -> list[tuple[str, dict]]:
    """(full path, parameters) of every GenericAnalyzer under an analyzers mapping."""
    found = []
    for name, spec in params.items():
        if not isinstance(spec, dict):
            continue
        kind = spec.get("type")
        if kind == "diagnostic_aggregator/AnalyzerGroup":
            assert set(spec) <= GROUP_KEYS, f"{name}: unknown keys {set(spec) - GROUP_KEYS}"
            found += generic_analyzers(spec["analyzers"], f"{path}/{spec['path']}")
        else:
            assert kind == "diagnostic_aggregator/GenericAnalyzer", f"{name}: type {kind}"
            assert set(spec) <= GENERIC_KEYS, f"{name}: unknown keys {set(spec) - GENERIC_KEYS}"
            found.append((f"{path}/{spec['path']}", spec))
    return found


def matches(spec: dict, status_name: str) -> bool:
    return (any(re.fullmatch(r, status_name) for r in spec.get("regex", []))
            or status_name in spec.get("name", []) + spec.get("expected", [])
            or any(status_name.startswith(s) for s in spec.get("startswith", []))
            or any(c in status_name for c in spec.get("contains", [])))


@pytest.fixture(scope="module")
def analyzers():
    config = yaml.safe_load((shipped_config_dir() / "diagnostics_aggregator.yaml").read_text())
    return generic_analyzers(config["analyzers"]["ros__parameters"])


@pytest.mark.parametrize("node, expected", [(TrackerNode, "/SLAM/Tracking"), (MapperNode, "/SLAM/Mapping"),
                                            (ReplayNode, "/SLAM/Bag replay")])
def test_each_node_status_lands_in_its_group_under_any_node_name(analyzers, node, expected):
    for node_name in (node.node_name, f"front_{node.node_name}", "robot1_slam"):  # as -r __node:=... renames
        status_name = f"{node_name}: {node.worker_role}"
        assert [path for path, spec in analyzers if matches(spec, status_name)] == [expected], status_name


def test_other_statuses_are_left_to_the_other_analyzers(analyzers):
    for status_name in ("camera: Frequency", "tracker_driver: temperature", "realsense2_camera: mapping mode",
                        "tracking camera: Tracking"):
        assert not [path for path, spec in analyzers if matches(spec, status_name)], status_name
