"""The mapper node in-process: synthetic keyframes at ground-truth poses in, mesh and cloud out.

One rclpy Context per test, on a random domain limited to this host; a feeder node publishes
keyframes as the tracker does (four topics, one stamp) and records the outputs. The executor
is spun from the test thread; the node's mapping thread maps, its publishing thread publishes.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import rclpy
import torch
import trimesh
import yaml
from geometry_msgs.msg import TransformStamped
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph import (
    DiagnosticsRecorder,
    NodeGraph,
    check_params_file,
    interrupt_when_ready,
    start_ns,
    stats_lines,
    values,
)
from scipy.spatial import cKDTree
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from visualization_msgs.msg import Marker, MarkerArray

from hero_slam_core.datasets.synthetic import SyntheticSequence, generate_sequence
from hero_slam_core.io import read_mesh, read_tum_trajectory
from hero_slam_ros import conversions as conv
from hero_slam_ros import cpu_priority
from hero_slam_ros.diagnostics import level_of
from hero_slam_ros.mapper import (
    LATCHED_QOS,
    MAPPER_SPECS,
    MapperNode,
    marker_chunks,
)
from hero_slam_ros.parameters import ParameterError
from hero_slam_ros.tracker import TrackerNode

pytestmark = pytest.mark.usefixtures("ros_domain")  # env set before any rclpy.init

ROOT = Path(__file__).resolve().parent.parent

KEYFRAMES = (0, 5, 10)
EARLIER = 1_700_000_000  # an earlier run's file time (2023-11-14)
OUTPUTS = {"mesh": MarkerArray, "cloud": PointCloud2, "map_to_odom": TransformStamped}
# Latched like the publishers, but a deeper history: a DELETEALL and the mesh after it both count.
RECORDER_QOS = QoSProfile(depth=10, reliability=LATCHED_QOS.reliability, durability=LATCHED_QOS.durability)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    root = generate_sequence(tmp_path_factory.mktemp("mapper") / "room", n_frames=11, width=80, height=60, seed=0)
    return SyntheticSequence(root)


@pytest.fixture(scope="module")
def quick_yaml(room, tmp_path_factory):
    """A small mapping budget and the room's bounds, as a core config file (config_files);
    keyframe poses refined as on a GPU (the CPU profile leaves them alone), so that
    map_to_odom has corrections to publish."""
    path = tmp_path_factory.mktemp("config") / "quick.yaml"
    path.write_text(yaml.safe_dump({
        "mapping": {"first_frame_iterations": 20, "iterations": 2, "n_rays": 512, "optimise_poses": True},
        "keyframes": {"pixel_fraction": 0.2},
        "scene": {"bounds": room.scene_bounds.tolist()},
    }))
    return str(path)



def keyframe_messages(frame, stamp_ns: int) -> dict:
    """A keyframe's four messages as the tracker sends them (rgb8, 32FC1, camera_info, pose; one stamp)."""
    stamp = conv.ns_to_stamp(stamp_ns)
    return {
        "camera_info": conv.camera_info(frame.camera, stamp, "camera"),
        "color": conv.rgb_image(frame.color, stamp, "camera"),
        "depth": conv.depth_image(frame.depth, stamp, "camera", encoding="32FC1"),
        "pose": conv.pose_stamped(frame.gt_pose, stamp, "odom"),
    }


class Graph(NodeGraph):
    """A mapper node and a feeder node (keyframe publishers, output recorders) on one executor."""

    spin_timeout = 30.0

    def __init__(self, ctx: Context, record: bool = True, **params):
        overrides = [Parameter(k, value=v) for k, v in params.items()]
        self.mapper = MapperNode(context=ctx, parameter_overrides=overrides)
        super().__init__(ctx, self.mapper)
        qos = QoSProfile(depth=10)  # reliable, as the tracker's keyframe publishers
        self.pubs = {
            "color": self.feeder.create_publisher(Image, "keyframe/color", qos),
            "depth": self.feeder.create_publisher(Image, "keyframe/depth", qos),
            "camera_info": self.feeder.create_publisher(CameraInfo, "keyframe/camera_info", qos),
            "pose": self.feeder.create_publisher(conv.PoseStamped, "keyframe/pose", qos),
        }
        self.received = defaultdict(list)
        self.subs = [self.subscribe(self.feeder, self.received)] if record else []  # record: the map outputs

    @staticmethod
    def subscribe(node, received):
        return {name: node.create_subscription(kind, name, lambda m, name=name: received[name].append(m), RECORDER_QOS)
                for name, kind in OUTPUTS.items()}

    def wait_matched(self) -> None:
        self.spin_until(lambda: all(p.get_subscription_count() for p in self.pubs.values())
                        and all(s.get_publisher_count() for s in self.subs[0].values())
                        and self.mapper._mesh_pub.get_subscription_count()
                        and self.mapper._cloud_pub.get_subscription_count(), "publishers and subscriptions to match")

    def publish(self, frame, stamp_ns: int, parts=("camera_info", "color", "depth", "pose"), **replace) -> None:
        """One keyframe as the tracker sends it (see keyframe_messages)."""
        messages = {**keyframe_messages(frame, stamp_ns), **replace}
        before = dict(self.mapper.counters)
        for name in parts:
            self.pubs[name].publish(messages[name])
        self.spin_until(lambda: all(self.mapper.counters[k] > before[k] for k in parts), "the mapper to receive")

