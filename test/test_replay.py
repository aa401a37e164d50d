"""Bag replay (the replay node) and the end-to-end path: convert -> replay -> slam -> odometry.

In-process: the replay node, the slam process's two nodes and a recorder share one Context on
a domain of their own, spun by one executor.
"""

from __future__ import annotations

import shutil
import sys
import time
from collections import defaultdict
from contextlib import contextmanager

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph import values
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from visualization_msgs.msg import MarkerArray

from hero_slam_core import cli
from hero_slam_core.bags.convert import convert_sequence
from hero_slam_core.datasets.synthetic import SyntheticSequence, generate_sequence
from hero_slam_core.errors import DatasetError
from hero_slam_core.evaluation.trajectory import ate
from hero_slam_core.io.message_fields import pose_matrix
from hero_slam_ros import conversions as conv
from hero_slam_ros.diagnostics import ERROR, OK, WARN, level_of
from hero_slam_ros.replay import ReplayNode
from hero_slam_ros.slam import GIL_SWITCH_INTERVAL_S, SlamNodes

pytestmark = pytest.mark.usefixtures("ros_domain")

BEST_EFFORT = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)
FRAMES = 600
# The recorder keeps a whole bag's worth per topic, as a bag recorder does: at 4x the ground
# truth arrives at 120 Hz into one executor that also delivers every image and runs the
# mapper's timers, and a 50-deep reader history once lost one of the 600 (CI-like fresh clone).
RELIABLE = QoSProfile(depth=FRAMES)
LATCHED = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """20 s at 30 Hz (5 s at 4x: the first frame's map fit took 2-3 s on a 2-core CPU that also
    carries the 4x replay's ~500 messages a second, which left a 12 s bag 1 or 2 tracked frames
    after it); the camera at a tenth of walking pace (~4 cm/s), so that the hybrid tracker, a
    few frames per second here, still sees overlapping frames at 1x."""
    root = generate_sequence(tmp_path_factory.mktemp("replay") / "room", n_frames=FRAMES, width=320, height=240, seed=0,
                             pace=0.1)
    return SyntheticSequence(root)


@pytest.fixture(scope="module")
def bag(room, tmp_path_factory):
    path = tmp_path_factory.mktemp("bag") / "room"
    convert_sequence(room, path, progress=False, source={"dataset": "synthetic"})
    return path


