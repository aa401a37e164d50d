"""The tracker node in-process: synthetic frames in, odometry and keyframes out.

One rclpy Context per test, on a random domain limited to this host; a feeder node publishes
the synthetic generator's frames as a camera driver would and records every output. The
executor is spun from the test thread; the node's worker thread tracks and publishes.
"""

from __future__ import annotations

import itertools
import math
import os
import re
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
from collections import Counter, defaultdict
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, TransformStamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph import (
    DiagnosticsRecorder,
    NodeGraph,
    check_params_file,
    interrupt_when_ready,
    start_ns,
    stats_lines,
    values,
)
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header
from terminal import hang_up_after, start_in_terminal

from hero_slam_core.config import config_path
from hero_slam_core.datasets.synthetic import (
    DEPTH_SCALE,
    SyntheticSequence,
    generate_sequence,
    sense_color,
    sense_depth,
)
from hero_slam_core.datasets.synthetic_scene import make_scene, render_view
from hero_slam_core.errors import UserError
from hero_slam_core.geometry import PinholeCamera
from hero_slam_core.io import read_tum_trajectory, rvl
from hero_slam_core.slam import Slam
from hero_slam_ros import conversions as conv
from hero_slam_ros import tracker as tracker_module
from hero_slam_ros.diagnostics import WARN, level_of
from hero_slam_ros.parameters import ParameterError
from hero_slam_ros.runtime import EXECUTOR_VARIABLE, check_qos_overrides, make_executor
from hero_slam_ros.status import status_lines
from hero_slam_ros.tracker import TRACKER_SPECS, TrackerNode, stamp_age_text

pytestmark = pytest.mark.usefixtures("ros_domain")  # env set before any rclpy.init

ROOT = Path(__file__).resolve().parent.parent
PERIOD_NS = 33_333_333
# The tests' defaults: deterministic (every frame, reliable), quiet, CPU.
BASE = {"profile": "feature_metric", "device": "cpu", "qos": "reliable", "drop_backlog": False,
        "stats_period_s": 0.0}
OUTPUTS = {
    "odometry": Odometry, "pose": PoseStamped, "transform": TransformStamped, "path": PathMsg,
    "keyframe/color": Image, "keyframe/depth": Image, "keyframe/camera_info": CameraInfo,
    "keyframe/pose": PoseStamped,
}


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """11 frames at 320x240 (at 160x120 ORB's frame-to-frame error is about 2 cm: too coarse)."""
    root = generate_sequence(tmp_path_factory.mktemp("tracker") / "room", n_frames=11, width=320, height=240, seed=0)
    sequence = SyntheticSequence(root)
    return [sequence[i] for i in range(len(sequence))]


class Graph(NodeGraph):
    """A tracker node and a feeder node (camera publishers, output recorders) on one executor."""

    def __init__(self, ctx: Context, color_topic: str = "color/image", base=BASE, **params):
        overrides = [Parameter(k, value=v) for k, v in {**base, **params}.items()]
        self.tracker = TrackerNode(context=ctx, parameter_overrides=overrides)
        super().__init__(ctx, self.tracker)
        qos = QoSProfile(depth=10)  # reliable
        self.pubs = {
            "color": self.feeder.create_publisher(Image, color_topic, qos),
            "depth": self.feeder.create_publisher(Image, "depth/image", qos),
            "info": self.feeder.create_publisher(CameraInfo, "color/camera_info", qos),
        }
        self.received = defaultdict(list)
        self.subs = {
            name: self.feeder.create_subscription(kind, name, lambda msg, name=name: self.received[name].append(msg), qos)
            for name, kind in OUTPUTS.items()
        }
        self.published: list[int] = []  # colour stamps (ns) published

    def wait_matched(self, outputs=("odometry", "pose", "transform", "path")) -> None:
        """Both ends of every input and of ``outputs`` see each other (discovery is per end)."""
        node = self.tracker

        def matched(endpoints, topic, count):
            return any(e.topic_name == topic and count(e) for e in endpoints)

        self.spin_until(
            lambda: all(p.get_subscription_count() for p in self.pubs.values())
            and all(matched(node.subscriptions, t, lambda e: e.get_publisher_count()) for t in node.topics.values())
            and all(self.subs[name].get_publisher_count() for name in outputs)
            and all(matched(node.publishers, self.subs[name].topic_name, lambda e: e.get_subscription_count())
                    for name in outputs),
            "publishers and subscriptions to match",
        )

    def publish(self, frame, stamp_ns: int, depth_offset_ns: int = 0, color: Image | None = None,
                depth: Image | None = None, camera: PinholeCamera | None = None, info: bool = True,
                send_depth: bool = True) -> None:
        """One camera frame (colour, depth, camera_info); spins until the tracker received it."""
        stamp = conv.ns_to_stamp(stamp_ns)
        before = dict(self.tracker.counters)
        if info:  # received before the images: a set takes the latest camera_info (latched)
            self.pubs["info"].publish(conv.camera_info(camera or frame.camera, stamp, "camera_color_optical_frame"))
            self.spin_until(lambda: self.tracker.counters["camera_info"] > before["camera_info"], "camera_info")
        msg = color or conv.rgb_image(frame.color, stamp, "camera_color_optical_frame")
        msg.header.stamp = stamp
        self.pubs["color"].publish(msg)
        if send_depth:
            d = depth or conv.depth_image(frame.depth, conv.ns_to_stamp(stamp_ns + depth_offset_ns),
                                          "camera_depth_optical_frame")
            if depth is not None:
                d.header.stamp = conv.ns_to_stamp(stamp_ns + depth_offset_ns)
            self.pubs["depth"].publish(d)
        self.published.append(stamp_ns)
        expected = {"color": 1, "depth": int(send_depth), "camera_info": int(info)}
        self.spin_until(lambda: all(self.tracker.counters[k] >= before[k] + n for k, n in expected.items()),
                        "the tracker to receive a frame")

@pytest.fixture
def graphs(context):
    made = []

    def make(**params):
        if not context.ok():
            rclpy.init(context=context)
        made.append(Graph(context, **params))
        return made[-1]

    yield make
    for graph in made:
        graph.close()



def position(msg) -> np.ndarray:
    p = msg.pose.pose.position if isinstance(msg, Odometry) else msg.pose.position
    return np.array([p.x, p.y, p.z])


def errors_to_truth(odometry, frames) -> tuple[np.ndarray, np.ndarray]:
    """Each odometry position's distance from its frame's ground truth, relative to the first
    frame's (the node starts at the identity), and those true positions."""
    first = np.linalg.inv(frames[0].gt_pose)
    truth = np.array([(first @ f.gt_pose)[:3, 3] for f in frames])
    return np.linalg.norm(np.array([position(m) for m in odometry]) - truth, axis=1), truth


# ----------------------------------------------------------------------------- tracking