@pytest.fixture
def graphs(context, quick_yaml):
    made = []

    def make(**params):
        base = {"dataset_config": "synthetic", "device": "cpu", "config_files": [quick_yaml], "voxel": 0.1,
                "mesh_period_s": 0.1, "cloud_period_s": 0.1}
        if not context.ok():
            rclpy.init(context=context)
        made.append(Graph(context, **{**base, **params}))
        return made[-1]

    yield make
    for graph in made:
        graph.close()


def test_maps_keyframes_into_latched_mesh_and_cloud_on_the_surfaces(graphs, room, tmp_path):
    save_dir = tmp_path / "map"
    save_dir.mkdir()
    for name in ("mesh.ply", "keyframe_trajectory.txt"):  # an earlier run's map, from 2023-11-14
        (save_dir / name).write_text("earlier run")
        os.utime(save_dir / name, (EARLIER, EARLIER))
    graph = graphs(save_dir=str(save_dir))
    graph.wait_matched()
    t0 = start_ns()
    for k, i in enumerate(KEYFRAMES):
        graph.publish(room[i], t0 + k * 166_666_667)
    last_ns = t0 + 2 * 166_666_667
    got = graph.received
    graph.spin_until(lambda: graph.mapper.counters["keyframes"] == 3 and got["mesh"] and got["cloud"]
                     and conv.stamp_to_ns(got["cloud"][-1].header.stamp) == last_ns
                     and conv.stamp_to_ns(got["mesh"][-1].markers[0].header.stamp) == last_ns
                     and conv.stamp_to_ns(got["map_to_odom"][-1].header.stamp) == last_ns, "the map of three keyframes")

    markers = got["mesh"][-1].markers
    assert markers and all(m.type == Marker.TRIANGLE_LIST and m.header.frame_id == "map" for m in markers)
    assert all(len(m.points) % 3 == 0 and len(m.colors) == len(m.points) for m in markers)
    truth, _ = trimesh.sample.sample_surface(trimesh.load(room.mesh_path, process=False), 200_000, seed=0)
    surface = cKDTree(truth)
    corners = np.array([[p.x, p.y, p.z] for p in markers[0].points])
    assert np.median(surface.query(corners)[0]) < 0.05

    cloud = got["cloud"][-1]
    assert cloud.header.frame_id == "map"
    points, _ = conv.read_point_cloud2(cloud)
    assert len(points) > 1000
    assert np.percentile(surface.query(points)[0], 90) < 0.03

    transform = got["map_to_odom"][-1]
    assert (transform.header.frame_id, transform.child_frame_id) == ("map", "odom")
    assert conv.stamp_to_ns(transform.header.stamp) == last_ns
    shift = transform.transform.translation
    assert np.linalg.norm([shift.x, shift.y, shift.z]) < 0.02  # ground-truth poses barely move
    # It is bundle adjustment's correction (refined @ inverse of as tracked), not a placeholder:
    # the newest message gives the builder's (which may still be adjusting: the next is on its way).
    def entries(t):
        return np.array([t.translation.x, t.translation.y, t.translation.z, t.rotation.x, t.rotation.y,
                         t.rotation.z, t.rotation.w])

    def published_is_current() -> bool:
        correction = graph.mapper.builder.correction()
        expected = conv.transform_stamped(correction, got["map_to_odom"][-1].header.stamp, "map", "odom")
        return np.abs(entries(got["map_to_odom"][-1].transform) - entries(expected.transform)).max() < 1e-5

    graph.spin_until(published_is_current, "map_to_odom to carry the builder's correction")
    assert np.abs(graph.mapper.builder.correction() - np.eye(4)).max() > 1e-5  # the poses did move a little

    # Latched: reliable and transient local as the graph sees the publishers, so a subscriber
    # that joins now still gets the newest mesh and cloud.
    for topic in ("/mesh", "/cloud", "/map_to_odom"):
        (info,) = graph.feeder.get_publishers_info_by_topic(topic)
        assert (info.qos_profile.reliability, info.qos_profile.durability) == \
            (ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL), topic
    late = defaultdict(list)
    listener = rclpy.create_node("late", context=graph.feeder.context)
    Graph.subscribe(listener, late)
    graph.executor.add_node(listener)
    graph.spin_until(lambda: late["mesh"] and late["cloud"] and late["map_to_odom"], "latched outputs")
    assert len(late["mesh"][0].markers) == len(markers) and late["cloud"][0].width == cloud.width
    graph.executor.remove_node(listener)
    listener.destroy_node()

    response = graph.call("save_mesh")
    assert response.success, response.message
    path = save_dir / "mesh.ply"
    assert str(path) in response.message and len(read_mesh(path).faces) > 100
    response = graph.call("save_cloud")
    assert response.success and str(save_dir / "cloud.ply") in response.message
    assert len(trimesh.load(save_dir / "cloud.ply").vertices) == len(points)

    # A reset ends the map: it is kept as segment 1 before it is discarded.
    assert graph.call("reset").success
    graph.spin_until(lambda: graph.mapper.builder.keyframe_poses() == {}, "the worker to reset the map")
    stamps, poses = read_tum_trajectory(save_dir / "keyframe_trajectory.segment1.txt")
    assert len(stamps) == 3 and stamps[-1] == pytest.approx(last_ns / 1e9)
    np.testing.assert_allclose(poses[:, :3, 3], [room[i].gt_pose[:3, 3] for i in KEYFRAMES], atol=0.02)
    assert len(read_mesh(save_dir / "mesh.segment1.ply").faces) > 100

    # The next keyframe starts a new map, which shutdown saves under the plain names.
    graph.publish(room[KEYFRAMES[-1]], last_ns + 166_666_667)
    graph.spin_until(lambda: len(graph.mapper.builder.keyframe_poses()) == 1, "the new map's first keyframe")
    graph.close()  # shutdown: mesh and keyframe trajectory into save_dir
    stamps, poses = read_tum_trajectory(save_dir / "keyframe_trajectory.txt")
    assert stamps.tolist() == pytest.approx([(last_ns + 166_666_667) / 1e9])
    np.testing.assert_allclose(poses[0, :3, 3], room[KEYFRAMES[-1]].gt_pose[:3, 3], atol=0.02)
    assert len(read_mesh(save_dir / "mesh.ply").faces) > 100
    assert not (save_dir / "mesh.segment2.ply").exists()
    assert set(graph.mapper.warnings) <= {"no_sync"}, graph.mapper.last_warnings
    # The earlier run's files were kept aside (by their time) before this run first wrote them.
    earlier = time.strftime("%Y%m%d-%H%M%S", time.localtime(EARLIER))
    assert {p.name for p in save_dir.iterdir()} == {
        "mesh.ply", "cloud.ply", "keyframe_trajectory.txt", "mesh.segment1.ply", "keyframe_trajectory.segment1.txt",
        f"mesh.{earlier}.ply", f"keyframe_trajectory.{earlier}.txt"}
    assert (save_dir / f"mesh.{earlier}.ply").read_text() == "earlier run"