def spin_until(executor, condition, what: str, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        executor.spin_once(timeout_sec=0.01)


class Recorder:
    """A node recording topics: name -> [(receive monotonic time, message)]."""

    def __init__(self, context, topics: dict[str, tuple[type, QoSProfile]]):
        self.node = rclpy.create_node("recorder", context=context)
        self.got = defaultdict(list)
        self.subs = [self.node.create_subscription(kind, name, lambda m, n=name: self.got[n].append(
            (time.monotonic(), m)), qos) for name, (kind, qos) in topics.items()]

    def statuses(self, name: str = "replay: playback") -> list:
        """The /diagnostics statuses named ``name`` received so far (when recorded)."""
        return [s for _, m in self.got["/diagnostics"] for s in m.status if s.name == name]


def ended(recorder: Recorder) -> bool:
    """The replay's status on how it ended has arrived."""
    return any(values(s)["state"] in ("done", "failed") for s in recorder.statuses())


@contextmanager
def played_to_the_end(context, parameters: list[Parameter]):
    """(replay node, /diagnostics recorder) once the replay has ended and said so."""
    rclpy.init(context=context)
    recorder = Recorder(context, {"/diagnostics": (DiagnosticArray, RELIABLE)})
    replay = ReplayNode(context=context, parameter_overrides=parameters)
    executor = SingleThreadedExecutor(context=context)
    for node in (replay, recorder.node):
        executor.add_node(node)
    try:
        spin_until(executor, replay.finished.is_set, "the end of the replay")
        spin_until(executor, lambda: ended(recorder), "the replay's last status", 5)
        yield replay, recorder
    finally:
        replay.destroy_node()
        recorder.node.destroy_node()
        executor.shutdown()


def test_replays_in_time_order_with_the_bag_timing_qos_and_clock(context, bag, room):
    rclpy.init(context=context)
    recorder = Recorder(context, {"/camera/color/image_raw": (Image, BEST_EFFORT),
                                  "/camera/depth/image_raw": (Image, BEST_EFFORT),
                                  "/camera/color/camera_info": (CameraInfo, BEST_EFFORT),
                                  "/ground_truth/pose": (PoseStamped, RELIABLE), "/clock": (Clock, BEST_EFFORT),
                                  "/diagnostics": (DiagnosticArray, RELIABLE)})
    replay = ReplayNode(context=context, parameter_overrides=[
        Parameter("bag", value=str(bag)), Parameter("rate", value=1.0), Parameter("clock", value=True),
        Parameter("wait_for_subscribers", value=True), Parameter("delay", value=0.5)])
    executor = SingleThreadedExecutor(context=context)
    for node in (replay, recorder.node):
        executor.add_node(node)
    try:
        spin_until(executor, replay.finished.is_set, "the end of the bag")
        spin_until(executor, lambda: len(recorder.got["/ground_truth/pose"]) == len(room), "the last messages", 5)
        # No tf2_msgs wheel; and a message may be published 100 ms late on a loaded machine (warned about).
        assert set(replay.warnings) - {"late"} == {"types"} and "/tf" in replay.last_warnings["types"]
        stamps = [round(f.timestamp * 1e9) for f in room]
        for topic in ("/camera/color/image_raw", "/camera/depth/image_raw", "/camera/color/camera_info",
                      "/ground_truth/pose"):
            got = recorder.got[topic]
            assert [conv.stamp_to_ns(m.header.stamp) for _, m in got] == stamps, topic
        truth = [pose_matrix(m) for _, m in recorder.got["/ground_truth/pose"]]
        np.testing.assert_allclose(truth, room.gt_poses, atol=1e-12)
        # The bag's relative timing at 1x: frames 1/30 s apart on arrival too.
        arrivals = np.array([t for t, _ in recorder.got["/camera/color/image_raw"]])
        offset = arrivals - np.array(stamps) / 1e9  # constant when the bag's timing is kept
        deviation_ms = 1000 * np.abs(offset - np.median(offset))
        assert np.median(deviation_ms) < 5.0 and np.percentile(deviation_ms, 90) < 30.0, deviation_ms
        assert 1000 * (arrivals[-1] - arrivals[0]) == pytest.approx((stamps[-1] - stamps[0]) / 1e6, abs=50)
        assert np.median(replay.lateness_ms) < 5.0
        clock = [conv.stamp_to_ns(m.clock) for _, m in recorder.got["/clock"]]
        # Best effort (ClockQoS) may drop one: the clock runs forward to within one clock period of the end.
        assert clock == sorted(clock) and 0 <= stamps[-1] - clock[-1] <= 30_000_000 and len(clock) > len(room)
        # /diagnostics: once a second where it is in the 20 s bag, then once more how it ended.
        spin_until(executor, lambda: ended(recorder), "the replay's last status", 5)
        statuses = recorder.statuses()
        playing = [s for s in statuses if values(s)["state"] == "playing"]
        assert len(playing) >= 15 and all(s.hardware_id == str(bag) for s in statuses)
        positions = [float(values(s)["position (s)"]) for s in playing]
        assert positions == sorted(positions) and 0 <= positions[0] < 2 and 18 < positions[-1] <= 20
        on_time = [s for s in playing if level_of(s) == OK]
        assert len(on_time) >= 0.8 * len(playing)  # a message 100 ms late on a loaded machine is a WARN, rightly
        assert on_time[0].message.startswith("playing room at 1x: ") and on_time[0].message.endswith(" of 20.0 s")
        last = values(statuses[-1])
        assert last["state"] == "done" and last["messages published"] == str(sum(replay.published.values()))
        assert last["duration (s)"] == "19.97" and last["passes completed"] == "1"
    finally:
        replay.destroy_node()
        recorder.node.destroy_node()
        executor.shutdown()


def test_start_offset_loop_topics_and_reliable_qos(context, bag, room):
    rclpy.init(context=context)
    recorder = Recorder(context, {"/camera/color/camera_info": (CameraInfo, RELIABLE)})  # reliable: qos override
    replay = ReplayNode(context=context, parameter_overrides=[
        Parameter("bag", value=str(bag)), Parameter("rate", value=8.0), Parameter("loop", value=True),
        Parameter("start_offset", value=6.0), Parameter("topics", value=["/camera/color/camera_info"]),
        Parameter("qos", value="reliable"), Parameter("delay", value=1.0)])
    executor = SingleThreadedExecutor(context=context)
    for node in (replay, recorder.node):
        executor.add_node(node)
    try:
        spin_until(executor, lambda: replay.loops >= 2, "two passes")
        stamps = [conv.stamp_to_ns(m.header.stamp) / 1e9 for _, m in recorder.got["/camera/color/camera_info"]]
        tail = [f.timestamp for f in room if f.timestamp >= room.timestamps[0] + 6.0 - 1e-9]
        assert stamps[: 2 * len(tail)] == tail + tail  # from 6 s on, twice, nothing else
        assert set(replay.published) == {"/camera/color/camera_info"}
        assert not replay.finished.is_set()  # looping until stopped
    finally:
        replay.destroy_node()
        recorder.node.destroy_node()
        executor.shutdown()
    assert replay.finished.is_set()


def test_waits_for_a_subscriber_on_every_played_topic(context, bag, room):
    rclpy.init(context=context)
    topics = ["/camera/color/camera_info", "/ground_truth/pose"]
    replay = ReplayNode(context=context, parameter_overrides=[
        Parameter("bag", value=str(bag)), Parameter("rate", value=20.0), Parameter("topics", value=topics),
        Parameter("qos", value="reliable"), Parameter("wait_for_subscribers", value=True)])
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(replay)
    recorder = None
    try:
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        assert not replay.published  # nobody listens: the 20 s bag at 20x would be over
        recorder = Recorder(context, {"/camera/color/camera_info": (CameraInfo, RELIABLE)})
        executor.add_node(recorder.node)
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        assert not replay.published  # one of the two topics still has no subscriber
        truth = Recorder(context, {"/ground_truth/pose": (PoseStamped, RELIABLE)})
        executor.add_node(truth.node)
        spin_until(executor, replay.finished.is_set, "the end of the bag")
        spin_until(executor, lambda: len(recorder.got["/camera/color/camera_info"]) == len(room), "every frame", 5)
        stamps = [conv.stamp_to_ns(m.header.stamp) for _, m in recorder.got["/camera/color/camera_info"]]
        assert stamps == [round(f.timestamp * 1e9) for f in room]  # from the first frame on
        truth.node.destroy_node()
    finally:
        replay.destroy_node()
        if recorder is not None:
            recorder.node.destroy_node()
        executor.shutdown()


def test_messages_behind_the_bag_timing_are_warned_about(context, bag):
    """At 1000x the 20 s bag is due within 20 ms: its 2400 messages cannot all be on time."""
    with played_to_the_end(context, [Parameter("bag", value=str(bag)), Parameter("rate", value=1000.0),
                                     Parameter("late_warning_ms", value=20.0),
                                     Parameter("diagnostics_period_s", value=0.05)]) as (replay, recorder):
        assert replay.counters["late"] > 0 and max(replay.lateness_ms) > 20
        assert "behind the bag's timing" in replay.last_warnings["late"] and "rate 1000" in replay.last_warnings["late"]
        behind = [s for s in recorder.statuses() if level_of(s) == WARN]
        assert behind and behind[-1].message.startswith("behind the bag's timing: ")
        assert "published over 20 ms late" in behind[-1].message
        figures = values(behind[-1])
        assert float(figures["late at most in the period (ms)"]) > 20 and int(figures["messages late"]) > 0


def test_a_bag_that_cannot_be_read_ends_the_replay_with_an_error_status(context, bag, tmp_path):
    """Garbage near the end of the database: the bag opens, its last messages cannot be read."""
    corrupt = tmp_path / "corrupt"
    shutil.copytree(bag, corrupt)
    db = next(corrupt.glob("*.db3"))
    data = bytearray(db.read_bytes())
    at = int(0.95 * len(data))
    data[at: at + 65536] = b"\xff" * 65536
    db.write_bytes(bytes(data))
    with played_to_the_end(context, [Parameter("bag", value=str(corrupt)),
                                     Parameter("rate", value=100.0)]) as (replay, recorder):
        last = recorder.statuses()[-1]
        assert level_of(last) == ERROR and values(last)["state"] == "failed"
        assert 0 < float(values(last)["position (s)"]) < 20  # it played the part it could read
        assert last.message.startswith(f"replay stopped: {corrupt}: reading failed: ")
        assert replay.last_warnings["bag"] == last.message
    shutil.rmtree(corrupt)


def test_bad_replay_requests(context, bag, tmp_path, capsys):
    rclpy.init(context=context)
    with pytest.raises(DatasetError, match="bag not found"):
        ReplayNode(context=context, parameter_overrides=[Parameter("bag", value=str(tmp_path / "none"))])
    with pytest.raises(Exception, match="/nope not in"):
        ReplayNode(context=context, parameter_overrides=[Parameter("bag", value=str(bag)),
                                                         Parameter("topics", value=["/nope"])])
    with pytest.raises(DatasetError, match="unknown message type tf2_msgs/msg/TFMessage"):
        ReplayNode(context=context, parameter_overrides=[Parameter("bag", value=str(bag)),
                                                         Parameter("topics", value=["/tf"])])
    assert cli.main(["replay", str(tmp_path / "none")]) == 2


def trajectory(messages) -> tuple[np.ndarray, np.ndarray]:
    """Stamps (s) and 4x4 poses of recorded Odometry or PoseStamped messages."""
    stamps = np.array([conv.stamp_to_ns(m.header.stamp) / 1e9 for m in messages])
    return stamps, np.stack([conv.pose_matrix(m.pose) for m in messages])


@pytest.fixture
def executable_interpreter():
    """The GIL switch interval the slam executable runs with (its main sets it)."""
    before = sys.getswitchinterval()
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    yield
    sys.setswitchinterval(before)


@pytest.mark.slow
@pytest.mark.parametrize("rate", [1.0, 4.0])
@pytest.mark.usefixtures("executable_interpreter")
def test_end_to_end_replay_into_slam(context, bag, tmp_path, rate):
    quick = tmp_path / "quick.yaml"  # a small mapping budget; bounds estimated (odom is not the room's frame)
    quick.write_text(yaml.safe_dump({"mapping": {"first_frame_iterations": 10, "iterations": 2, "n_rays": 256},
                                     "keyframes": {"every": 2}, "tracking": {"iterations": 1}}))
    rclpy.init(context=context)
    slam = SlamNodes(context=context, tracker_overrides=[
        Parameter("device", value="cpu"), Parameter("dataset_config", value="synthetic"),
        Parameter("config_files", value=[str(quick)]), Parameter("use_sim_time", value=True),
        Parameter("stats_period_s", value=0.0)],
        # Mesh and cloud once a second: the test's one executor also delivers every replayed image,
        # and on a slow 2-core machine 5 Hz of mesh messages left the 4x replay 2 tracked frames.
        mapper_overrides=[Parameter("mesh_period_s", value=1.0), Parameter("cloud_period_s", value=1.0),
                          Parameter("voxel", value=0.1)],
        cli_args=["--ros-args", "-r", "color/image:=/camera/color/image_raw", "-r",
                  "depth/image:=/camera/depth/image_raw", "-r", "color/camera_info:=/camera/color/camera_info"])
    recorder = Recorder(context, {"/odometry": (Odometry, RELIABLE), "/mesh": (MarkerArray, LATCHED),
                                  "/cloud": (PointCloud2, LATCHED), "/ground_truth/pose": (PoseStamped, RELIABLE)})
    replay = ReplayNode(context=context, parameter_overrides=[
        Parameter("bag", value=str(bag)), Parameter("rate", value=rate), Parameter("clock", value=True),
        Parameter("wait_for_subscribers", value=True), Parameter("delay", value=0.5)])
    executor = SingleThreadedExecutor(context=context)
    nodes = [*slam.nodes, recorder.node, replay]
    for node in nodes:
        executor.add_node(node)
    tracker = slam.tracker
    try:
        most_waiting = 0

        def done():
            nonlocal most_waiting
            most_waiting = max(most_waiting, sum(tracker.frames_waiting()))
            return replay.finished.is_set()

        spin_until(executor, done, "the end of the bag", timeout=120)
        spin_until(executor, lambda: tracker.counters["processed"] + tracker.counters["dropped_busy"]
                   == tracker.counters["synced"] and len(recorder.got["/odometry"]) == tracker.counters["processed"],
                   "the tracker to catch up", 60)
        spin_until(executor, lambda: recorder.got["/mesh"] and recorder.got["/cloud"], "the mesh and the cloud", 30)
        odometry = [m for _, m in recorder.got["/odometry"]]
        truth = [m for _, m in recorder.got["/ground_truth/pose"]]
        assert len(truth) == FRAMES  # the replayed ground-truth topic, recorded like the odometry
        result = ate(*trajectory(truth), *trajectory(odometry))  # TUM protocol: rigid alignment
        print(f"rate {rate}x: {len(odometry)} of {len(truth)} frames tracked, dropped "
              f"{tracker.counters['dropped_busy']}, ATE {100 * result.rmse:.2f} cm")
        assert len(odometry) >= 3 and result.n_matched == len(odometry)
        assert result.rmse < 0.03
        assert tracker.counters["state_lost"] == 0 and tracker.counters["errors"] == 0
        assert most_waiting <= 2  # bounded: one frame waiting, one prepared
        if rate == 4.0:
            assert tracker.counters["dropped_busy"] > 0
    finally:
        for node in nodes:
            executor.remove_node(node)
        slam.close()
        replay.destroy_node()
        recorder.node.destroy_node()
        executor.shutdown()