def test_tracks_jittered_frames_to_ground_truth_with_exact_stamps(graphs, room, tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    trajectory = tmp_path / "out" / "trajectory.txt"
    trajectory.parent.mkdir()
    trajectory.write_text("earlier run")
    os.utime(trajectory, (1_700_000_000, 1_700_000_000))
    graph = graphs(trajectory_path="~/out/trajectory.txt")  # as a launch file or -p passes it: unexpanded
    graph.wait_matched(tuple(OUTPUTS))
    rng = np.random.default_rng(0)
    t0 = start_ns()
    for k, frame in enumerate(room):  # depth up to 6 ms off the colour stamp, either way
        graph.publish(frame, t0 + k * PERIOD_NS + int(rng.integers(0, 1000)), int(rng.integers(-6_000_000, 6_000_000)))
    n = len(room) - 1  # the last set waits for a later message that could pair better
    graph.spin_until(lambda: all(len(graph.received[name]) == n for name in ("odometry", "pose", "transform", "path"))
                     and all(len(graph.received[name]) == 2 for name in OUTPUTS if name.startswith("keyframe/")),
                     "the outputs of every frame", timeout=30)
    graph.spin_for(0.1)  # and no more
    got = graph.received
    assert [len(got[name]) for name in ("odometry", "pose", "transform")] == [n, n, n]
    stamps = graph.published[:n]
    for name in ("odometry", "pose", "transform"):
        assert [conv.stamp_to_ns(m.header.stamp) for m in got[name]] == stamps, name
    assert all(m.header.frame_id == "odom" and m.child_frame_id == "camera_color_optical_frame"
               for m in got["odometry"])

    # Poses relative to the first frame's ground truth: the node starts at the identity.
    errors, truth = errors_to_truth(got["odometry"], room[:n])
    assert errors.max() < 0.02, errors
    assert np.linalg.norm(truth[-1]) > 0.05  # it moved (measured 11 cm)
    assert [m.pose.covariance[0] for m in got["odometry"]] == [conv.TRACKING_VARIANCE["ok"]] * n
    speeds = [np.linalg.norm([m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z])
              for m in got["odometry"]]
    assert speeds[0] == 0 and all(0.05 < s < 1.0 for s in speeds[1:])  # ~0.35 m/s

    path = got["path"][-1]
    assert len(path.poses) == n and conv.stamp_to_ns(path.header.stamp) == stamps[-1]

    # Keyframes 0 and 5: four topics, one stamp each, the tracker's pose, undistorted images.
    keyframe_stamps = [stamps[0], stamps[5]]
    for name in ("keyframe/color", "keyframe/depth", "keyframe/camera_info", "keyframe/pose"):
        assert [conv.stamp_to_ns(m.header.stamp) for m in got[name]] == keyframe_stamps, name
    assert got["keyframe/color"][1].encoding == "rgb8" and got["keyframe/depth"][1].encoding == "32FC1"
    depth, _ = conv.depth_to_metres(got["keyframe/depth"][1])
    np.testing.assert_allclose(depth, room[5].depth, atol=1e-3)  # 16UC1 on the way in: millimetres
    np.testing.assert_allclose(conv.image_to_rgb(got["keyframe/color"][1]), room[5].color, atol=0.5 / 255 + 1e-6)
    assert conv.camera_from_info(got["keyframe/camera_info"][0]) == room[0].camera
    np.testing.assert_allclose(position(got["keyframe/pose"][1]), position(got["pose"][5]))
    assert graph.tracker.counters["keyframes"] == 2
    lines = stats_lines(graph.tracker)  # no field in a feature_metric tracker: nothing is handed to mapping
    assert len(lines) == 1 and "frames/s tracked" in lines[0] and "mapping hand-off" not in lines[0], lines
    assert set(graph.tracker.warnings) <= {"no_sync"}  # which a slow discovery (> 5 s on a loaded machine) raises

    graph.close()  # destroy_node writes the trajectory
    times, poses = read_tum_trajectory(trajectory)
    np.testing.assert_allclose(times, np.array(stamps) / 1e9, atol=1e-6)
    np.testing.assert_allclose(poses[:, :3, 3], [position(m) for m in got["pose"]], atol=1e-6)
    # The earlier run's trajectory was kept aside (by its time) before this run's first write.
    earlier = trajectory.with_name(f"trajectory.{time.strftime('%Y%m%d-%H%M%S', time.localtime(1_700_000_000))}.txt")
    assert sorted(trajectory.parent.iterdir()) == sorted([trajectory, earlier]) and earlier.read_text() == "earlier run"


def test_frames_wider_than_the_target_are_binned_and_tracked_at_the_binned_size(graphs, room):
    """A camera streaming twice the room's size (640x480, each pixel of the 320x240 frames a 2x2
    block) and target_width 320: tracked binned 2x2, at the room's own camera, to ground truth;
    keyframes go to the mapper at the binned size."""
    big = room[0].camera.with_size(640, 480)
    frames = [replace(f, color=cv2.resize(f.color, (640, 480), interpolation=cv2.INTER_NEAREST),
                      depth=cv2.resize(f.depth, (640, 480), interpolation=cv2.INTER_NEAREST), camera=big)
              for f in room]
    graph = graphs(target_width=320)
    graph.wait_matched(tuple(OUTPUTS))
    t0 = start_ns()
    for k, frame in enumerate(frames):
        graph.publish(frame, t0 + k * PERIOD_NS)
    n = len(room) - 1
    graph.spin_until(lambda: len(graph.received["odometry"]) == n and len(graph.received["keyframe/pose"]) == 2,
                     "the outputs of every frame", timeout=30)
    errors, _ = errors_to_truth(graph.received["odometry"], room[:n])
    assert errors.max() < 0.02, errors
    assert conv.camera_from_info(graph.received["keyframe/camera_info"][0]) == room[0].camera  # binned intrinsics
    depth, _ = conv.depth_to_metres(graph.received["keyframe/depth"][1])
    np.testing.assert_allclose(depth, room[5].depth, atol=1e-3)  # each block one depth: its own
    colour = conv.image_to_rgb(graph.received["keyframe/color"][1])
    np.testing.assert_allclose(colour, room[5].color, atol=0.5 / 255 + 1e-6)  # each block one colour: its own


def test_an_image_too_thin_to_bin_is_warned_about_and_the_next_good_frame_is_tracked(graphs, room):
    """2000x2 with target_width 640 bins by 3: no row would be left. A warning naming it, then a
    good frame (another camera) is tracked."""
    thin_camera = PinholeCamera(500.0, 500.0, 999.5, 0.5, 2000, 2)
    thin = replace(room[0], color=np.zeros((2, 2000, 3), np.float32), depth=np.ones((2, 2000), np.float32),
                   camera=thin_camera)
    graph = graphs()
    graph.wait_matched()
    t0 = start_ns()
    graph.publish(thin, t0)
    graph.publish(thin, t0 + PERIOD_NS)  # the first set waits for a later message that could pair better
    graph.spin_until(lambda: graph.tracker.warnings["slam"] > 0, "a warning")
    assert "camera size must be positive, got 666x0" in graph.tracker.last_warnings["slam"]
    for k in range(2, 4):
        graph.publish(room[k - 2], t0 + k * PERIOD_NS)
    graph.spin_until(lambda: graph.tracker.counters["processed"] >= 1, "a good frame tracked")
    assert graph.tracker.last_result.state == "init"


def test_compressed_transport_tracks_png_colour_and_compressed_depth_to_ground_truth(context, room):
    """image_transport: compressed, with color/image remapped as a driver's topic: the tracker
    subscribes <remapped>/compressed and depth/image/compressedDepth (PNG colour as BGR, 16UC1
    millimetres behind compressedDepth's 12-byte header, PNG and RVL in turn) and tracks them as
    raw frames."""
    rclpy.init(context=context, args=["--ros-args", "-r", "color/image:=/camera/color/image_raw"])
    graph = Graph(context, image_transport="compressed")
    try:
        compressed_frames_tracked(graph, room)
    finally:
        graph.close()


def compressed_frames_tracked(graph: Graph, room) -> None:
    """The room's frames as image_transport's compressed publishers send them, tracked within 2 cm."""
    assert graph.tracker.topics["color"] == "/camera/color/image_raw/compressed"
    assert graph.tracker.topics["depth"] == "/depth/image/compressedDepth"
    qos = QoSProfile(depth=10)
    color_pub = graph.feeder.create_publisher(CompressedImage, "camera/color/image_raw/compressed", qos)
    depth_pub = graph.feeder.create_publisher(CompressedImage, "depth/image/compressedDepth", qos)
    graph.spin_until(lambda: color_pub.get_subscription_count() and depth_pub.get_subscription_count()
                     and graph.pubs["info"].get_subscription_count()
                     and graph.subs["odometry"].get_publisher_count(), "the compressed topics to match")
    t0 = start_ns()
    for k, frame in enumerate(room):
        stamp = conv.ns_to_stamp(t0 + k * PERIOD_NS)
        graph.pubs["info"].publish(conv.camera_info(frame.camera, stamp, "camera_color_optical_frame"))
        bgr = np.ascontiguousarray(np.rint(frame.color[..., ::-1] * 255).astype(np.uint8))
        mm = np.rint(frame.depth * 1000).astype(np.uint16)
        color_pub.publish(CompressedImage(header=Header(stamp=stamp), format="rgb8; png compressed bgr8",
                                          data=cv2.imencode(".png", bgr)[1].tobytes()))
        if k % 2:  # compressed_depth_image_transport's other format: width, height, then the RVL stream
            depth = CompressedImage(header=Header(stamp=stamp), format="16UC1; compressedDepth rvl",
                                    data=bytes(12) + struct.pack("<II", *mm.shape[::-1]) + rvl.encode(mm))
        else:
            depth = CompressedImage(header=Header(stamp=stamp), format="16UC1; compressedDepth png",
                                    data=bytes(12) + cv2.imencode(".png", mm)[1].tobytes())
        depth_pub.publish(depth)
        graph.spin_until(lambda: graph.tracker.counters["depth"] > k, "the tracker to receive a frame")
    n = len(room) - 1
    graph.spin_until(lambda: len(graph.received["odometry"]) == n, "the odometry of every frame", timeout=30)
    errors, _ = errors_to_truth(graph.received["odometry"], room[:n])
    assert errors.max() < 0.02, errors
    assert graph.tracker.counters["invalid"] == 0


def test_latency_from_the_image_stamp_covers_the_whole_path(graphs, room):
    graph = graphs()
    graph.wait_matched()
    assert all(math.isnan(v) for v in graph.tracker.latency_ms().values())  # nothing tracked yet
    for k in range(4):  # stamped with the wall clock as they are sent, as a live camera driver does
        graph.publish(room[k], time.time_ns())
    graph.spin_until(lambda: graph.tracker.counters["processed"] == 4, "four frames tracked")
    latency = graph.tracker.latency_ms()
    assert 0 < latency["sync_to_publish"] < latency["stamp_to_odometry"] < 5_000, latency


def test_the_stats_line_says_when_the_stamps_come_from_another_clock():
    """A bag replayed without /clock carries its recording's stamps: the stats line names that
    instead of printing a stamp-to-odometry of hundreds of billions of milliseconds."""
    assert stamp_age_text(42.4) == "42 ms" and stamp_age_text(-12.0) == "-12 ms"
    assert stamp_age_text(math.nan) == "- ms"
    recorded = (time.time_ns() - 1_305_031_102 * 10**9) / 1e6  # TUM fr1 xyz was recorded in May 2011
    text = stamp_age_text(recorded)
    years = recorded / 1000 / (365.25 * 86400)
    assert text.startswith(f"- (the image stamps are {years:.1f} years behind this node's clock: a bag played")
    assert "replay --clock with use_sim_time:=true" in text
    assert "2.0 h ahead of" in stamp_age_text(-2 * 3600e3) and "5.0 min behind" in stamp_age_text(5 * 60e3)


def test_the_trajectory_file_grows_while_tracking_so_a_killed_node_keeps_it(graphs, room, tmp_path):
    trajectory = tmp_path / "trajectory.txt"
    graph = graphs(trajectory_path=str(trajectory), trajectory_save_period_s=0.001)  # after every frame
    graph.wait_matched()
    t = start_ns()

    def track(k, path, rows):
        """Frame k tracked; its pose published and appended to ``path`` (then ``rows`` long)."""
        graph.publish(room[k], t + k * PERIOD_NS)
        graph.spin_until(lambda: len(graph.received["pose"]) == k + 1 and path.exists()
                         and path.read_text().count("\n") == rows + 1, f"frame {k} in {path.name}")

    def assert_holds(path, frames, poses_published):
        times, poses = read_tum_trajectory(path)
        np.testing.assert_allclose(times, (t + np.array(frames) * PERIOD_NS) / 1e9, atol=1e-6)
        np.testing.assert_allclose(poses[:, :3, 3], [position(m) for m in poses_published], atol=1e-6)
        assert path.read_text().count("#") == 1  # one header, then only poses

    for k in range(4):
        track(k, trajectory, k + 1)
    # No shutdown yet: the file already holds every pose, as published.
    assert_holds(trajectory, range(4), graph.received["pose"])

    # A reset: the ended trajectory is the first segment; the file starts again with the next one.
    assert graph.call("reset").success
    track(4, trajectory, 1)
    assert_holds(tmp_path / "trajectory.segment1.txt", range(4), graph.received["pose"][:4])
    assert_holds(trajectory, [4], graph.received["pose"][4:])

    # trajectory_path changed while running: the new file gets the whole trajectory, the old one goes.
    other = tmp_path / "elsewhere" / "trajectory.txt"
    assert graph.tracker.set_parameters([Parameter("trajectory_path", value=str(other))])[0].successful
    track(5, other, 2)
    assert_holds(other, [4, 5], graph.received["pose"][4:])
    assert not trajectory.exists()

    graph.close()  # shutdown rewrites it whole (atomically): the same poses
    assert_holds(other, [4, 5], graph.received["pose"][4:])


def test_a_segment_that_cannot_be_written_keeps_the_appended_poses(graphs, room, tmp_path, monkeypatch):
    """A full disk at a reset: the segment is the file appended while tracking, moved (no space needed)."""
    trajectory = tmp_path / "trajectory.txt"
    graph = graphs(trajectory_path=str(trajectory), trajectory_save_period_s=0.001)
    graph.wait_matched()
    t = start_ns()
    for k in range(3):
        graph.publish(room[k], t + k * PERIOD_NS)
        graph.spin_until(lambda k=k: trajectory.exists() and trajectory.read_text().count("\n") == k + 2,
                         f"frame {k} appended")

    def full_disk(path, *args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(tracker_module, "write_tum_trajectory", full_disk)
    assert graph.call("reset").success
    segment = tmp_path / "trajectory.segment1.txt"
    graph.spin_until(segment.exists, "the appended poses kept as segment 1")
    times, poses = read_tum_trajectory(segment)
    np.testing.assert_allclose(times, (t + np.arange(3) * PERIOD_NS) / 1e9, atol=1e-6)
    np.testing.assert_allclose(poses[:, :3, 3], [position(m) for m in graph.received["pose"][:3]], atol=1e-6)
    assert not trajectory.exists()


def test_services_reset_pause_resume(graphs, room, tmp_path):
    trajectory = tmp_path / "trajectory.txt"
    graph = graphs(trajectory_path=str(trajectory), trajectory_save_period_s=0.0)  # written at shutdown only
    graph.wait_matched()
    t = start_ns()
    for k in range(3):
        graph.publish(room[k], t + k * PERIOD_NS)  # equal colour/depth stamps: each set at once
    graph.spin_until(lambda: graph.received["path"] and len(graph.received["path"][-1].poses) == 3, "a 3-pose path")
    assert len(graph.received["odometry"]) == 3

    response = graph.call("reset")
    assert response.success and "reset" in response.message
    graph.spin_until(lambda: len(graph.received["path"][-1].poses) == 0, "the reset to publish an empty path")
    graph.publish(room[3], t + 3 * PERIOD_NS)
    graph.spin_until(lambda: len(graph.received["odometry"]) == 4 and len(graph.received["path"][-1].poses) == 1
                     and graph.tracker.counters["processed"] == 4, "odometry and a 1-pose path after the reset")
    assert np.allclose(position(graph.received["odometry"][-1]), 0)  # a new trajectory at the identity
    assert graph.tracker.last_result.state == "init"
    # The reset ended a trajectory: it is kept as the first segment, the one running at shutdown
    # goes to trajectory_path.
    times, poses = read_tum_trajectory(tmp_path / "trajectory.segment1.txt")
    np.testing.assert_allclose(times, (t + np.arange(3) * PERIOD_NS) / 1e9, atol=1e-6)
    np.testing.assert_allclose(poses[:, :3, 3], [position(m) for m in graph.received["pose"][:3]], atol=1e-6)
    assert not trajectory.exists()

    assert graph.call("pause").success and graph.call("pause").message == "already paused"
    graph.publish(room[4], t + 4 * PERIOD_NS)
    graph.spin_until(lambda: graph.tracker.counters["synced"] == 5, "the paused frame to be synchronised")
    graph.spin_for(0.2)
    assert len(graph.received["odometry"]) == 4 and graph.tracker.counters["dropped_paused"] == 1

    assert graph.call("resume").success
    graph.publish(room[5], t + 5 * PERIOD_NS)
    graph.spin_until(lambda: len(graph.received["odometry"]) == 5, "odometry after resume")
    assert graph.tracker.counters["processed"] == 5
    graph.close()
    times, _ = read_tum_trajectory(trajectory)
    np.testing.assert_allclose(times, (t + np.array([3, 5]) * PERIOD_NS) / 1e9, atol=1e-6)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trajectory.segment1.txt", "trajectory.txt"]


class GatedSlam(Slam):
    """Holds each trajectory's first frame until ``release`` is set, so that a backlog builds up."""

    entered = threading.Event()
    release = threading.Event()

    def process(self, frame, initial_pose=None):
        if frame.frame.index == 0:  # the node hands over prepared frames
            self.entered.set()
            assert self.release.wait(20)
        return super().process(frame, initial_pose)


@pytest.mark.parametrize("drop_backlog", [True, False])
def test_backlog_while_busy(graphs, room, monkeypatch, drop_backlog):
    """Frame 0 holds the track stage; frames 1-5 arrive. Live: only the newest (5) is tracked
    next. In order: frames queue (max_backlog = 2 waiting, one being prepared, one prepared),
    so 1 or 2 of them are dropped (oldest first, with a warning) depending on when the
    prepare stage took frames 2 and 3."""
    monkeypatch.setattr(tracker_module, "Slam", GatedSlam)
    GatedSlam.entered.clear()
    GatedSlam.release.clear()
    graph = graphs(drop_backlog=drop_backlog, max_backlog=2)
    graph.wait_matched()
    t = start_ns()
    graph.publish(room[0], t)
    graph.spin_until(GatedSlam.entered.is_set, "the worker to start on frame 0")
    for k in range(1, 6):
        graph.publish(room[k], t + k * PERIOD_NS)
    node = graph.tracker
    graph.spin_until(lambda: node.counters["synced"] == 6, "six synchronised frames")
    if drop_backlog:  # settled: frames 1-4 replaced, 5 waiting (no track time known yet: none prepared)
        graph.spin_until(lambda: node.counters["dropped_busy"] == 4, "the newest frame waiting")
    else:  # settled: frames 1-5 are one prepared, one held by the prepare thread, waiting or dropped
        graph.spin_until(lambda: node.frames_waiting()[1] == 1
                         and node.frames_waiting()[0] + node.counters["dropped_busy"] == 3,
                         "the queues full")
    GatedSlam.release.set()
    graph.spin_until(lambda: len(graph.received["odometry"]) + node.counters["dropped_busy"] == 6
                     and node.counters["processed"] == len(graph.received["odometry"]), "every frame accounted for")
    graph.spin_for(0.2)  # nothing more comes
    stamps = [conv.stamp_to_ns(m.header.stamp) for m in graph.received["odometry"]]
    kept = [graph.published.index(stamp) for stamp in stamps]
    dropped = node.counters["dropped_busy"]
    if drop_backlog:
        assert kept == [0, 5] and dropped == 4 and node.warnings["backlog"] == 0
        # The stats line counts them: 2 of 6 tracked, 4 dropped while busy.
        (line,) = stats_lines(node)
        assert "dropped in the last" in line and ": 4 (busy 4, paused 0, sync 0, time 0, invalid 0)" in line, line
        tracked, received = map(float, re.match(r"([\d.]+) frames/s tracked of ([\d.]+)/s received", line).groups())
        assert received / tracked == pytest.approx(3.0, rel=0.15), line
    else:
        assert kept == sorted(kept) and kept[0] == 0 and kept[-2:] == [4, 5], kept  # the oldest were dropped
        assert 1 <= dropped <= 2 and len(kept) + dropped == 6 and node.warnings["backlog"] == dropped


class _RecordingLogger:
    """A node's logger that keeps what it logs at info level (and logs it as before)."""

    def __init__(self, logger):
        self.logger, self.info_lines = logger, []

    def info(self, message, **kwargs):
        self.info_lines.append(message)
        return self.logger.info(message, **kwargs)

    def __getattr__(self, name):
        return getattr(self.logger, name)


def test_the_stats_line_comes_every_stats_period_while_frames_arrive(graphs, room):
    graph = graphs(stats_period_s=0.3)
    node = graph.tracker
    recording = _RecordingLogger(node.get_logger())
    node.get_logger = lambda: recording
    graph.wait_matched()
    t = start_ns()
    for k in range(4):  # a frame every 0.4 s: each stats period sees at most one
        graph.publish(room[k], t + k * 400_000_000)
        graph.spin_for(0.4)
    graph.spin_until(lambda: node.counters["processed"] == 4, "four frames tracked")
    graph.spin_for(0.4)
    lines = [line for line in recording.info_lines if "frames/s tracked" in line]
    assert 3 <= len(lines) <= 8, lines  # a period with an arrival or a tracked frame has one
    graph.spin_for(0.9)  # three periods with nothing arriving: no line (the watchdog speaks instead)
    assert len([line for line in recording.info_lines if "frames/s tracked" in line]) == len(lines)


class FailingSlam(Slam):
    """Fails on its second frame, as a bug in the core would."""

    def process(self, frame, initial_pose=None):
        if frame.frame.index == 1:
            raise RuntimeError("boom")
        return super().process(frame, initial_pose)


def test_a_core_failure_is_logged_with_its_traceback_and_tracking_goes_on(graphs, room, monkeypatch):
    monkeypatch.setattr(tracker_module, "Slam", FailingSlam)
    graph = graphs()
    graph.wait_matched()
    t = start_ns()
    for k in range(3):
        graph.publish(room[k], t + k * PERIOD_NS)
    graph.spin_until(lambda: len(graph.received["odometry"]) == 2, "odometry of frames 0 and 2")
    node = graph.tracker
    assert node.counters["errors"] == 1 and node.warnings["error"] == 1
    assert "tracking failed: RuntimeError: boom" in node.last_warnings["error"]
    assert "Traceback (most recent call last)" in node.last_warnings["error"]
    assert [conv.stamp_to_ns(m.header.stamp) for m in graph.received["odometry"]] == graph.published[::2]


# ----------------------------------------------------------------------------- bad input


def _half_a_turn_away(frame) -> tuple[np.ndarray, np.ndarray]:
    """Colour and depth (metres) of the room (the fixture's scene, seed 0) seen from ``frame``'s
    camera position turned half round about the vertical: what a teleported camera shows."""
    turn = np.diag([-1.0, -1.0, 1.0, 1.0])  # 180 degrees about world z
    pose = frame.gt_pose.copy()
    pose[:3, :3] = turn[:3, :3] @ pose[:3, :3]
    view = render_view(make_scene(0), frame.camera, pose)
    return sense_color(view, 0.0, None, 0.0) / 255.0, sense_depth(view, None) / DEPTH_SCALE


def test_bad_input_warns_and_the_next_good_frame_is_processed(graphs, room):
    """Each problem: a warning of its kind naming it, the node alive, the next good frame tracked.

    A camera moving back and forth between room[0] and room[1] keeps the tracking state
    predictable (a camera standing still would not do: identical frames track with zero loss,
    and the core judges a frame's loss relative to the running median); stamps follow the wall
    clock, as a live camera's do, so the watchdog judges staleness."""
    graph = graphs(sync_warning_s=0.3)
    graph.wait_matched()
    node, counters = graph.tracker, graph.tracker.counters
    frames = itertools.cycle(room[:2])  # for tracked frames; rejected ones are built from room[0]
    frame = room[0]
    clock = [0]

    def stamp(jump_ns=None):
        clock[0] = clock[0] + jump_ns if jump_ns is not None else max(clock[0] + 1_000_000, time.time_ns())
        return clock[0]

    def settle():
        """Every synchronised frame met its fate, and the outputs of the tracked ones arrived."""
        ends = ("processed", "invalid", "errors", "dropped_busy", "dropped_paused", "dropped_reset")
        trusted = ("state_init", "state_ok", "state_weak")
        graph.spin_until(lambda: counters["synced"] == sum(counters[k] for k in ends)
                         and len(graph.received["odometry"]) == counters["processed"]
                         and len(graph.received["pose"]) == sum(counters[k] for k in trusted), "the queue to drain")

    def good_frame():
        settle()
        before = counters["processed"]
        graph.publish(next(frames), stamp())
        graph.spin_until(lambda: counters["processed"] > before, "a good frame to be tracked")
        settle()
        assert node.last_result.state in ("init", "ok"), node.last_result

    def warned(kind, action, text):
        before = node.warnings[kind]
        action()
        graph.spin_until(lambda: node.warnings[kind] > before, f"a '{kind}' warning")
        assert text in node.last_warnings[kind], node.last_warnings[kind]
        good_frame()

    def until_warned(publish, condition, what):
        end = time.monotonic() + 10
        while not condition(node.last_warnings.get("no_sync", "")):
            assert time.monotonic() < end, f"no warning naming {what}: {node.last_warnings}"
            publish()
            graph.spin_for(0.05)

    # camera_info missing: the watchdog names it (and only it), the frames wait for it.
    until_warned(lambda: graph.publish(next(frames), stamp(), info=False),
                 lambda text: "/color/camera_info" in text and "/depth/image" not in text, "camera_info")
    good_frame()
    # Depth stops: the watchdog names the depth topic only.
    until_warned(lambda: graph.publish(frame, stamp(), send_depth=False),
                 lambda text: "/depth/image" in text and "/color/image" not in text, "depth")
    good_frame()

    def image(encoding=None, **changes):
        msg = conv.rgb_image(frame.color, conv.ns_to_stamp(0), "camera_color_optical_frame")
        msg.encoding = encoding or msg.encoding
        for key, value in changes.items():
            setattr(msg, key, value)
        return msg

    warned("color", lambda: graph.publish(frame, stamp(), color=image("yuv422")), "unsupported colour encoding 'yuv422'")
    warned("color", lambda: graph.publish(frame, stamp(), color=image(data=bytes(image().data)[:-10])),
           "bytes, but step x height")
    warned("depth", lambda: graph.publish(frame, stamp(), depth=image("mono8")), "unsupported depth encoding 'mono8'")
    small = conv.depth_image(frame.depth[::2, ::2], conv.ns_to_stamp(0), "d")
    warned("size", lambda: graph.publish(frame, stamp(), depth=small), "colour image 320x240 and depth image 160x120")
    assert counters["invalid"] == 4
    processed = counters["processed"]

    # NaN and negative depth: zeroed and counted, the frame itself is tracked.
    frame = next(frames)  # tracked, so from the cycle
    holes = frame.depth.copy()
    holes[:10] = np.nan
    holes[10:20] = -1.0
    nan_depth = conv.depth_image(holes, conv.ns_to_stamp(0), "d", encoding="32FC1")
    warned("depth_values", lambda: graph.publish(frame, stamp(), depth=nan_depth),
           "6400 depth pixels are NaN, infinite or negative")
    assert counters["invalid_depth_pixels"] == 6400 and counters["processed"] == processed + 2
    # All-zero depth: the core skips the frame; odometry says so (weak covariance), no pose.
    zeros = conv.depth_image(np.zeros_like(room[0].depth), conv.ns_to_stamp(0), "d")
    poses = len(graph.received["pose"])
    warned("skipped", lambda: graph.publish(room[0], stamp(), depth=zeros), "only 0.0% valid depth")
    assert counters["state_skipped"] == 1 and len(graph.received["pose"]) == poses + 1  # the good frame's
    assert graph.received["odometry"][-2].pose.covariance[0] == conv.TRACKING_VARIANCE["skipped"]
    frame = next(frames)
    # A frame the features cannot explain: tracking lost, announced by a huge covariance.
    noise = conv.rgb_image(np.random.default_rng(0).random(frame.color.shape), conv.ns_to_stamp(0), "c")
    warned("lost", lambda: graph.publish(frame, stamp(), color=noise), "tracking lost")
    assert graph.received["odometry"][-2].pose.covariance[0] == conv.TRACKING_VARIANCE["lost"]
    assert len(graph.received["pose"]) == poses + 2  # no pose for the lost frame
    # A huge jump in pose (a cut in the bag, a camera carried off): the room's far side, half a
    # turn from where the camera was a frame before. Lost, said so, and no pose; then tracked again.
    frame = next(frames)
    far_color, far_depth = _half_a_turn_away(frame)
    warned("lost", lambda: graph.publish(frame, stamp(), color=conv.rgb_image(far_color, conv.ns_to_stamp(0), "c"),
                                         depth=conv.depth_image(far_depth, conv.ns_to_stamp(0), "d")), "tracking lost")
    assert graph.received["odometry"][-2].pose.covariance[0] == conv.TRACKING_VARIANCE["lost"]
    assert len(graph.received["pose"]) == poses + 3  # the good frames' only

    # camera_info with a zero focal length is ignored; the previous camera stays in use.
    bad_info = conv.camera_info(frame.camera, conv.ns_to_stamp(stamp()), "c")
    bad_info.k = [0.0] * 9
    warned("camera_info", lambda: graph.pubs["info"].publish(bad_info), "non-positive focal length")
    # A different camera: a new trajectory (and another when the true camera comes back).
    initialised = counters["state_init"]
    wider = PinholeCamera(frame.camera.fx * 1.1, frame.camera.fy * 1.1, frame.camera.cx, frame.camera.cy,
                          frame.camera.width, frame.camera.height)
    warned("camera_changed", lambda: graph.publish(next(frames), stamp(), camera=wider), "camera_info changed")
    assert node.warnings["camera_changed"] == 2 and counters["state_init"] == initialised + 2

    # Stamps going back (a restarted bag): a new trajectory by default, ...
    resets = counters["resets"]
    warned("time_backwards", lambda: graph.publish(next(frames), stamp(-5 * 10**9)), "went back 5.0")
    assert counters["resets"] == resets + 1 and counters["state_init"] == initialised + 3
    # ... or skipped when so configured at run time (a writable parameter, checked when set).
    assert not node.set_parameters([Parameter("on_time_jump", value="rewind")])[0].successful
    assert not node.set_parameters([Parameter("profile", value="hybrid")])[0].successful  # read-only
    assert node.set_parameters([Parameter("on_time_jump", value="skip")])[0].successful
    processed = counters["processed"]
    warned("time_backwards", lambda: graph.publish(room[0], clock[0] - 10**9), "skipping frames until")
    assert counters["dropped_time"] == 1 and counters["processed"] == processed + 1
    # A frame far in the future: a new trajectory.
    warned("time_forward", lambda: graph.publish(next(frames), stamp(20 * 10**9)), "jumped 20.0")
    assert counters["resets"] == resets + 2 and counters["state_init"] == initialised + 4
    # ... and 20 s ahead of the node's clock too: the camera's clock is not this machine's.
    assert node.warnings["time_future"] >= 1 and "s ahead of this node's clock" in node.last_warnings["time_future"]
    assert "the camera's clock is not this machine's" in node.last_warnings["time_future"]
    assert counters["errors"] == 0 and node.warnings["error"] == 0


def test_diagnostics_say_how_tracking_goes_and_name_what_is_wrong(graphs, room):
    """/diagnostics: OK while tracking, WARN while paused, rejecting frames or waiting for a topic,
    ERROR while lost; back to OK with the next good frame. Frames as in the bad-input test."""
    graph = graphs(diagnostics_period_s=0.1, sync_warning_s=60.0)
    diag = DiagnosticsRecorder(graph, "tracker: tracking")
    graph.wait_matched()
    node = graph.tracker
    frames = itertools.cycle(room[:2])
    first = diag.wait_for(lambda s: True, "the first")
    assert (level_of(first), first.message) == (0, "waiting for the first frame")
    assert values(first)["profile"] == "feature_metric" and values(first)["frames tracked"] == "0"
    assert first.hardware_id == ""  # no camera seen yet

    def track(n=1, **publish):
        before = node.counters["processed"]
        for _ in range(n):
            graph.publish(next(frames) if "color" not in publish else room[0], time.time_ns(), **publish)
        graph.spin_until(lambda: node.counters["processed"] == before + n, "frames tracked")
        return before + n

    tracked = track(4)
    status = diag.wait_for(lambda s: values(s)["frames tracked"] == str(tracked), "4 frames tracked")
    assert level_of(status) == 0 and "(ok)" in status.message and values(status)["state"] == "ok", status
    assert float(values(status)["stamp to odometry ms"]) > 0 and values(status)["keyframes"] == "1"
    assert status.hardware_id == "camera_color_optical_frame"  # the colour images' frame: which camera

    assert graph.call("pause").success
    status = diag.wait_for(lambda s: "paused" in s.message, "paused")
    assert level_of(status) == 1 and status.message == "paused: frames are dropped until ~/resume"
    assert graph.call("resume").success
    status = diag.wait_for(lambda s: "paused" not in s.message, "resumed")
    assert level_of(status) == 0

    bad = conv.rgb_image(room[0].color, conv.ns_to_stamp(0), "camera_color_optical_frame")
    bad.encoding = "yuv422"
    graph.publish(room[0], time.time_ns(), color=bad)
    status = diag.wait_for(lambda s: "rejected" in s.message, "a rejected frame")
    assert level_of(status) == 1 and "1 frames rejected" in status.message and "'yuv422'" in status.message, status

    noise = conv.rgb_image(np.random.default_rng(0).random(room[0].color.shape), conv.ns_to_stamp(0), "c")
    track(color=noise)
    status = diag.wait_for(lambda s: values(s)["state"] == "lost", "tracking lost")
    assert level_of(status) == 2 and status.message.startswith("tracking lost at t="), status
    tracked = track()
    status = diag.wait_for(lambda s: values(s)["frames tracked"] == str(tracked), "a good frame after the lost one")
    assert values(status)["state"] == "ok" and level_of(status) < 2 and values(status)["frames lost"] == "1", status
    assert level_of(diag.wait_for(lambda s: True, "a status after the next period")) == 0

    # Depth stops: the status names the silent topic (sync_warning_s can be set at run time).
    assert node.set_parameters([Parameter("sync_warning_s", value=0.3)])[0].successful
    end = time.monotonic() + 10
    while "/depth/image" not in diag.statuses[-1].message:
        assert time.monotonic() < end, diag.describe()
        graph.publish(room[0], time.time_ns(), send_depth=False)
        graph.spin_for(0.05)
    status = diag.statuses[-1]
    assert level_of(status) == 1 and "waiting for /depth/image" in status.message, status
    assert "/color/image" not in status.message
    assert node.counters["errors"] == 0


def test_hero_slam_status_prints_the_statuses_and_exits_with_the_worst_level(graphs):
    """``hero-slam status --once``: nothing running -> 3; a waiting tracker -> OK (0); paused -> WARN (1)."""
    command = [sys.executable, "-m", "hero_slam_core.cli", "status", "--once"]
    nothing = subprocess.run([*command, "--wait", "0.5"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert nothing.returncode == 3 and "no status on /diagnostics within 0.5 s" in nothing.stdout, nothing.stdout
    graph = graphs(diagnostics_period_s=0.2, sync_warning_s=60.0)

    def status(*extra):  # 6 s: discovering the tracker once took over 3 s in a full run on 2 cores
        process = subprocess.Popen([*command, "--wait", "6", *extra], cwd=ROOT, stdout=subprocess.PIPE,
                                   stderr=subprocess.STDOUT, text=True)
        graph.spin_until(lambda: process.poll() is not None, "hero-slam status", timeout=60)
        return process.returncode, process.stdout.read()

    code, out = status("--values")
    assert code == 0 and "tracker: tracking  OK  waiting for the first frame" in out, out
    assert "    profile: feature_metric" in out and "    frames tracked: 0" in out
    assert graph.call("pause").success
    code, out = status()
    assert code == 1 and "tracker: tracking  WARN  paused: frames are dropped until ~/resume" in out, out
    assert "profile:" not in out
    assert subprocess.run([*command, "--wait", "0"], cwd=ROOT, capture_output=True, text=True).returncode == 2
    # With --values, a status's hardware id (the camera's frame, the bag) comes before its figures.
    bag = DiagnosticStatus(level=b"\x01", name="replay: playback", message="behind", hardware_id="/bags/a",
                           values=[KeyValue(key="rate", value="2")])
    assert status_lines(bag, with_values=True) == ["replay: playback  WARN  behind", "    hardware id: /bags/a",
                                                   "    rate: 2"]
    assert status_lines(bag) == ["replay: playback  WARN  behind"]

    # Without --once: each status as it arrives, until Ctrl-C.
    live = subprocess.Popen(command[:-1], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(live.stdout), daemon=True)
    reader.start()
    graph.spin_until(lambda: sum("tracker: tracking  WARN  paused" in line for line in lines) >= 2, "live statuses")
    # Nothing spins the tracker's timers for a while: its status stops, and is reported STALE once.
    deadline = time.monotonic() + 15
    while not any("  STALE  " in line for line in lines) and time.monotonic() < deadline:
        time.sleep(0.1)
    stale = [line for line in lines if "  STALE  " in line]
    assert stale and re.match(r"tracker: tracking  STALE  no status for [5-9] s: the node stopped", stale[0]), lines[-3:]
    at = lines.index(stale[0])
    graph.spin_until(lambda: any("WARN  paused" in line for line in lines[at:]), "the status again")
    assert len([line for line in lines if "  STALE  " in line]) == 1
    live.send_signal(signal.SIGINT)
    graph.spin_until(lambda: live.poll() is not None, "hero-slam status to stop")
    assert live.returncode == 0 and not any("Traceback" in line for line in lines)


# ----------------------------------------------------------------------------- parameters


def test_parameters_file_and_remapping(context, room, tmp_path):
    overrides = tmp_path / "mine.yaml"
    overrides.write_text(yaml.safe_dump({"tracker": {"ros__parameters": {
        "odom_frame": "world", "camera_frame": "cam", "publish_transform": False, "path_length": 2,
        "qos": "reliable", "drop_backlog": False, "device": "cpu", "slop": 0.01, "losses": ["kp", "feat"],
        "use_sim_time": True,  # no /clock here: the node's clock stays at 0, the outputs keep the image stamps
    }}}))
    shipped = ROOT / "config" / "tracker.yaml"
    rclpy.init(context=context, args=["--ros-args", "--params-file", str(shipped), "--params-file", str(overrides),
                                      "-r", "color/image:=/cam/rgb"])
    graph = Graph(context, color_topic="/cam/rgb", base={})  # overrides would win over the files
    try:
        node = graph.tracker
        assert node.topics["color"] == "/cam/rgb" and node.topics["depth"] == "/depth/image"
        assert node.params["slop"] == 0.01 and node.params["path_length"] == 2
        assert node.cfg.warping.losses == ["kp", "feat"] and node.cfg.device == "cpu"
        assert node.cfg.tracking.profile == "feature_metric"
        changed = {"odom_frame", "camera_frame", "publish_transform", "path_length", "qos", "drop_backlog",
                   "device", "slop", "losses"}
        for spec in TRACKER_SPECS:  # everything else: the shipped file's values, which are the defaults
            if spec.name not in changed:
                assert node.params[spec.name] == spec.default, spec.name
        graph.wait_matched(("odometry", "pose", "path"))
        t = start_ns()
        for k in range(3):
            graph.publish(room[k], t + k * PERIOD_NS)
        graph.spin_until(lambda: len(graph.received["odometry"]) == 3 and len(graph.received["path"]) == 3,
                         "odometry and paths from the remapped topic")
        assert all(m.header.frame_id == "world" and m.child_frame_id == "cam" for m in graph.received["odometry"])
        assert node.get_parameter("use_sim_time").value and node.get_clock().now().nanoseconds == 0
        assert [conv.stamp_to_ns(m.header.stamp) for m in graph.received["odometry"]] == graph.published
        assert len(graph.received["path"][-1].poses) == 2
        assert graph.feeder.count_publishers("/transform") == 0 and graph.received["transform"] == []
        assert graph.feeder.count_subscribers("/color/image") == 0
    finally:
        graph.close()


def _input_reliability(node) -> tuple[dict[str, ReliabilityPolicy], dict[str, list[ReliabilityPolicy]]]:
    """Each input topic's reliability as requested by the node and as the graph discovered it."""
    requested = {sub.topic_name: sub.qos_profile.reliability for sub in node.subscriptions
                 if sub.topic_name in node.topics.values()}
    assert set(requested) == set(node.topics.values())
    discovered = {topic: [info.qos_profile.reliability for info in node.get_subscriptions_info_by_topic(topic)]
                  for topic in requested}
    return requested, discovered


def test_the_defaults_a_user_relies_on(context):
    """Without parameters: best-effort inputs (sensor_data, which every camera driver's
    publishers match), a 0.02-s slop, the 5-s warning, poses in 'odom' to the image's frame,
    the newest frame while busy, the feature_metric profile."""
    rclpy.init(context=context)
    node = TrackerNode(context=context, parameter_overrides=[Parameter("device", value="cpu")])
    try:
        p = node.params
        assert (p["qos"], p["slop"], p["sync_warning_s"], p["odom_frame"], p["camera_frame"]) == \
            ("sensor_data", 0.02, 5.0, "odom", "")
        assert p["drop_backlog"] and p["path_length"] == 500 and node.cfg.tracking.profile == "feature_metric"
        assert p["stats_period_s"] == 5.0  # the rate, drops and latency logged every few seconds
        requested, discovered = _input_reliability(node)
        assert set(requested.values()) == {ReliabilityPolicy.BEST_EFFORT}, requested
        assert all(found == [ReliabilityPolicy.BEST_EFFORT] for found in discovered.values()), discovered
    finally:
        node.destroy_node()
    hybrid = TrackerNode(context=context, parameter_overrides=[Parameter("device", value="cpu"),
                                                               Parameter("profile", value="hybrid")])
    try:  # the profile parameter overrides the default
        assert hybrid.cfg.tracking.profile == "hybrid" and hybrid.cfg.warping.gn_patches != node.cfg.warping.gn_patches
    finally:
        hybrid.destroy_node()


@pytest.mark.parametrize("qos, requested, discovered", [
    ("reliable", ReliabilityPolicy.RELIABLE, ReliabilityPolicy.RELIABLE),
    # Left to the RMW: Fast DDS's readers take the DDS standard's default, best effort.
    ("system_default", ReliabilityPolicy.SYSTEM_DEFAULT, ReliabilityPolicy.BEST_EFFORT),
])
def test_the_input_qos_parameter_sets_every_input(context, qos, requested, discovered):
    rclpy.init(context=context)
    node = TrackerNode(context=context, parameter_overrides=[Parameter("device", value="cpu"),
                                                             Parameter("qos", value=qos)])
    try:
        asked, found = _input_reliability(node)
        assert set(asked.values()) == {requested}, asked
        assert all(seen == [discovered] for seen in found.values()), found
    finally:
        node.destroy_node()


def test_the_slop_parameter_decides_which_images_pair(graphs, room):
    """Depth 8 ms after its colour image: paired with the default slop (0.02 s, as the jittered
    test's 6 ms are), never with slop 0.005 (counted as dropped by the synchroniser)."""
    graph = graphs(slop=0.005)
    graph.wait_matched()
    node = graph.tracker
    t = start_ns()
    for k in range(4):
        graph.publish(room[k], t + k * PERIOD_NS, depth_offset_ns=8_000_000)
    graph.spin_for(0.3)
    assert node.counters["synced"] == 0 and node._counts()["dropped_sync"] >= 3, node._counts()
    graph.close()
    wide = graphs()  # the default slop
    wide.wait_matched()
    for k in range(4):
        wide.publish(room[k], t + (10 + k) * PERIOD_NS, depth_offset_ns=8_000_000)
    wide.spin_until(lambda: wide.tracker.counters["synced"] >= 3, "the 8-ms pairs")


def test_outputs_switched_off_have_no_publisher_and_the_others_carry_on(graphs, room):
    graph = graphs(publish_odometry=False, publish_pose=False, publish_path=False)
    graph.wait_matched(("transform",))
    for topic in ("/odometry", "/pose", "/path"):
        assert graph.feeder.count_publishers(topic) == 0, topic
    t = start_ns()
    for k in range(3):
        graph.publish(room[k], t + k * PERIOD_NS)
    graph.spin_until(lambda: len(graph.received["transform"]) == 3, "transforms of three frames")
    graph.spin_for(0.1)
    assert [conv.stamp_to_ns(m.header.stamp) for m in graph.received["transform"]] == graph.published
    assert not any(graph.received[name] for name in ("odometry", "pose", "path"))


def test_depth_in_other_units_is_read_with_depth_scale(graphs, room):
    """16UC1 depth in half millimetres with depth_scale 0.0005: metres again (the keyframe the
    node sends on carries them), and tracked to ground truth (read as millimetres the depths,
    and with them the motion, would be twice as large)."""
    graph = graphs(depth_scale=0.0005)
    graph.wait_matched(("odometry", "keyframe/depth"))
    t = start_ns()
    for k, frame in enumerate(room[:4]):
        depth = conv.depth_image(frame.depth, conv.ns_to_stamp(0), "d", depth_scale=0.0005)
        graph.publish(frame, t + k * PERIOD_NS, depth=depth)
    graph.spin_until(lambda: len(graph.received["odometry"]) == 4 and graph.received["keyframe/depth"],
                     "odometry of four frames and the first keyframe")
    depth, _ = conv.depth_to_metres(graph.received["keyframe/depth"][0])
    np.testing.assert_allclose(depth, room[0].depth, atol=3e-4)
    errors, _ = errors_to_truth(graph.received["odometry"], room[:4])
    assert errors.max() < 0.02, errors


def _distorted(frame, distortion: tuple[float, ...]):
    """The frame as a lens with ``distortion`` (OpenCV's model) would have imaged it: each
    distorted pixel samples the pinhole image where its ray lands (colour bilinear, depth nearest)."""
    camera = frame.camera
    k = np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    pixels = np.stack([u, v], -1).reshape(-1, 1, 2)
    lands = cv2.undistortPoints(pixels, k, np.array(distortion), P=k).reshape(camera.height, camera.width, 2)
    map_x, map_y = lands[..., 0].astype(np.float32), lands[..., 1].astype(np.float32)
    color = cv2.remap(frame.color.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    depth = cv2.remap(frame.depth.astype(np.float32), map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
    return color, depth, replace(camera, distortion=distortion)


def test_distorted_images_are_undistorted_with_the_camera_info_distortion(graphs, room):
    """Frames through a lens with radial and tangential distortion (9 px at the corners), its
    coefficients in camera_info's D: the node undistorts them, so the keyframes it sends on are
    the pinhole images again (distortion-free camera_info) and the poses follow ground truth."""
    distortion = (0.1, -0.05, 0.001, -0.001, 0.0)
    graph = graphs()
    graph.wait_matched(("odometry", "keyframe/color", "keyframe/depth", "keyframe/camera_info"))
    t = start_ns()
    for k, frame in enumerate(room[:6]):
        color, depth, camera = _distorted(frame, distortion)
        graph.publish(frame, t + k * PERIOD_NS, camera=camera,
                      color=conv.rgb_image(color, conv.ns_to_stamp(0), "c"),
                      depth=conv.depth_image(depth, conv.ns_to_stamp(0), "d", encoding="32FC1"))
    graph.spin_until(lambda: len(graph.received["odometry"]) == 6
                     and all(len(graph.received[f"keyframe/{part}"]) == 2 for part in ("color", "depth", "camera_info")),
                     "odometry of six frames and two keyframes")
    sent = graph.received["keyframe/camera_info"][1]
    assert conv.camera_from_info(sent) == room[5].camera and not any(sent.d)
    # The inner image (the corners lost pixels to the lens) matches the pinhole image again.
    h, w = room[5].depth.shape
    inner = (slice(h // 8, h - h // 8), slice(w // 8, w - w // 8))
    undistorted = conv.image_to_rgb(graph.received["keyframe/color"][1])
    as_sent, _, _ = _distorted(room[5], distortion)
    assert np.abs(undistorted - room[5].color)[inner].mean() < 0.5 * np.abs(as_sent - room[5].color)[inner].mean()
    depth, _ = conv.depth_to_metres(graph.received["keyframe/depth"][1])
    assert np.median(np.abs(depth - room[5].depth)[inner]) < 1e-3
    errors, _ = errors_to_truth(graph.received["odometry"], room[:6])
    assert errors.max() < 0.02, errors


def test_use_sim_time_follows_clock_and_frames_ahead_of_it_are_warned_about(graphs, room):
    """With use_sim_time the node's clock is /clock's: frames stamped on it track without a
    word, while one stamped before any /clock arrived, or 5 s ahead of it, is warned about
    (a bag played without --clock, or against another clock) and still tracked as stamped."""
    graph = graphs(use_sim_time=True)
    clock = graph.feeder.create_publisher(Clock, "/clock", QoSProfile(depth=10))
    graph.wait_matched(("odometry",))
    node = graph.tracker
    sim = 1_000 * PERIOD_NS  # simulated time starts 33 s in

    def tick(ns: int) -> None:
        clock.publish(Clock(clock=conv.ns_to_stamp(ns)))
        graph.spin_until(lambda: node.get_clock().now().nanoseconds == ns, "the node's clock to follow /clock")

    graph.publish(room[0], sim)  # no /clock yet: the node's clock is at 0
    assert "no /clock message has arrived yet" in node.last_warnings["time_future"]
    for k in range(1, 4):
        tick(sim + k * PERIOD_NS)
        graph.publish(room[k], sim + k * PERIOD_NS)
    assert node.warnings["time_future"] == 1
    graph.publish(room[4], sim + 4 * PERIOD_NS + 5 * 10**9)
    assert node.warnings["time_future"] == 2
    assert "5.033 s ahead of this node's clock" in node.last_warnings["time_future"]  # of the last tick
    assert "the frames run ahead of /clock" in node.last_warnings["time_future"]
    assert node.counters["stamps_ahead"] == 2
    health = node.health(1.0, Counter(stamps_ahead=1))  # a period with one such frame: a WARN on /diagnostics
    prefix = "1 frames stamped ahead of this node's clock in the last 1 s, the last: colour image stamped 5.033 s"
    assert any(level == WARN and text.startswith(prefix) for level, text in health.problems), health.problems
    graph.spin_until(lambda: len(graph.received["odometry"]) == 4, "every frame's odometry but the last's")
    assert [conv.stamp_to_ns(m.header.stamp) for m in graph.received["odometry"]] == graph.published[:4]


def test_shipped_params_file_lists_every_parameter_with_a_comment():
    check_params_file(ROOT / "config" / "tracker.yaml", "tracker", TRACKER_SPECS)


@pytest.mark.parametrize("name, value, message", [
    ("profile", "fast", "'fast' is not one of hybrid, feature_metric, rendering"),
    ("qos", "bogus", "'bogus' is not one of sensor_data"),
    ("on_time_jump", "rewind", "'rewind' is not one of reset, skip"),
    ("slop", 1, "must be a double, got 1 (write 1.0"),
    ("publish_path", "yes", "must be a bool"),
    ("queue_size", 0, "out of range"),
    ("dataset_config", "nope", "no shipped configuration 'nope'"),
    ("config_files", ["/nonexistent/more.yaml"], "not found: /nonexistent/more.yaml"),
    ("losses", ["rgb", "bogus"], "unknown warping losses ['bogus']"),
    ("device", "tpu", "unknown device 'tpu'"),
    ("slopp", 0.1, "unknown parameter slopp"),
    ("trajectory_path", f"{__file__}/t.txt", f"cannot write {__file__}/t.txt: {__file__} is not a folder"),
    ("trajectory_path", "/", "/ is a folder; name a file"),
])
def test_invalid_parameters_fail_at_startup_naming_the_parameter(context, name, value, message):
    rclpy.init(context=context)
    with pytest.raises(ParameterError) as error:
        TrackerNode(context=context, parameter_overrides=[Parameter(name, value=value)])
    assert str(error.value).startswith(f"parameter '{name}': ") and message in str(error.value), str(error.value)


def test_qos_overrides_change_one_endpoint_and_unknown_or_bad_ones_fail(context, tmp_path):
    """``qos_overrides.<topic>.<publisher|subscription>.<policy>`` as in rclcpp nodes: the one
    endpoint changes, the others keep the shared defaults; a typo or a bad value is a startup error."""
    rclpy.init(context=context)
    node = TrackerNode(context=context, parameter_overrides=[
        Parameter("device", value="cpu"),
        Parameter("qos_overrides./odometry.publisher.reliability", value="best_effort"),
        Parameter("qos_overrides./color/image.subscription.depth", value=2)])
    try:
        def qos(topic, endpoints):
            (endpoint,) = [e for e in endpoints if e.topic_name == topic]
            return endpoint.qos_profile
        assert qos("/odometry", node.publishers).reliability == ReliabilityPolicy.BEST_EFFORT
        assert qos("/pose", node.publishers).reliability == ReliabilityPolicy.RELIABLE  # the shared profile intact
        assert qos("/color/image", node.subscriptions).depth == 2
        assert qos("/depth/image", node.subscriptions).depth == 10  # queue_size
        # What the graph sees: discovery carries the reliability (not the depth).
        (odometry,) = node.get_publishers_info_by_topic("/odometry")
        assert odometry.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
        check_qos_overrides([node])
    finally:
        node.destroy_node()
    typo = TrackerNode(context=context, parameter_overrides=[
        Parameter("device", value="cpu"), Parameter("qos_overrides./odometri.publisher.depth", value=1)])
    try:
        with pytest.raises(ParameterError, match=r"parameter 'qos_overrides./odometri.publisher.depth': no publisher "
                           r"or subscription of this process matches .*its topics: .*/odometry"):
            check_qos_overrides([typo])
    finally:
        typo.destroy_node()
    with pytest.raises(ParameterError, match=r"parameter 'qos_overrides./odometry': Unexpected QoS override for "
                       r"policy `reliability`: `sometimes`"):
        TrackerNode(context=context, parameter_overrides=[
            Parameter("device", value="cpu"), Parameter("qos_overrides./odometry.publisher.reliability",
                                                        value="sometimes")])
    # A value rclpy takes but rcl refuses (a negative depth) names the override too, not a traceback.
    with pytest.raises(ParameterError, match=r"parameter 'qos_overrides./odometry': .*failed setting topic QoS.* "
                       r"\(overridden: qos_overrides./odometry.publisher.depth = -3\)"):
        TrackerNode(context=context, parameter_overrides=[
            Parameter("device", value="cpu"), Parameter("qos_overrides./odometry.publisher.depth", value=-3)])
    bad = subprocess.run([sys.executable, "-m", "hero_slam_ros.tracker", "--ros-args", "-p", "device:=cpu",
                          "-p", "qos_overrides./odometri.publisher.depth:=1"], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, timeout=60)
    assert bad.returncode == 2 and "no publisher or subscription of this process matches" in bad.stdout, bad.stdout
    assert "Traceback" not in bad.stdout


def test_core_configuration_errors_name_the_file(context, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("tracking:\n  iterationz: 3\n")
    rclpy.init(context=context)
    with pytest.raises(ParameterError, match=r"dataset_config/config_files.*unknown key 'tracking.iterationz'"):
        TrackerNode(context=context, parameter_overrides=[Parameter("config_files", value=[str(bad)])])
    own = tmp_path / "own.yaml"
    own.write_text("device: cuda\nkeyframes:\n  every: 3\nrender:\n  n_uniform: 50\ntracking:\n  iterations: 17\n")
    node = TrackerNode(context=context, parameter_overrides=[Parameter("dataset_config", value=str(own)),
                                                             Parameter("device", value="cpu")])
    try:  # a YAML file in place of the shipped one, then the cpu budget, the profile; the parameters win
        assert node.cfg.device == "cpu" and node.cfg.keyframes.every == 3
        assert node.cfg.render.n_uniform == 12  # config/cpu.yaml's
        profile = yaml.safe_load(config_path("profiles/feature_metric").read_text())
        assert node.cfg.tracking.profile == "feature_metric"
        assert node.cfg.tracking.iterations == profile["tracking"]["iterations"] != 17  # the profile's
    finally:
        node.destroy_node()


# ----------------------------------------------------------------------------- the executable


def test_module_entry_point_exits_cleanly(tmp_path):
    """``python -m hero_slam_ros.tracker``: a bad parameter exits 2 with one line; Ctrl-C exits 0."""
    command = [sys.executable, "-m", "hero_slam_ros.tracker", "--ros-args", "-p", "device:=cpu"]
    good = subprocess.Popen([*command, "-p", f"trajectory_path:={tmp_path / 't.txt'}"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    bad = subprocess.run([*command, "-p", "profile:=fast"], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, timeout=60)
    _, out = interrupt_when_ready(good, "profile feature_metric on cpu")
    assert bad.returncode == 2, bad.stdout
    assert "parameter 'profile': 'fast' is not one of" in bad.stdout and "Traceback" not in bad.stdout
    assert good.returncode == 0, out
    assert "Traceback" not in out and "no tracked frames" in out


def test_the_executables_spin_on_the_events_executor_unless_told_otherwise(monkeypatch, capsys):
    """rclpy's C++ EventsExecutor by default (also when a caller replaced sys.stderr, which its
    factory hands to faulthandler: put back after); HERO_SLAM_EXECUTOR=single_threaded gives the
    Python one; another value is a UserError naming it, and the executable's one fatal line."""
    rclpy.init()
    try:
        monkeypatch.delenv(EXECUTOR_VARIABLE, raising=False)
        replaced = sys.stderr  # capsys: a stream without a file descriptor
        assert type(make_executor()).__name__ == "EventsExecutor" and sys.stderr is replaced
        monkeypatch.setenv(EXECUTOR_VARIABLE, "single_threaded")
        assert isinstance(make_executor(), SingleThreadedExecutor)
        monkeypatch.setenv(EXECUTOR_VARIABLE, "multi")
        with pytest.raises(UserError, match="HERO_SLAM_EXECUTOR='multi' is not one of events, single_threaded"):
            make_executor()
    finally:
        rclpy.shutdown()
    done = subprocess.run([sys.executable, "-m", "hero_slam_ros.tracker"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120, env=dict(os.environ, HERO_SLAM_EXECUTOR="multi"))
    assert done.returncode == 2 and "[FATAL]" in done.stderr + done.stdout
    assert "HERO_SLAM_EXECUTOR='multi' is not one of" in done.stderr + done.stdout and "Traceback" not in done.stderr


def test_ctrl_c_while_the_node_is_built_waits_for_it_and_shuts_it_down(tmp_path):
    """A Ctrl-C that lands while the executable builds its node (as a terminal sends it: to the
    process, so any thread may take it) lets the node finish, then shuts it down as usual, its
    outputs written; before, it cut the construction short and the node was never closed."""
    script = textwrap.dedent(f"""
        import os, signal, sys
        from hero_slam_ros.runtime import run_nodes
        from hero_slam_ros.tracker import TrackerNode

        def nodes():
            os.kill(os.getpid(), signal.SIGINT)  # to the process, not to this thread
            node = TrackerNode()
            print("node built", flush=True)
            return [node]

        sys.exit(run_nodes(nodes, "tracker", ["--ros-args", "-p", "device:=cpu",
                                               "-p", "trajectory_path:={tmp_path / 't.txt'}"]))
    """)
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120)
    out = done.stdout + done.stderr
    assert done.returncode == 0 and "Traceback" not in out, out
    assert "node built" in out and "no tracked frames" in out, out  # built, then closed


@pytest.mark.parametrize("presses", [1, 2])
def test_ctrl_c_inside_a_callback_lets_it_finish_and_a_second_one_cuts_it_short(presses):
    """The events executor logs an exception escaping a callback as FATAL with a traceback, so
    Ctrl-C is noted and the spinning ends once the callback returns (no FATAL at a plain Ctrl-C);
    a second Ctrl-C raises where it lands, for a callback that would not return. Either way the
    node is shut down and the exit status is 0."""
    script = textwrap.dedent(f"""
        import os, signal, sys, time
        from rclpy.node import Node
        from hero_slam_ros.runtime import run_nodes

        class Interrupted(Node):
            def __init__(self):
                super().__init__("interrupted")
                self.ticks = 0
                self.create_timer(0.05, self.tick)

            def tick(self):
                self.ticks += 1
                if self.ticks == 3:
                    for _ in range({presses}):
                        os.kill(os.getpid(), signal.SIGINT)
                        time.sleep(0.2)  # the handler runs in here
                    print("the callback ran to its end", flush=True)

            def destroy_node(self):
                print(f"shut down after {{self.ticks}} ticks", flush=True)
                super().destroy_node()

        sys.exit(run_nodes(lambda: [Interrupted()], "interrupted"))
    """)
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120)
    out = done.stdout + done.stderr
    assert done.returncode == 0 and "shut down after 3 ticks" in out, out
    assert ("the callback ran to its end" in out) == (presses == 1), out
    assert ("FATAL" in out) == (presses == 2), out  # the second press: the executor's own report


@pytest.mark.skipif(not hasattr(signal, "SIGHUP"), reason="no hangup signal on this platform")
def test_a_terminal_that_closes_shuts_the_node_down_as_ctrl_c_does():
    """SIGHUP (a terminal window closed, an ssh connection dropped) ends the tracker through its
    shutdown, its outputs written (exit 0), not on the spot; started under nohup it runs on. The
    terminal hangs up once the node spins (its watchdog has warned)."""
    command = [sys.executable, "-m", "hero_slam_ros.tracker", "--ros-args", "-p", "device:=cpu",
               "-p", "sync_warning_s:=0.3"]
    spinning = "no synchronised frame for"
    process, master = start_in_terminal(command, cwd=ROOT)
    try:  # a failure must not leave the node running (it outlived a failed run before)
        hang_up_after(master, spinning)
        assert process.wait(timeout=60) == 0  # negative: killed by the signal
    finally:
        process.kill()

    process, master = start_in_terminal(command, ignore_hangup=True, cwd=ROOT)
    try:
        hang_up_after(master, spinning)
        time.sleep(2.0)
        assert process.poll() is None  # nohup's choice is kept
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=60) == 0
    finally:
        process.kill()


def test_ctrl_c_stops_a_node_started_with_sigint_ignored(tmp_path):
    """A shell script's background job inherits SIGINT ignored; the node still stops on it and
    writes its outputs (it ran on until killed before)."""
    process = subprocess.Popen([sys.executable, "-m", "hero_slam_ros.tracker", "--ros-args", "-p", "device:=cpu",
                                "-p", f"trajectory_path:={tmp_path / 't.txt'}"], cwd=ROOT, text=True,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    _, out = interrupt_when_ready(process, "profile feature_metric on cpu", limit_s=60)
    assert process.returncode == 0 and "no tracked frames" in out, out