def test_the_map_is_published_only_while_subscribed_and_only_when_it_changed(graphs, room):
    """No subscriber: the map is built, but neither mesh nor cloud is made or published (work
    nobody would see). A subscriber joins: the mesh and cloud come within a period; then,
    with no new keyframe, none again however many periods pass."""
    graph = graphs(record=False)
    graph.spin_until(lambda: all(p.get_subscription_count() for p in graph.pubs.values()), "the keyframe inputs")
    t0 = start_ns()
    for k, i in enumerate(KEYFRAMES):
        graph.publish(room[i], t0 + k * 166_666_667)
    counters = graph.mapper.counters
    graph.spin_until(lambda: counters["keyframes"] == 3, "three keyframes mapped")
    graph.spin_for(1.0)  # ten mesh and cloud periods
    assert counters["mesh_published"] == counters["cloud_published"] == 0
    late = defaultdict(list)
    listener = rclpy.create_node("viewer", context=graph.feeder.context)
    Graph.subscribe(listener, late)
    graph.executor.add_node(listener)
    try:
        graph.spin_until(lambda: late["mesh"] and late["cloud"], "the mesh and cloud for the new subscriber")
        published = (counters["mesh_published"], counters["cloud_published"])
        assert published == (1, 1)
        graph.spin_for(1.0)
        assert (counters["mesh_published"], counters["cloud_published"]) == published  # unchanged map
        graph.publish(room[3], t0 + 3 * 166_666_667)  # a new keyframe: published again
        graph.spin_until(lambda: counters["mesh_published"] > published[0] and counters["cloud_published"] > published[1],
                         "the changed map")
    finally:
        graph.executor.remove_node(listener)
        listener.destroy_node()


def test_a_changing_map_is_published_at_most_once_a_period(graphs, room):
    """Keyframes back to back change the map several times a second: the mesh and the cloud
    still go out at most once per mesh_period_s / cloud_period_s (1 s here), and more than once."""
    graph = graphs(mesh_period_s=1.0, cloud_period_s=1.0)
    graph.wait_matched()
    counters = graph.mapper.counters
    published = {"mesh": [], "cloud": []}  # when each publication was counted

    def note() -> bool:
        for what, times in published.items():
            times.extend([time.monotonic()] * (counters[f"{what}_published"] - len(times)))
        return False

    t0 = start_ns()
    for k, i in enumerate(KEYFRAMES):
        graph.publish(room[i], t0 + k * 166_666_667)
        graph.spin_until(lambda k=k: note() or counters["keyframes"] == k + 1, "the keyframe mapped")
    end = time.monotonic() + 2.5
    graph.spin_until(lambda: note() or time.monotonic() > end, "two and a half seconds more")
    for what, times in published.items():
        assert len(times) >= 2, (what, times)
        assert min(np.diff(times)) > 0.9, (what, np.diff(times))


def test_the_map_is_saved_while_it_changes_so_a_killed_mapper_keeps_it(graphs, room, tmp_path):
    save_dir = tmp_path / "map"
    graph = graphs(save_dir=str(save_dir), save_period_s=0.001)  # after every change
    graph.wait_matched()
    t0 = start_ns()
    trajectory, mesh = save_dir / "keyframe_trajectory.txt", save_dir / "mesh.ply"

    def saved_keyframes() -> int:
        return len(read_tum_trajectory(trajectory)[0]) if trajectory.exists() else 0

    for k, i in enumerate(KEYFRAMES[:2]):
        graph.publish(room[i], t0 + k * 166_666_667)
        graph.spin_until(lambda k=k: saved_keyframes() == k + 1 and mesh.exists(), f"keyframe {k} saved")
    # No shutdown yet: both keyframes at their poses, and a mesh on the room's surfaces.
    stamps, poses = read_tum_trajectory(trajectory)
    np.testing.assert_allclose(stamps, (t0 + np.arange(2) * 166_666_667) / 1e9, atol=1e-6)
    np.testing.assert_allclose(poses[:, :3, 3], [room[i].gt_pose[:3, 3] for i in KEYFRAMES[:2]], atol=0.02)
    surface = cKDTree(trimesh.sample.sample_surface(trimesh.load(room.mesh_path, process=False), 100_000, seed=0)[0])
    assert np.median(surface.query(read_mesh(mesh).vertices)[0]) < 0.05

    # A reset: the map becomes segment 1, and the plain names wait for the next map.
    assert graph.call("reset").success
    graph.spin_until(lambda: (save_dir / "keyframe_trajectory.segment1.txt").exists() and not trajectory.exists()
                     and not mesh.exists(), "the ended map kept as segment 1")
    assert len(read_tum_trajectory(save_dir / "keyframe_trajectory.segment1.txt")[0]) == 2
    graph.publish(room[KEYFRAMES[2]], t0 + 2 * 166_666_667)
    graph.spin_until(lambda: saved_keyframes() == 1, "the next map saved")
    assert read_tum_trajectory(trajectory)[0][0] == pytest.approx((t0 + 2 * 166_666_667) / 1e9)


