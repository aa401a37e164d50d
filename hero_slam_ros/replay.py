"""The ``replay`` node (``hero-slam replay``, ``ros2 run hero_slam_ros replay``): a rosbag2 into ROS.

ros2 bag (rosbag2_py) is not a wheel, so this plays bags with ``rosbags``: messages are read in
time order and published as the serialized bytes they are stored as (no deserialising), each at
``t0 + (bag time - first - start_offset) / rate`` on the steady clock, with the recorded QoS
(reliability, durability, depth) of each topic (or all reliable: ``qos``), and ``/clock`` (rosgraph_msgs/Clock, the bag
time) for nodes running with ``use_sim_time`` when ``clock`` is set. ``wait_for_subscribers`` holds
the start until every played topic has a matched subscription (as ROS 1's ``rosbag play
--wait-for-subscribers``): a bag's first frames are otherwise lost to nodes still in discovery,
however long a fixed ``delay``. ``loop`` starts over at the end; otherwise the node reports and
exits when the bag is done.

For tests and benchmarks: ``published`` (messages per topic), ``lateness_ms`` (publish time
minus scheduled time of every message), ``finished`` (an Event).
"""

from __future__ import annotations

import importlib
import sys
import threading
import time
from collections import Counter
from pathlib import Path

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.rosbag2.metadata import QosDurability, QosReliability
from rosgraph_msgs.msg import Clock

from hero_slam_core.bags.sequence import open_bag
from hero_slam_core.errors import DatasetError
from hero_slam_core.timestamps import NS_PER_S

from .conversions import ns_to_stamp
from .parameters import NodeParameters, ParameterError, Spec
from .runtime import WorkerNode, run_nodes

NODE_NAME = "replay"
CLOCK_PERIOD_S = 0.025  # /clock while waiting for the next message: 40 Hz, as ros2 bag play
PROGRESS_PERIOD_S = 5.0
SUBSCRIBER_POLL_S = 0.05


def _positive(value: float) -> str | None:
    return None if value > 0 else "must be > 0"


REPLAY_SPECS: list[Spec] = [
    Spec("bag", "", "the rosbag2 folder to play", check=lambda v: None if v else "must name a bag folder"),
    Spec("rate", 1.0, "playback speed factor (2.0 = twice as fast)", check=_positive, maximum=1000.0),
    Spec("loop", False, "start over at the end of the bag"),
    Spec("clock", False, "publish /clock (the bag time) for nodes with use_sim_time"),
    Spec("start_offset", 0.0, "skip this many seconds at the start of the bag", minimum=0.0),
    Spec("delay", 0.0, "wait this many seconds before playing (lets subscribers connect)", minimum=0.0,
         maximum=3600.0),
    Spec("wait_for_subscribers", False, "start only once every played topic has a subscriber (then the delay)"),
    Spec("topics", [], "play only these topics (empty = all)"),
    Spec("qos", "recorded", "recorded: each topic's recorded QoS (cameras: best effort, which may drop large "
         "images); reliable: every topic reliable (with the tracker's qos reliable: no frame lost)",
         choices=("recorded", "reliable")),
]


def message_class(msgtype: str):
    """The rclpy class of ``pkg/msg/Name`` (DatasetError when the package is not installed)."""
    package, kind, name = (msgtype.split("/") + ["", ""])[:3]
    try:
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    except (ImportError, AttributeError, ValueError):
        raise DatasetError(f"unknown message type {msgtype}: no Python package {package} with {kind}/{name} "
                           "is installed (leave the topic out with the topics parameter)") from None


def recorded_qos(connection, force_reliable: bool = False) -> QoSProfile:
    """The QoS the topic's publisher offered when recorded (reliable, volatile, depth 10 without
    one); ``force_reliable`` keeps its durability and depth but makes it reliable."""
    profiles = getattr(connection.ext, "offered_qos_profiles", None) or []
    if not profiles:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    qos = profiles[0]
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=max(int(qos.depth), 1),
        reliability=(ReliabilityPolicy.BEST_EFFORT if qos.reliability == QosReliability.BEST_EFFORT
                     and not force_reliable else ReliabilityPolicy.RELIABLE),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if qos.durability == QosDurability.TRANSIENT_LOCAL
                    else DurabilityPolicy.VOLATILE),
    )


