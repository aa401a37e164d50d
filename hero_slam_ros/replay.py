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

A message published more than ``late_warning_ms`` behind its schedule is logged (the machine or
the bag's storage cannot keep up with the rate), and the node reports on ``/diagnostics`` (status
``replay: playback``) what it plays, how far it is and whether it keeps the bag's timing, once
more when it ends: OK while on schedule, WARN when behind, ERROR when the bag could not be read.

For tests and benchmarks: ``published`` (messages per topic), ``lateness_ms`` (publish time
minus scheduled time of the newest ``LATENESS_KEPT`` messages), ``finished`` (an Event).
"""

from __future__ import annotations

import importlib
import sys
import threading
import time
from collections import Counter, deque
from pathlib import Path

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.rosbag2.metadata import QosDurability, QosReliability
from rosgraph_msgs.msg import Clock

from hero_slam_core.bags.sequence import open_bag
from hero_slam_core.errors import DatasetError
from hero_slam_core.timestamps import NS_PER_S

from .conversions import ns_to_stamp
from .diagnostics import DIAGNOSTICS_SPEC, ERROR, WARN, Health
from .parameters import NodeParameters, ParameterError, Spec
from .runtime import WorkerNode, run_nodes

NODE_NAME = "replay"
CLOCK_PERIOD_S = 0.025  # /clock while waiting for the next message: 40 Hz, as ros2 bag play
PROGRESS_PERIOD_S = 5.0
SUBSCRIBER_POLL_S = 0.05
LATENESS_KEPT = 100_000  # the newest messages' lateness kept for ``lateness_ms`` (a looping replay runs for days)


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
    Spec("late_warning_ms", 100.0, "warn (log, /diagnostics) when a message is published this much behind the "
         "bag's timing (ms)", minimum=1.0, maximum=60000.0),
    DIAGNOSTICS_SPEC,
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
    worker_role = "playback"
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
            self._bag_publishers[connection.topic] = self._publisher(
                kind, connection.topic, recorded_qos(connection, force_reliable=p["qos"] == "reliable"))
        if skipped:  # e.g. /tf: tf2_msgs has no PyPI wheel
            self._warn("types", f"not playing {', '.join(skipped)}: their message packages are not installed")
        if not self._bag_publishers:
            raise DatasetError(f"{self.bag}: nothing to play")
        self._topics = list(self._bag_publishers)
        # rclcpp's ClockQoS (best effort, depth 1), what TimeSource subscribes with: a slow
        # subscriber can never make the player wait.
        clock_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
        self._clock_pub = self._publisher(Clock, "/clock", clock_qos) if p["clock"] else None
        self.published: Counter[str] = Counter()
        self.counters: Counter[str] = Counter({"errors": 0, "late": 0})
        self.lateness_ms: deque[float] = deque(maxlen=LATENESS_KEPT)
        self._period_lateness: list[float] = []  # since the last /diagnostics report (under _report_lock)
        self._report_lock = threading.Lock()
        self._phase = "starting"  # waiting, delay, playing, done or failed: what /diagnostics says
        self._failure = ""
        self._position_ns = self._start_ns
        self.hardware_id = str(self.bag)
        self.finished = threading.Event()
        self.loops = 0
        self._start_reports(0.0, p["diagnostics_period_s"])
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
            self._phase = f"waiting for a subscriber on {', '.join(missing)}" if missing else "starting"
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
            if self.params["delay"] > 0:
                self._phase = f"waiting {self.params['delay']:g} s before playing"
                with self._cond:
                    self._cond.wait_for(lambda: self._stop, timeout=self.params["delay"])
            self._phase = "playing"
            while not self._stop:
                if not self._play_once():
                    return
                self.loops += 1
                if not self.params["loop"]:
                    break
            total = sum(self.published.values())
            late = sorted(self.lateness_ms) or [0.0]
            self._phase = "done"
            self.get_logger().info(f"done: {total} messages from {self.bag}; published behind schedule by "
                                   f"{late[len(late) // 2]:.2f} ms median, {late[-1]:.2f} ms at most")
        except DatasetError as exc:
            self._failure = f"replay stopped: {exc}"
            self._phase = "failed"
            self._warn("bag", self._failure, error=True)
        finally:
            if self.params["diagnostics_period_s"] > 0 and not self._stop:
                self._guarded("diagnostics", self._publish_health)  # how it ended, before the process exits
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
                self._published(connection.topic, t_ns, 1000 * (time.monotonic() - deadline))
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

    def _published(self, topic: str, t_ns: int, late_ms: float) -> None:
        self.published[topic] += 1
        self._position_ns = t_ns
        self.lateness_ms.append(late_ms)
        with self._report_lock:
            self._period_lateness.append(late_ms)
        if late_ms > self.params["late_warning_ms"]:
            self.counters["late"] += 1
            self._warn("late", f"{topic} at {(t_ns - self._start_ns) / NS_PER_S:.2f} s published {late_ms:.0f} ms "
                       f"behind the bag's timing ({self.counters['late']} messages late so far): this machine "
                       f"or the bag's storage cannot keep up at rate {self.params['rate']:g}")

    def health(self, period: float, delta: Counter) -> Health:
        """(any thread) /diagnostics: ERROR once the bag could not be read, WARN when messages were
        published more than ``late_warning_ms`` behind the bag's timing in the period."""
        with self._report_lock:
            late, self._period_lateness = self._period_lateness, []
        duration = (self._end_ns - self._start_ns) / NS_PER_S
        position = (self._position_ns - self._start_ns) / NS_PER_S
        rate = self.params["rate"]
        summary = {"playing": f"playing {self.bag.name} at {rate:g}x: {position:.1f} of {duration:.1f} s"
                              + (f", pass {self.loops + 1}" if self.params["loop"] else ""),
                   "done": f"done: {sum(self.published.values())} messages of {self.bag.name} played"}
        health = Health(summary.get(self._phase, self._phase))
        if self._phase == "failed":
            health.problem(ERROR, self._failure)
        self._report_errors(health, period, delta)
        limit = self.params["late_warning_ms"]
        if delta["late"]:
            health.problem(WARN, f"behind the bag's timing: {delta['late']} of {len(late)} messages in the last "
                           f"{period:.3g} s published over {limit:g} ms late (at most {max(late):.0f} ms; rate "
                           f"{rate:g}x)")
        late.sort()
        health.values.update({
            "state": self._phase if self._phase in ("playing", "done", "failed") else "waiting",
            "bag": str(self.bag), "rate": f"{rate:g}", "position (s)": f"{position:.2f}",
            "duration (s)": f"{duration:.2f}", "passes completed": str(self.loops),
            "messages published": str(sum(self.published.values())), "messages in the period": str(len(late)),
            "late median in the period (ms)": f"{late[len(late) // 2]:.2f}" if late else "",
            "late at most in the period (ms)": f"{late[-1]:.2f}" if late else "",
            "messages late": str(self.counters["late"]),
        })
        return health


def main(args: list[str] | None = None) -> int:
    """``ros2 run hero_slam_ros replay --ros-args -p bag:=BAG`` / ``python -m hero_slam_ros.replay``."""
    holder: list[ReplayNode] = []

    def make():
        holder.append(ReplayNode())
        return holder

    return run_nodes(make, NODE_NAME, args, until=lambda: bool(holder) and holder[0].finished.is_set())


if __name__ == "__main__":
    sys.exit(main())