def test_bad_keyframes_warn_and_reset_publishes_deleteall(graphs, room):
    graph = graphs(sync_warning_s=0.2)
    graph.wait_matched()
    node, t0 = graph.mapper, start_ns()
    frame = room[0]

    bad = conv.rgb_image(frame.color, conv.ns_to_stamp(t0), "camera")
    bad.encoding = "yuv422"
    graph.publish(frame, t0, color=bad)
    graph.spin_until(lambda: "color" in node.last_warnings, "the encoding warning")
    assert "yuv422" in node.last_warnings["color"]

    small = room[5].depth[:30, :40]
    graph.publish(frame, t0 + 1000, depth=conv.depth_image(small, conv.ns_to_stamp(t0 + 1000), "camera", "32FC1"))
    graph.spin_until(lambda: "size" in node.last_warnings, "the size warning")
    assert "80x60" in node.last_warnings["size"] and "40x30" in node.last_warnings["size"]

    graph.publish(frame, t0 + 2000, parts=("color", "depth", "pose"))  # no camera_info
    graph.spin_until(lambda: "no_sync" in node.last_warnings, "the missing camera_info warning")
    assert "keyframe/camera_info" in node.last_warnings["no_sync"]
    assert node.counters["keyframes"] == 0 and node.counters["invalid"] == 2

    graph.publish(frame, t0 + 3000)  # the next good keyframe is mapped
    graph.spin_until(lambda: node.counters["keyframes"] == 1 and graph.received["mesh"], "a good keyframe's mesh")
    np.testing.assert_allclose(conv.pose_matrix(conv.pose_stamped(frame.gt_pose, conv.ns_to_stamp(0), "odom")),
                               frame.gt_pose, atol=1e-9)

    response = graph.call("save_mesh")
    assert not response.success and "save_dir" in response.message

    # A mesh of fewer markers than the last one: DELETEALL first, so RViz drops the stale chunks.
    def fake_mesh(n_faces):
        rng = np.random.default_rng(n_faces)
        vertices = rng.uniform(-1, 1, (100, 3))
        mesh = trimesh.Trimesh(vertices, rng.integers(0, 100, (n_faces, 3)), process=False)
        mesh.visual.vertex_colors = np.full((100, 4), 200, np.uint8)
        return lambda voxel=None: mesh

    builder = node.builder
    for n_faces, chunks in ((45_000, 3), (10, 1)):
        count = len(graph.received["mesh"])
        builder.mesh = fake_mesh(n_faces)
        builder.version += 1
        graph.spin_until(lambda count=count, chunks=chunks: len(graph.received["mesh"]) > count
                         and len(graph.received["mesh"][-1].markers) == chunks
                         and graph.received["mesh"][-1].markers[0].action == Marker.ADD, f"a mesh of {chunks} markers")
    actions = [[m.action for m in array.markers] for array in graph.received["mesh"][count:]]
    assert actions == [[Marker.DELETEALL], [Marker.ADD]]
    del builder.mesh

    count = len(graph.received["mesh"])
    response = graph.call("reset")
    assert response.success
    graph.spin_until(lambda: len(graph.received["mesh"]) > count and graph.received["cloud"]
                     and graph.received["cloud"][-1].width == 0, "DELETEALL and an empty cloud")
    assert [m.action for m in graph.received["mesh"][count].markers] == [Marker.DELETEALL]
    graph.spin_until(lambda: node.builder.keyframe_poses() == {}, "the worker to reset the map")
    assert node.counters["resets"] == 1


def test_keyframes_are_mapped_while_a_mesh_is_extracted_and_the_stats_line_says_so(graphs, room):
    graph = graphs(stats_period_s=0.0)  # no timer: the test asks for the stats line itself
    graph.wait_matched()
    node, t0 = graph.mapper, start_ns()
    graph.publish(room[KEYFRAMES[0]], t0)
    graph.spin_until(lambda: node.counters["keyframes"] == 1 and graph.received["mesh"], "the first mesh")

    # The next extraction is held until released: marching cubes on a big map, in slow motion.
    entered, release = threading.Event(), threading.Event()
    extract = node.builder.mesh

    def held_mesh(voxel=None):
        entered.set()
        release.wait(60)
        return extract(voxel)

    node.builder.mesh = held_mesh
    graph.publish(room[KEYFRAMES[1]], t0 + 166_666_667)
    graph.spin_until(entered.is_set, "the second keyframe's mesh to be extracted")
    held_from = time.monotonic()
    last_ns = t0 + 2 * 166_666_667
    graph.publish(room[KEYFRAMES[2]], last_ns)
    graph.spin_until(lambda: node.counters["keyframes"] == 3, "the third keyframe mapped while the mesh is held")
    time.sleep(0.2)
    release.set()
    held_s = time.monotonic() - held_from
    graph.spin_until(lambda: conv.stamp_to_ns(graph.received["mesh"][-1].markers[0].header.stamp) == last_ns,
                     "the mesh of the third keyframe")
    del node.builder.mesh

    lines = stats_lines(node)
    assert len(lines) == 1 and lines[0].startswith("3 keyframes mapped in the last"), lines
    assert "of 3 received" in lines[0] and "backlog 0, dropped 0" in lines[0], lines[0]
    assert "; 2 bundle adjustments (" in lines[0], lines[0]  # the first keyframe is a fit, not one
    published = int(re.search(r"published: mesh (\d+)", lines[0]).group(1))
    assert published == node.counters["mesh_published"] >= 3, lines[0]
    longest = float(re.search(r"mesh \d+ \(extraction [\d.]+ s \(max ([\d.]+)\)", lines[0]).group(1))
    assert longest >= held_s - 0.01, (lines[0], held_s)
    assert stats_lines(node) == []  # nothing new since: no line