class ReplayNode(WorkerNode):
    """Plays a rosbag2; see the module docstring."""

    node_name = NODE_NAME
    worker_role = "replay"
    worker_join_s = 10.0

    def _setup(self) -> None:
        self.params = NodeParameters(self, REPLAY_SPECS)
        self.params.check_unknown()
        p = self.params
        self.bag = Path(p["bag"]).expanduser()
        reader = open_bag(self.bag)
        try:
            connections = list(reader.connections)
            self._start_ns, self._end_ns = reader.start_time, reader.end_time
        finally:
            reader.close()
        present = {c.topic for c in connections}
        unknown = [t for t in p["topics"] if t not in present]
        if unknown:
            raise ParameterError("topics", f"{', '.join(unknown)} not in {self.bag} (it has "
                                 f"{', '.join(sorted(present))})")
        chosen = [c for c in connections if not p["topics"] or c.topic in p["topics"]]
        self._bag_publishers = {}
        skipped = []
        for connection in chosen:
            if connection.topic in self._bag_publishers:
                continue
            try:
                kind = message_class(connection.msgtype)
            except DatasetError:
                if p["topics"]:  # asked for by name: an error
                    raise
                skipped.append(f"{connection.topic} [{connection.msgtype}]")
                continue
            self._bag_publishers[connection.topic] = self.create_publisher(
                kind, connection.topic, recorded_qos(connection, force_reliable=p["qos"] == "reliable"))
        if skipped:  # e.g. /tf: tf2_msgs has no PyPI wheel
            self._warn("types", f"not playing {', '.join(skipped)}: their message packages are not installed")
        if not self._bag_publishers:
            raise DatasetError(f"{self.bag}: nothing to play")
        self._topics = list(self._bag_publishers)
        # rclcpp's ClockQoS (best effort, depth 1), what TimeSource subscribes with: a slow
        # subscriber can never make the player wait.
        clock_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
        self._clock_pub = self.create_publisher(Clock, "/clock", clock_qos) if p["clock"] else None
        self.published: Counter[str] = Counter()
        self.lateness_ms: list[float] = []
        self.finished = threading.Event()
        self.loops = 0
        self._start_worker(self._play, "hero-slam-replay")
        duration = (self._end_ns - self._start_ns) / NS_PER_S
        self.get_logger().info(f"playing {self.bag} ({duration:.1f} s, {len(self._topics)} topics) at "
                               f"{p['rate']:g}x{', looping' if p['loop'] else ''}"
                               f"{', publishing /clock' if p['clock'] else ''}")

    def _wait_until(self, deadline: float, bag_ns: int) -> bool:
        """Sleep until ``deadline`` (monotonic), publishing /clock meanwhile; False when stopping."""
        while True:
            now = time.monotonic()
            if self._clock_pub is not None:
                ahead_ns = int((deadline - now) * self.params["rate"] * NS_PER_S)
                self._clock_pub.publish(Clock(clock=ns_to_stamp(max(bag_ns - max(ahead_ns, 0), 0))))
            if now >= deadline:
                return not self._stop
            with self._cond:
                if self._stop:
                    return False
                self._cond.wait(min(deadline - now, CLOCK_PERIOD_S if self._clock_pub else deadline - now))

    def _wait_for_subscribers(self) -> bool:
        """Until each played topic has a matched subscription (False when stopping), naming the
        topics still without one every few seconds."""
        started = time.monotonic()
        last_report = started - PROGRESS_PERIOD_S  # name them at once, then every few seconds
        while True:
            missing = [t for t, pub in self._bag_publishers.items() if pub.get_subscription_count() == 0]
            if not missing:
                self.get_logger().info(f"every topic has a subscriber after {time.monotonic() - started:.1f} s")
                return True
            if time.monotonic() - last_report >= PROGRESS_PERIOD_S:
                last_report = time.monotonic()
                self.get_logger().info(f"waiting for a subscriber on {', '.join(missing)}")
            with self._cond:
                if self._cond.wait_for(lambda: self._stop, timeout=SUBSCRIBER_POLL_S):
                    return False

    def _play(self) -> None:
        try:
            if self.params["wait_for_subscribers"] and not self._wait_for_subscribers():
                return
            with self._cond:
                self._cond.wait_for(lambda: self._stop, timeout=self.params["delay"])
            while not self._stop:
                if not self._play_once():
                    return
                self.loops += 1
                if not self.params["loop"]:
                    break
            total = sum(self.published.values())
            late = sorted(self.lateness_ms) or [0.0]
            self.get_logger().info(f"done: {total} messages from {self.bag}; published behind schedule by "
                                   f"{late[len(late) // 2]:.2f} ms median, {late[-1]:.2f} ms at most")
        except DatasetError as exc:
            self._warn("bag", f"replay stopped: {exc}", error=True)
        finally:
            self.finished.set()

    def _play_once(self) -> bool:
        rate = self.params["rate"]
        first = self._start_ns + int(self.params["start_offset"] * NS_PER_S)
        reader = open_bag(self.bag)
        try:
            wanted = [c for c in reader.connections if c.topic in self._bag_publishers]
            t0 = time.monotonic()
            last_report = t0
            for connection, t_ns, raw in reader.messages(connections=wanted, start=first):
                deadline = t0 + (t_ns - first) / NS_PER_S / rate
                if not self._wait_until(deadline, t_ns):
                    return False
                self._bag_publishers[connection.topic].publish(bytes(raw))
                self.lateness_ms.append(1000 * (time.monotonic() - deadline))
                self.published[connection.topic] += 1
                if time.monotonic() - last_report >= PROGRESS_PERIOD_S:
                    last_report = time.monotonic()
                    self.get_logger().info(f"at {(t_ns - self._start_ns) / NS_PER_S:.1f} of "
                                           f"{(self._end_ns - self._start_ns) / NS_PER_S:.1f} s, "
                                           f"{sum(self.published.values())} messages")
        except Exception as exc:  # noqa: BLE001 - a truncated bag surfaces as one of several types
            raise DatasetError(f"{self.bag}: reading failed: {exc}") from None
        finally:
            reader.close()
        return True


def main(args: list[str] | None = None) -> int:
    """``ros2 run hero_slam_ros replay --ros-args -p bag:=BAG`` / ``python -m hero_slam_ros.replay``."""
    holder: list[ReplayNode] = []

    def make():
        holder.append(ReplayNode())
        return holder

    return run_nodes(make, NODE_NAME, args, until=lambda: bool(holder) and holder[0].finished.is_set())


if __name__ == "__main__":
    sys.exit(main())