def test_a_mesh_extracted_before_a_reset_is_not_published_after_it(graphs, room):
    graph = graphs()
    graph.wait_matched()
    node, t0 = graph.mapper, start_ns()
    graph.publish(room[0], t0)
    graph.spin_until(lambda: node.counters["keyframes"] == 1 and graph.received["mesh"], "the first mesh")

    # The next mesh is extracted from the old map, then held until the reset has been applied.
    entered, release = threading.Event(), threading.Event()
    builder = node.builder
    extract = builder.mesh

    def held_mesh(voxel=None):
        mesh = extract(voxel)
        entered.set()
        release.wait(60)
        return mesh

    builder.mesh = held_mesh
    graph.publish(room[5], t0 + 1000)
    graph.spin_until(entered.is_set, "a mesh of the two-keyframe map")
    published = node.counters["mesh_published"]
    assert graph.call("reset").success
    graph.spin_until(lambda: builder.keyframe_poses() == {} and builder.generation == 2, "the reset applied")
    release.set()
    graph.spin_for(0.5)
    del builder.mesh
    assert node.counters["mesh_published"] == published  # the old map's mesh was dropped
    assert [m.action for m in graph.received["mesh"][-1].markers] == [Marker.DELETEALL]

    graph.publish(room[10], t0 + 2000)  # the next map is published as usual
    graph.spin_until(lambda: graph.received["mesh"][-1].markers[-1].action == Marker.ADD
                     and conv.stamp_to_ns(graph.received["mesh"][-1].markers[-1].header.stamp) == t0 + 2000,
                     "the new map's mesh")


def test_meshing_runs_on_one_intra_op_thread_and_leaves_the_other_threads_theirs(graphs):
    before = torch.get_num_threads()
    graph = graphs()
    node, seen = graph.mapper, []
    step = node._publish_step
    node._publish_step = lambda: (seen.append(torch.get_num_threads()), step())
    graph.spin_until(lambda: seen, "a step of the publishing thread")
    del node._publish_step
    assert seen[0] == 1
    assert torch.get_num_threads() == before  # per thread: bundle adjustment and tracking keep theirs


def test_backlog_overflow_drops_the_oldest_keyframe_with_a_warning(graphs, room):
    graph = graphs(max_backlog=1, mesh_period_s=0.0, cloud_period_s=0.0)
    graph.wait_matched()
    t0 = start_ns()
    for k, i in enumerate(KEYFRAMES):  # the first keyframe's fit takes a while: two wait, one is dropped
        graph.publish(room[i], t0 + k * 1000)
    node = graph.mapper
    graph.spin_until(lambda: node.counters["keyframes"] + node.counters["dropped_backlog"] == 3, "the keyframes")
    assert node.counters["dropped_backlog"] == 1 and "max_backlog = 1" in node.last_warnings["backlog"]
    stamps, _ = node.builder.keyframe_trajectory()  # the first (mapping) and the newest; the middle one dropped
    np.testing.assert_allclose(stamps, [t0 / 1e9, (t0 + 2000) / 1e9], rtol=0, atol=1e-6)
    assert graph.received["mesh"] == [] and graph.received["cloud"] == []  # periods 0: never published


def test_diagnostics_say_what_the_mapper_does_and_what_is_wrong(graphs, room):
    """/diagnostics: OK while waiting and mapping, WARN for a rejected, dropped or incomplete keyframe."""
    graph = graphs(diagnostics_period_s=0.1, max_backlog=1, cloud_period_s=0.0)
    diag = DiagnosticsRecorder(graph, "mapper: mapping")
    graph.wait_matched()
    node, t0 = graph.mapper, start_ns()
    first = diag.wait_for(lambda s: True, "the first")
    assert level_of(first) == 0 and first.message.startswith("waiting for keyframes on /keyframe/color"), first.message
    assert values(first)["keyframes in the map"] == "0" and values(first)["age of the published mesh s"] == "-"

    bad = conv.rgb_image(room[0].color, conv.ns_to_stamp(t0), "camera")
    bad.encoding = "yuv422"
    graph.publish(room[0], t0, color=bad)
    status = diag.wait_for(lambda s: "rejected" in s.message, "a rejected keyframe")
    assert level_of(status) == 1 and "1 keyframes rejected" in status.message and "yuv422" in status.message

    for k, i in enumerate(KEYFRAMES):  # faster than the first keyframe's fit: one or two are dropped
        graph.publish(room[i], t0 + (k + 1) * 1000)
    status = diag.wait_for(lambda s: "behind" in s.message, "a dropped keyframe")
    assert level_of(status) == 1 and "keyframes dropped for the backlog" in status.message, status.message
    graph.spin_until(lambda: node.counters["keyframes"] + node.counters["dropped_backlog"] == 3, "the keyframes")
    mapped = node.counters["keyframes"]
    status = diag.wait_for(lambda s: values(s)["keyframes in the map"] == values(s)["keyframes mapped"] == str(mapped),
                           "the map of the keyframes")  # a keyframe is in the map before its adjustment ends
    assert level_of(status) == 0 and status.message.startswith(f"map of {mapped} keyframes"), status.message
    assert first.hardware_id == "" and status.hardware_id == "camera"  # the keyframes' camera frame
    assert [values(status)[k] for k in ("keyframes mapped", "keyframes received", "keyframes dropped")] == [
        str(mapped), "4", str(3 - mapped)]
    status = diag.wait_for(lambda s: values(s)["meshes published"] != "0", "a mesh")
    age = float(values(status)["age of the published mesh s"])
    assert 0 < age < 30, age  # the stamps follow the wall clock

    assert node.set_parameters([Parameter("sync_warning_s", value=0.2)])[0].successful
    graph.publish(room[0], t0 + 9000, parts=("color", "depth", "pose"))  # no camera_info
    status = diag.wait_for(lambda s: "incomplete" in s.message, "an incomplete keyframe")
    assert level_of(status) == 1 and "missing /keyframe/camera_info" in status.message, status.message
    assert node.counters["errors"] == 0


def test_marker_chunks_match_the_serialised_markers():
    assert [marker_chunks(n) for n in (0, 1, 19999, 20000, 40000)] == [0, 1, 1, 2, 3]


def test_parameters_file_remapping_and_unknown_parameters(context, tmp_path):
    overrides = tmp_path / "mine.yaml"
    overrides.write_text(yaml.safe_dump({"mapper": {"ros__parameters": {
        "device": "cpu", "map_frame": "world", "voxel": 0.05, "ba_every": 2}}}))
    rclpy.init(context=context, args=["--ros-args", "--params-file", str(ROOT / "config" / "mapper.yaml"),
                                      "--params-file", str(overrides), "-r", "keyframe/pose:=/kf/pose"])
    node = MapperNode(context=context)
    try:
        assert node.topics["pose"] == "/kf/pose" and node.topics["color"] == "/keyframe/color"
        assert (node.params["map_frame"], node.params["voxel"], node.params["ba_every"]) == ("world", 0.05, 2)
        assert node.cfg.device == "cpu"
        for spec in MAPPER_SPECS:
            if spec.name not in ("device", "map_frame", "voxel", "ba_every"):
                assert node.params[spec.name] == ([] if spec.type_name == "string array" else spec.default)
    finally:
        node.destroy_node()
    with pytest.raises(ParameterError, match="unknown parameter profile"):
        MapperNode(context=context, parameter_overrides=[Parameter("profile", value="hybrid")])
    with pytest.raises(ParameterError, match="parameter 'voxel': must be a double"):
        MapperNode(context=context, parameter_overrides=[Parameter("voxel", value=1)])
    # Outputs that could not be written are refused at startup, not lost at shutdown.
    with pytest.raises(ParameterError, match=f"parameter 'save_dir': cannot save into {__file__}/map: "
                       f"{__file__} is not a folder"):
        MapperNode(context=context, parameter_overrides=[Parameter("save_dir", value=f"{__file__}/map")])


def test_shipped_params_file_lists_every_parameter_with_a_comment():
    check_params_file(ROOT / "config" / "mapper.yaml", "mapper", MAPPER_SPECS)


def test_module_entry_point_exits_cleanly(tmp_path):
    """``python -m hero_slam_ros.mapper``: a bad parameter exits 2 with one line; Ctrl-C exits 0."""
    command = [sys.executable, "-m", "hero_slam_ros.mapper", "--ros-args", "-p", "device:=cpu"]
    good = subprocess.Popen([*command, "-p", f"save_dir:={tmp_path}"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    bad = subprocess.run([*command, "-p", "ba_every:=0"], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, timeout=60)
    _, out = interrupt_when_ready(good, "mapped on cpu")
    assert bad.returncode == 2 and "parameter 'ba_every'" in bad.stdout and "Traceback" not in bad.stdout, bad.stdout
    assert good.returncode == 0 and "Traceback" not in out, out
    assert list(tmp_path.iterdir()) == []  # no keyframes: nothing to save


def thread_niceness(pid: int) -> list[int]:
    """The niceness of each thread of process ``pid`` (field 19 of /proc/PID/task/TID/stat); a
    thread that ends while they are read is left out."""
    niceness = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            stat = (task / "stat").read_text()
        except (FileNotFoundError, ProcessLookupError):  # listed, then ended
            continue
        niceness.append(int(stat.rsplit(")", 1)[1].split()[16]))
    return niceness


def autogroup_nice(pid: int) -> int | None:
    """The niceness of process ``pid``'s autogroup (its session's scheduling group): "/autogroup-8 nice 0";
    None for the root group, whose file is empty (a process in init's session, as under a CI runner)."""
    fields = Path(f"/proc/{pid}/autogroup").read_text().split()
    return int(fields[-1]) if fields else None


def autogroup_scheduling() -> bool:
    """Whether Linux schedules sessions as autogroups here: switched on, and this process in the
    root group of the cpu controller (a cpu cgroup of v1 or v2 overrides autogroups)."""
    switch = Path("/proc/sys/kernel/sched_autogroup_enabled")
    cgroups = cpu_priority._cgroup_paths()
    return (switch.is_file() and switch.read_text().strip() == "1" and cgroups.get("cpu", "/") == "/"
            and cpu_priority._cpu_cgroup_v2(cgroups.get("", "/")) is None)


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="per-thread niceness is read from Linux's /proc")
def test_the_executable_runs_every_thread_at_the_niceness_parameter(graphs):
    """The mapper process gives way to a tracker on the same CPU: all its threads (DDS's, the
    workers', the main one) at the niceness parameter; a MapperNode built in a host process (the
    tests') leaves that process's threads alone. Its session holds another process here (a
    tracker started beside it would be one): the session's scheduling group is left alone."""
    host = set(thread_niceness(os.getpid()))
    graphs(niceness=12)  # in-process: the parameter is the executable's
    assert set(thread_niceness(os.getpid())) == host
    session_nice = autogroup_nice(os.getpid()) if autogroup_scheduling() else None
    autogroups = session_nice is not None  # in an autogroup of its own session
    sibling = subprocess.Popen(["sleep", "120"])  # in this session, not an ancestor of the mapper
    seen: list[int] = []
    session_seen: list[int | None] = []

    def look() -> None:
        seen.extend(thread_niceness(mapper.pid))
        session_seen.append(autogroup_nice(os.getpid()) if autogroups else None)

    try:
        command = [sys.executable, "-m", "hero_slam_ros.mapper", "--ros-args", "-p", "device:=cpu", "-p", "niceness:=7"]
        mapper = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        _, out = interrupt_when_ready(mapper, "left at niceness" if autogroups and session_nice < 7 else
                                      "running at CPU niceness 7", before=look)
    finally:
        sibling.kill()
        sibling.wait()
    assert mapper.returncode == 0 and "Traceback" not in out, out
    assert len(seen) >= 4 and set(seen) == {7}, seen  # rclpy's and DDS's threads, the mapping and publishing ones
    assert session_seen == [session_nice]  # while the mapper ran
    if autogroups and session_nice < 7:
        assert "holds other processes" in out, out


@pytest.mark.skipif(not autogroup_scheduling(), reason="Linux schedules no autogroups here (sessions are not "
                    "weighed alike: the niceness alone orders the processes)")
def test_a_mapper_alone_in_its_session_lowers_the_session_until_it_exits():
    """Started from a terminal of its own (a new session whose shell waits for it), the mapper's
    whole session gives way, since Linux weighs sessions alike; on exit the shell gets its
    niceness back."""
    script = (f"{sys.executable} -m hero_slam_ros.mapper --ros-args -p device:=cpu -p niceness:=7; "
              "cat /proc/self/autogroup")
    shell = subprocess.Popen(["bash", "-c", script], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True, start_new_session=True)
    seen: list[int] = []
    _, out = interrupt_when_ready(shell, "at niceness 7 too", before=lambda: seen.append(autogroup_nice(shell.pid)),
                                  group=True)
    assert shell.returncode == 0 and "Traceback" not in out, out
    assert seen == [7]  # the shell's session, while the mapper runs
    assert re.fullmatch(r"/autogroup-\d+ nice 0", out.rstrip().splitlines()[-1]), out  # after it: given back


@pytest.mark.skipif(not autogroup_scheduling(), reason="Linux schedules no autogroups here (sessions are not "
                    "weighed alike: the niceness alone orders the processes)")
def test_a_mapper_killed_outright_leaves_a_record_the_next_mapper_gives_the_niceness_back_by(tmp_path):
    """SIGKILL leaves the session raised (no restore); the next mapper in that session reads the
    killed one's record, gives the niceness back first, and on its own exit leaves the session as
    it was before either. The session's leader starts both and waits, spawning nothing else (a
    polling shell's `sleep` would be another process in the session, which is then left alone)."""
    launcher = textwrap.dedent(f"""
        import os, signal, subprocess, sys, time
        from pathlib import Path
        signal.signal(signal.SIGINT, lambda *_: None)  # the terminal's Ctrl-C is for the mapper
        mapper = [sys.executable, "-m", "hero_slam_ros.mapper", "--ros-args", "-p", "device:=cpu", "-p", "niceness:=7"]
        first = subprocess.Popen(mapper)
        # Recorded (the final name: pathlib's glob also matches the hidden file being written) and raised.
        while not (list(Path({str(tmp_path)!r}, "hero_slam").glob("session-priority-*.json"))
                   and Path("/proc/self/autogroup").read_text().split()[-1] == "7"):
            time.sleep(0.1)
        first.kill()
        first.wait()
        print("after the kill:", Path("/proc/self/autogroup").read_text().strip(), flush=True)
        subprocess.run(mapper)
        print("at the end:", Path("/proc/self/autogroup").read_text().strip(), flush=True)
    """)
    shell = subprocess.Popen([sys.executable, "-c", launcher], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, start_new_session=True,
                             env={**os.environ, "XDG_RUNTIME_DIR": str(tmp_path)})
    _, out = interrupt_when_ready(shell, "by a mapper that was killed", group=True)
    assert shell.returncode == 0 and "Traceback" not in out, out
    assert re.search(r"after the kill: /autogroup-\d+ nice 7", out), out  # what SIGKILL leaves
    assert re.search(r"was left at niceness 7 by a mapper that was killed \(pid \d+\): given back niceness 0", out)
    assert out.count("at niceness 7 too") == 2, out  # each mapper raised it
    assert re.search(r"at the end: /autogroup-\d+ nice 0", out), out
    assert list((tmp_path / "hero_slam").iterdir()) == []  # the second mapper's record went with it


@pytest.mark.slow
def test_ctrl_c_saves_the_map_of_a_mapper_process(context, room, quick_yaml, tmp_path):
    """The mapper executable in its own process, as a user runs it, fed three keyframes over the
    graph: Ctrl-C writes the mesh and the keyframe trajectory into save_dir and exits 0."""
    process = subprocess.Popen(
        [sys.executable, "-m", "hero_slam_ros.mapper", "--ros-args", "-p", "device:=cpu",
         "-p", "dataset_config:=synthetic", "-p", f"config_files:=[{quick_yaml}]", "-p", f"save_dir:={tmp_path}",
         "-p", "voxel:=0.1", "-p", "cloud_period_s:=0.1", "-p", "save_period_s:=0.0"],  # saved on Ctrl-C only
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rclpy.init(context=context)
    feeder = rclpy.create_node("feeder", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(feeder)
    qos = QoSProfile(depth=10)
    pubs = {name: feeder.create_publisher(kind, f"keyframe/{name}", qos) for name, kind in (
        ("camera_info", CameraInfo), ("color", Image), ("depth", Image), ("pose", conv.PoseStamped))}
    clouds = []
    feeder.create_subscription(PointCloud2, "cloud", clouds.append, RECORDER_QOS)

    def spin_until(condition, what, timeout=90.0):
        end = time.monotonic() + timeout
        while not condition():
            assert process.poll() is None, process.communicate()[0]
            assert time.monotonic() < end, f"timed out waiting for {what}"
            executor.spin_once(timeout_sec=0.05)

    try:
        spin_until(lambda: all(p.get_subscription_count() for p in pubs.values()), "the mapper's subscriptions")
        t0 = start_ns()
        for k, i in enumerate(KEYFRAMES):
            for name, message in keyframe_messages(room[i], t0 + k * 166_666_667).items():
                pubs[name].publish(message)
        last_ns = t0 + 2 * 166_666_667
        spin_until(lambda: clouds and conv.stamp_to_ns(clouds[-1].header.stamp) == last_ns, "the three keyframes' map")
        process.send_signal(signal.SIGINT)
        out, _ = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
        feeder.destroy_node()
    assert process.returncode == 0 and "Traceback" not in out, out
    stamps, poses = read_tum_trajectory(tmp_path / "keyframe_trajectory.txt")
    assert stamps.tolist() == pytest.approx([(t0 + k * 166_666_667) / 1e9 for k in range(3)])
    np.testing.assert_allclose(poses[:, :3, 3], [room[i].gt_pose[:3, 3] for i in KEYFRAMES], atol=0.02)
    assert len(read_mesh(tmp_path / "mesh.ply").faces) > 100


def test_maps_the_keyframes_of_a_tracker_node(context, tmp_path):
    """tracker -> keyframe/* -> mapper in one graph: the topics, encodings and stamps fit together."""
    root = generate_sequence(tmp_path / "room", n_frames=6, width=160, height=120, seed=0)
    frames = [SyntheticSequence(root)[i] for i in range(6)]
    rclpy.init(context=context)
    tracker = TrackerNode(context=context, parameter_overrides=[Parameter(k, value=v) for k, v in {
        "profile": "feature_metric", "device": "cpu", "qos": "reliable", "drop_backlog": False,
        "stats_period_s": 0.0}.items()])
    # No scene.bounds: the tracker's odom frame is not the room's frame, so the mapper estimates them.
    own = tmp_path / "own.yaml"
    own.write_text(yaml.safe_dump({"mapping": {"first_frame_iterations": 10, "iterations": 1, "n_rays": 256}}))
    graph = Graph(context, dataset_config="synthetic", device="cpu", config_files=[str(own)], voxel=0.1,
                  mesh_period_s=0.1, cloud_period_s=0.1)
    graph.executor.add_node(tracker)
    camera_pubs = {name: graph.feeder.create_publisher(kind, topic, QoSProfile(depth=10)) for name, kind, topic in (
        ("info", CameraInfo, "color/camera_info"), ("color", Image, "color/image"), ("depth", Image, "depth/image"))}
    try:
        graph.spin_until(lambda: all(p.get_subscription_count() for p in camera_pubs.values())
                         and all(p.get_subscription_count() for p in tracker._keyframe_pubs.values())
                         and graph.mapper._cloud_pub.get_subscription_count(), "the graph to match")
        t0 = start_ns()
        for k, frame in enumerate(frames + frames[-1:]):  # the last frame again: the tracker's last set waits
            stamp = conv.ns_to_stamp(t0 + k * 33_333_333)
            camera_pubs["info"].publish(conv.camera_info(frame.camera, stamp, "cam"))
            graph.spin_until(lambda k=k: tracker.counters["camera_info"] > k, "camera_info")
            camera_pubs["color"].publish(conv.rgb_image(frame.color, stamp, "cam"))
            camera_pubs["depth"].publish(conv.depth_image(frame.depth, stamp, "cam"))
            graph.spin_until(lambda k=k: tracker.counters["depth"] > k, "the frame")
        node = graph.mapper
        graph.spin_until(lambda: node.counters["keyframes"] == 2 and graph.received["cloud"]
                         and graph.received["cloud"][-1].width > 0
                         and conv.stamp_to_ns(graph.received["cloud"][-1].header.stamp) == t0 + 5 * 33_333_333,
                         "the tracker's two keyframes in the map")
        stamps, poses = node.builder.keyframe_trajectory()
        np.testing.assert_allclose(stamps, [t0 / 1e9, (t0 + 5 * 33_333_333) / 1e9], rtol=0, atol=1e-6)
        np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)  # the tracker starts at the identity
        truth = np.linalg.inv(frames[0].gt_pose) @ frames[5].gt_pose
        assert np.linalg.norm(poses[1][:3, 3] - truth[:3, 3]) < 0.03
        assert node.counters["invalid"] == 0 and not node.last_warnings, node.last_warnings
    finally:
        graph.executor.remove_node(tracker)
        tracker.destroy_node()
        graph.close()
