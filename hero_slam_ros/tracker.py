"""The ``tracker`` node: an RGB-D camera's topics in, odometry and keyframes out.

A thin adapter over :class:`hero_slam_core.slam.Slam` (issue 4): messages become
:class:`~hero_slam_core.datasets.base.Frame` objects, :class:`~hero_slam_core.slam.FrameResult`
objects become messages; the parameters become a core configuration (:mod:`.parameters`).

Threads. One executor thread runs every callback: the image, depth and camera_info callbacks
only check stamps and feed the core's :class:`~hero_slam_core.sync.ApproximateTimeSynchronizer`
(not thread-safe, hence one thread per node), and the services and timers are as short. Two
worker threads own the ``Slam``: a prepare thread decodes, checks and undistorts a frame and
runs ``Slam.prepare`` (device copy, keypoints), and a track thread runs ``Slam.process`` and
publishes, so the next frame is prepared while this one is tracked (OpenCV and torch release
the GIL) and a callback never waits for either. The queues between them are bounded: with
``drop_backlog`` each holds one frame, the newest replacing a waiting one (live cameras),
except that where tracking takes many times longer than preparing (the slam executable on a
CPU) one frame is prepared per tracked frame, just in time (:func:`prepare_delay`); without,
``max_backlog`` frames wait in order for the prepare thread, the oldest dropped with a warning
on overflow (bag replay: slow the bag down when that warning shows), and one prepared frame for
the track thread.

Frames are decoded in the prepare thread, so frames dropped before it cost nothing; a reset
(service, time jump) bumps a generation number and both threads forget everything older than
it; the track thread resets the Slam. New camera_info starts a new Slam (a new trajectory).
Every output carries the colour image's header stamp as received (exact nanoseconds); the
node clock (``use_sim_time`` honoured) is only used to judge whether an input is stale.
"""

from __future__ import annotations

import math
import os
import pathlib
import statistics
import sys
import time
from collections import Counter, deque
from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np
from geometry_msgs.msg import PoseStamped, TransformStamped
from nav_msgs.msg import Odometry, Path
from rclpy.clock import Clock, ClockType
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
from std_srvs.srv import Trigger

from hero_slam_core.datasets.base import Frame
from hero_slam_core.errors import UserError
from hero_slam_core.geometry import PinholeCamera
from hero_slam_core.io import TumTrajectoryJournal, write_tum_trajectory
from hero_slam_core.parallel import run_inline_on_this_thread
from hero_slam_core.slam import STATES, FrameResult, PreparedFrame, Slam, warm_up_torch
from hero_slam_core.sync import ApproximateTimeSynchronizer

from .conversions import (
    TRACKING_VARIANCE,
    MessageError,
    append_path,
    camera_from_info,
    camera_info,
    depth_image,
    depth_to_metres,
    image_to_rgb,
    odometry,
    pose_stamped,
    rgb_image,
    stamp_to_ns,
    stamp_to_seconds,
    transform_from_pose,
)
from .diagnostics import DIAGNOSTICS_SPEC, ERROR, WARN, Health, first_line
from .parameters import (
    QOS_CHOICES,
    NodeParameters,
    Spec,
    check_output_file,
    core_config,
    core_specs,
    qos_profile,
)
from .runtime import WARNING_PERIOD_S, WorkerNode, run_nodes, segment_path

NODE_NAME = "tracker"
TRUSTED_STATES = ("init", "ok", "weak")  # states whose pose goes to pose / transform / path
_WATCHDOG_PERIOD_S = 0.25
# Tracking that takes more than this many prepare times is scheduled just in time (prepare_delay).
_LONG_TRACK_PREPARES = 4.0
_NS = 1_000_000_000
COUNTERS = (
    "color", "depth", "camera_info", "synced", "processed", "keyframes", "resets", "errors", "invalid",
    "invalid_depth_pixels", "dropped_busy", "dropped_paused", "dropped_reset", "dropped_time",
    *(f"state_{state}" for state in STATES),
)

# Outputs: reliable, volatile (what RViz and most consumers subscribe with).
OUTPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
PATH_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
KEYFRAME_QOS = OUTPUT_QOS  # the mapper must not miss a keyframe: reliable, depth 10


def prepare_delay(now: float, tracking_since: float | None, track_s: Sequence[float], prepare_s: Sequence[float],
                  slot_full: bool) -> float | None:
    """Seconds until the prepare thread should prepare the newest waiting frame (None: until the
    track thread takes or finishes a frame), for the live (``drop_backlog``) regime.

    Where tracking takes at most a few prepare times (feature_metric: 2-3) every frame is
    prepared at once, a newer one replacing a prepared frame that waits: the pipeline keeps
    latency down. Where it takes many (the slam executable on a CPU: hundreds of ms against
    15-40), preparing every frame throws most of that work away on the cores that tracking and
    mapping need, so one frame is prepared per tracked frame, just in time: from the current
    frame's start + a short track time - a long prepare time. While the track thread is busy
    with no track time measured yet (the first frame's map fit), nothing is prepared.
    """
    if tracking_since is None:
        return 0.0  # the track thread is idle: it wants a frame now
    if not track_s or not prepare_s:
        return None
    track_q1, track_median, _ = _quartiles(track_s)
    _, prepare_median, prepare_q3 = _quartiles(prepare_s)
    if track_median <= _LONG_TRACK_PREPARES * prepare_median:
        return 0.0
    if slot_full:
        return None
    return max(0.0, tracking_since + track_q1 - prepare_q3 - now)


def _quartiles(values: Sequence[float]) -> list[float]:
    """25th, 50th and 75th percentiles (numpy's linear interpolation), in pure Python: the
    prepare thread asks on every new frame, and numpy's per-call overhead is GIL time the track
    thread waits for."""
    values = list(values)
    return statistics.quantiles(values, n=4, method="inclusive") if len(values) > 1 else values * 3


def tracker_specs(profile: str) -> list[Spec]:
    """The tracker's parameters; ``profile`` is the default tracking profile (tracker: feature_metric,
    slam: hybrid)."""
    return core_specs(profile) + _TRACKER_SPECS


_TRACKER_SPECS: list[Spec] = [
    Spec("qos", "sensor_data", "input QoS: sensor_data (best effort; matches every camera driver), reliable "
         "(only reliable publishers), system_default", choices=QOS_CHOICES),
    Spec("queue_size", 10, "per-topic synchroniser queue and input history depth (messages)", minimum=1, maximum=1000),
    Spec("slop", 0.02, "largest stamp difference (s) between the colour and depth images of one frame",
         minimum=0.0, maximum=1.0),
    Spec("depth_scale", 0.0, "metres per depth unit; 0 = by encoding (16UC1: 0.001, 32FC1: 1)",
         minimum=0.0, maximum=1000.0),
    Spec("odom_frame", "odom", "frame of the published poses (header.frame_id)", check=lambda v: None if v else
         "must not be empty"),
    Spec("camera_frame", "", "child frame of odometry and transform; empty = the colour image's frame_id"),
    Spec("publish_odometry", True, "publish nav_msgs/Odometry on 'odometry' (every frame; covariance by state)"),
    Spec("publish_pose", True, "publish geometry_msgs/PoseStamped on 'pose' (tracked frames)"),
    Spec("publish_transform", True, "publish geometry_msgs/TransformStamped on 'transform' (tracked frames)"),
    Spec("publish_path", True, "publish nav_msgs/Path on 'path' (tracked frames, newest path_length)"),
    Spec("path_length", 500, "poses kept in the published path (publishing costs ~8 us per pose, only "
         "while subscribed)", read_only=False, minimum=1, maximum=100000),
    Spec("drop_backlog", True, "true: track only the newest frame while busy (live); false: every frame in "
         "order through a queue of max_backlog (bag replay)"),
    Spec("max_backlog", 30, "frames waiting for the tracker when drop_backlog is false (the oldest is dropped "
         "with a warning beyond)", minimum=1, maximum=10000),
    Spec("sync_warning_s", 5.0, "warn, naming the silent topics, when no synchronised frame arrived for this long (s)",
         read_only=False, minimum=0.01, maximum=3600.0),
    Spec("stats_period_s", 5.0, "log the tracked rate, drops and latency this often (s); 0 = never",
         minimum=0.0, maximum=3600.0),
    DIAGNOSTICS_SPEC,
    Spec("on_time_jump", "reset", "colour stamps going backwards (a restarted bag): reset = start a new "
         "trajectory, skip = ignore frames until the stamps pass the last one", read_only=False,
         choices=("reset", "skip")),
    Spec("max_forward_jump_s", 10.0, "a colour stamp this much (s) after the previous one resets tracking",
         read_only=False, minimum=0.001),
    Spec("trajectory_path", "", "write the trajectory (TUM format) here on shutdown, and each one a reset or "
         "a new camera ends as <name>.segment1.txt, .segment2 ...; empty = do not",
         read_only=False, check=check_output_file),
    Spec("trajectory_save_period_s", 10.0, "append the poses tracked since the last time to trajectory_path this "
         "often (s), so a node that is killed keeps all but its last seconds (rewritten whole, bundle-adjusted, at "
         "shutdown); 0 = only at shutdown", read_only=False, minimum=0.0, maximum=3600.0),
]
TRACKER_SPECS = tracker_specs("feature_metric")


@dataclass
class _Input:
    """One synchronised frame waiting for the worker (undecoded: dropped frames cost nothing)."""

    generation: int
    color: Image
    depth: Image
    camera: PinholeCamera  # raw camera of the matched camera_info (with its distortion)
    synced_at: float  # time.monotonic() when the synchroniser emitted it


@dataclass
class _Prepared:
    """A decoded frame after Slam.prepare, waiting for the track thread."""

    input: _Input
    slam: Slam
    prepared: PreparedFrame


def _describe(camera: PinholeCamera) -> str:
    text = f"{camera.width}x{camera.height} fx={camera.fx:g} fy={camera.fy:g} cx={camera.cx:g} cy={camera.cy:g}"
    return text + (f" D={list(camera.distortion)}" if camera.has_distortion else "")


class TrackerNode(WorkerNode):
    """Tracks an RGB-D camera with ``hero_slam_core``; see the module docstring and config/tracker.yaml.

    For tests and embedding: ``counters`` (messages received; each synchronised frame ends up
    ``processed``, ``invalid``, ``errors`` or ``dropped_busy/paused/reset``), ``warnings`` (count per
    kind) with ``last_warnings`` (text per kind) and ``last_warning``, ``last_result`` (the latest
    FrameResult). Keyword arguments go to :class:`rclpy.node.Node` (``context``,
    ``parameter_overrides``, ``cli_args``, ``namespace``...).
    """

    node_name = NODE_NAME
    worker_role = "tracking"
    worker_join_s = 30.0

    def __init__(self, profile: str = "feature_metric", in_process_mapping: bool = False,
                 sibling_parameters: Sequence[str] = (),
                 on_trajectory_end: Callable[[Slam, str], None] | None = None, **kwargs):
        """``profile``: the default of the profile parameter. ``in_process_mapping`` (the slam
        node): the Slam maps in a background thread and keyframes stay in the process (no
        keyframe/* topics). ``sibling_parameters``: names another node of the process declares
        (a ``-p`` override reaches every node of a process). ``on_trajectory_end(slam, why)``:
        called in the track thread before a reset or a new camera discards the Slam's
        trajectory and map (the slam node's mapper saves that map)."""
        self._on_trajectory_end = on_trajectory_end
        self._specs = tracker_specs(profile)
        self._in_process_mapping = in_process_mapping
        self._sibling_parameters = tuple(sibling_parameters)
        super().__init__(**kwargs)

    # ------------------------------------------------------------------ setup
    def _setup(self) -> None:
        self.params = NodeParameters(self, self._specs)
        self.params.check_unknown(self._sibling_parameters)
        self.cfg = core_config(self.params.as_dict())
        if self._in_process_mapping:  # bundle adjustment must not stall tracking
            self.cfg = replace(self.cfg, mapping=replace(self.cfg.mapping, background=True))
        p = self.params

        # Every key up front: the stats timer copies the counters while the worker updates them.
        self.counters: Counter[str] = Counter({key: 0 for key in COUNTERS})
        self.last_result: FrameResult | None = None

        # Executor-thread state.
        self._sync = ApproximateTimeSynchronizer(["color", "depth"], p["slop"], p["queue_size"],
                                                 latched_topics=["camera_info"])
        self._sync_dropped = 0  # synchroniser drops before its last reset
        self._camera: PinholeCamera | None = None  # latest valid camera_info
        self._last_color_ns: int | None = None
        self._last_set_time = time.monotonic()
        self._last_no_sync = -math.inf  # when the watchdog last warned
        self._last_rejection = ""  # why the newest invalid frame was dropped
        self._paused = False

        # Hand-off to the worker.
        self._pending: deque[_Input] = deque()
        self._generation = 0

        # Worker-thread state: prepare thread, then track thread (see _prepare_loop).
        self._preparing_slam: Slam | None = None
        self._raw_camera: PinholeCamera | None = None
        self._maps = None
        self._frame_index = 0
        self._prepared: deque[_Prepared] = deque()  # at most one (guarded by _cond)
        # Recent stage durations (s) and when the track thread took its current frame (monotonic
        # s, None while idle), for prepare_delay (guarded by _cond).
        self._stage_s = {"prepare": deque(maxlen=32), "track": deque(maxlen=32)}
        self._tracking_since: float | None = None
        self._slam: Slam | None = None
        self._applied_generation = 0
        self._segments = 0  # trajectories ended by a reset or a new camera, written as segments
        self._journal: TumTrajectoryJournal | None = None  # trajectory_path while tracking (_append_to_journal)
        self._journal_due = 0.0  # monotonic s
        self._previous: tuple[np.ndarray, float] | None = None  # last trusted pose and its stamp (s)
        self._path = Path()
        self._latency_ms: deque[float] = deque(maxlen=128)  # the last few seconds
        self._stamp_age_ms: deque[float] = deque(maxlen=128)  # image stamp to odometry publish, node clock
        self._track_ms: deque[float] = deque(maxlen=128)
        self._handoff_ms: deque[float] = deque(maxlen=128)  # slam: a keyframe's wait for the mapping queue

        qos = qos_profile(p["qos"], p["queue_size"])
        self._inputs = {
            "color": self._subscription(Image, "color/image", self._on_color, qos),
            "depth": self._subscription(Image, "depth/image", self._on_depth, qos),
            "camera_info": self._subscription(CameraInfo, "color/camera_info", self._on_camera_info, qos),
        }
        self.topics = {key: sub.topic_name for key, sub in self._inputs.items()}

        def publisher(flag, kind, name, profile=OUTPUT_QOS):
            return self._publisher(kind, name, profile) if p[flag] else None

        self._odometry_pub = publisher("publish_odometry", Odometry, "odometry")
        self._pose_pub = publisher("publish_pose", PoseStamped, "pose")
        self._transform_pub = publisher("publish_transform", TransformStamped, "transform")
        self._path_pub = publisher("publish_path", Path, "path", PATH_QOS)
        self._keyframe_pubs = {} if self._in_process_mapping else {
            "color": self._publisher(Image, "keyframe/color", KEYFRAME_QOS),
            "depth": self._publisher(Image, "keyframe/depth", KEYFRAME_QOS),
            "camera_info": self._publisher(CameraInfo, "keyframe/camera_info", KEYFRAME_QOS),
            "pose": self._publisher(PoseStamped, "keyframe/pose", KEYFRAME_QOS),
        }

        # Private services: the slam node runs a mapper with its own reset next to this one.
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.create_service(Trigger, "~/pause", self._on_pause)
        self.create_service(Trigger, "~/resume", self._on_resume)

        # Steady clock: the watchdog and the reports keep running while a bag is paused.
        self.create_timer(_WATCHDOG_PERIOD_S, self._watchdog, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._start_reports(p["stats_period_s"], p["diagnostics_period_s"])

        warm_up_torch(self.cfg)
        self._start_worker(self._prepare_loop, "hero-slam-prepare")
        self._start_worker(self._track_loop, "hero-slam-tracker")
        outputs = [name for name, pub in (("odometry", self._odometry_pub), ("pose", self._pose_pub),
                                          ("transform", self._transform_pub), ("path", self._path_pub)) if pub]
        self.get_logger().info(
            f"profile {self.cfg.tracking.profile} on {self.cfg.device}; inputs {', '.join(self.topics.values())} "
            f"({p['qos']} QoS, slop {p['slop']} s); outputs {', '.join(outputs) or 'none'} in frame "
            f"'{p['odom_frame']}', keyframes {'mapped in-process' if self._in_process_mapping else 'on keyframe/*'}; "
            f"{'newest frame only while busy' if p['drop_backlog'] else 'every frame in order'}"
        )

    # ------------------------------------------------------------------ warnings
    def _reject(self, kind: str, text: str) -> None:
        self.counters["invalid"] += 1
        self._last_rejection = text
        self._warn(kind, text + "; frame dropped")

    # ------------------------------------------------------------------ callbacks (executor thread)
    def _on_color(self, msg: Image) -> None:
        self.counters["color"] += 1
        ns = stamp_to_ns(msg.header.stamp)
        last = self._last_color_ns
        if last is not None and ns < last:
            back = (last - ns) / _NS
            if self.params["on_time_jump"] == "skip":
                self.counters["dropped_time"] += 1
                self._warn("time_backwards", f"colour image stamp went back {back:.3f} s ({last / _NS:.6f} -> "
                           f"{ns / _NS:.6f}): skipping frames until the stamps pass {last / _NS:.6f} "
                           "(on_time_jump: skip)")
                return
            self._warn("time_backwards", f"colour image stamp went back {back:.3f} s ({last / _NS:.6f} -> "
                       f"{ns / _NS:.6f}; a restarted bag?): starting a new trajectory (on_time_jump: reset)")
            self._restart()
        elif last is not None and ns - last > self.params["max_forward_jump_s"] * _NS:
            self._warn("time_forward", f"colour image stamp jumped {(ns - last) / _NS:.3f} s ahead ({last / _NS:.6f} "
                       f"-> {ns / _NS:.6f}, more than max_forward_jump_s = {self.params['max_forward_jump_s']} s): "
                       "starting a new trajectory")
            self._restart()
        self._last_color_ns = ns
        self._feed("color", ns / _NS, msg)

    def _on_depth(self, msg: Image) -> None:
        self.counters["depth"] += 1
        self._feed("depth", stamp_to_ns(msg.header.stamp) / _NS, msg)

    def _on_camera_info(self, msg: CameraInfo) -> None:
        self.counters["camera_info"] += 1
        try:
            camera = camera_from_info(msg)
        except (MessageError, UserError) as exc:
            self._warn("camera_info", f"camera_info on {self.topics['camera_info']} ignored: {exc}")
            return
        self._camera = camera
        self._feed("camera_info", 0.0, camera)

    def _feed(self, topic: str, stamp: float, item) -> None:
        for _, items in self._sync.add(topic, stamp, item):
            self._on_set(items)

    def _on_set(self, items: dict) -> None:
        self.counters["synced"] += 1
        self._last_set_time = time.monotonic()
        if self._paused:
            self.counters["dropped_paused"] += 1
            return
        item = _Input(self._generation, items["color"], items["depth"], items["camera_info"], time.monotonic())
        dropped, overflow = 0, False
        with self._cond:
            if self.params["drop_backlog"]:
                dropped = len(self._pending)
                self._pending.clear()
            elif len(self._pending) >= self.params["max_backlog"]:
                self._pending.popleft()
                dropped, overflow = 1, True
            self._pending.append(item)
            self._cond.notify_all()
        self.counters["dropped_busy"] += dropped
        if overflow:
            self._warn("backlog", f"the tracker is behind by max_backlog = {self.params['max_backlog']} frames: "
                       "dropped the oldest; play the input slower (ros2 bag play --rate) or raise max_backlog")

    def _restart(self) -> None:
        """Forget synchroniser state and queued frames; the worker resets the Slam before the next frame."""
        self._sync_dropped += sum(self._sync.dropped.values())
        self._sync.reset()
        if self._camera is not None:  # camera_info may have been published once (latched)
            self._sync.add("camera_info", 0.0, self._camera)
        self._last_color_ns = None
        self.request_reset()

    def request_reset(self) -> None:
        """Drop the queued frames; the worker resets the Slam (map included) before the next frame.

        Thread-safe (the slam node's mapper calls it from its reset service)."""
        with self._cond:
            self._generation += 1
            waiting = len(self._pending) + len(self._prepared)
            self._pending.clear()
            self._prepared.clear()
            self._cond.notify_all()
            self.counters["dropped_reset"] += waiting
            self.counters["resets"] += 1

    @property
    def slam(self) -> Slam | None:
        """The core system (None before the first frame; replaced when camera_info changes)."""
        return self._slam

    def _on_reset(self, request, response):
        self._restart()
        response.success = True
        response.message = "tracking reset: the next frame starts a new trajectory at the identity pose"
        self.get_logger().info(response.message)
        return response

    def _on_pause(self, request, response):
        response.success = True
        if self._paused:
            response.message = "already paused"
            return response
        self._paused = True
        with self._cond:
            waiting = len(self._pending) + len(self._prepared)
            self._pending.clear()
            self._prepared.clear()
            self._cond.notify_all()
        self.counters["dropped_paused"] += waiting
        response.message = "paused: incoming frames are dropped until resume"
        self.get_logger().info(response.message)
        return response

    def _on_resume(self, request, response):
        response.success = True
        if not self._paused:
            response.message = "not paused"
            return response
        self._paused = False
        response.message = f"resumed ({self.counters['dropped_paused']} frames dropped while paused so far)"
        self.get_logger().info(response.message)
        return response

    # ------------------------------------------------------------------ timers (executor thread)
    def _watchdog(self) -> None:
        limit = self.params["sync_warning_s"]
        now_steady = time.monotonic()
        idle = now_steady - self._last_set_time
        if idle < limit or now_steady - self._last_no_sync < limit:
            return
        self._last_no_sync = now_steady
        self._warn("no_sync", self._no_sync_text(idle), period=max(limit, WARNING_PERIOD_S))

    def _no_sync_text(self, idle: float) -> str:
        """(executor thread) What keeps frames from being synchronised, ``idle`` s after the last one."""
        now = self.get_clock().now().nanoseconds / _NS  # the stamps' clock (simulated with a bag)
        waiting = [self.topics[t] for t in self._sync.waiting_for(now, max_age=self.params["sync_warning_s"])]
        dropped = self._sync_dropped + sum(self._sync.dropped.values())
        if waiting:
            text = f"no synchronised frame for {idle:.1f} s: waiting for {', '.join(waiting)}"
        else:
            text = (f"no synchronised frame for {idle:.1f} s although every input delivers: no colour and depth "
                    f"stamps lie within slop = {self.params['slop']} s of each other")
        if dropped:
            text += f" (the synchroniser has dropped {dropped} unmatched messages so far)"
        return text

    def latency_ms(self) -> dict[str, float]:
        """Median latencies of the last 128 frames (NaN before the first): ``stamp_to_odometry``
        (image stamp to odometry publish on the node clock: transport and queueing before
        synchronisation included, so meaningful where the camera stamps with this host's clock,
        or for a bag played with /clock) and ``sync_to_publish`` (synchronised to published)."""
        return {"stamp_to_odometry": float(np.median(self._stamp_age_ms)) if self._stamp_age_ms else math.nan,
                "sync_to_publish": float(np.median(self._latency_ms)) if self._latency_ms else math.nan}

    def _counts(self) -> Counter:
        counts = Counter(self.counters)
        counts["dropped_sync"] = self._sync_dropped + sum(self._sync.dropped.values())
        return counts

    def _log_stats(self) -> None:
        period, delta = self._stats_window.advance(self._counts())
        if not delta["color"] and not delta["processed"]:
            return  # nothing arrived: the watchdog says what is missing
        dropped = {k: delta[f"dropped_{k}"] for k in ("busy", "paused", "sync", "time")}
        dropped["invalid"] = delta["invalid"]
        latency = {k: "-" if math.isnan(v) else f"{v:.0f}" for k, v in self.latency_ms().items()}
        track = (f"{np.median(self._track_ms):.0f} (p90 {np.percentile(self._track_ms, 90):.0f})"
                 if self._track_ms else "-")
        states = ", ".join(f"{s} {delta[f'state_{s}']}" for s in ("ok", "weak", "lost") if delta[f"state_{s}"])
        handoff = (f", mapping hand-off {np.median(self._handoff_ms):.0f} ms (max {max(self._handoff_ms):.0f})"
                   if self._handoff_ms else "")
        self.get_logger().info(
            f"{delta['processed'] / period:.1f} frames/s tracked of {delta['color'] / period:.1f}/s received "
            f"({states or 'none tracked'}); dropped in the last {period:.0f} s: {sum(dropped.values())} "
            f"({', '.join(f'{k} {v}' for k, v in dropped.items())}); median track {track} ms, "
            f"stamp-to-odometry {latency['stamp_to_odometry']} ms, sync-to-publish {latency['sync_to_publish']} ms"
            f"{handoff}"
        )

    def health(self, period: float, delta: Counter) -> Health:
        """(executor thread) /diagnostics: ERROR while lost or after a failure, WARN while paused,
        without input, weak, rejecting frames or dropping most of them; the rates and latency."""
        result = self.last_result
        state = result.state if result is not None else "none"
        rate, received = delta["processed"] / period, delta["color"] / period
        if delta["processed"]:
            summary = f"tracking {rate:.1f} frames/s ({state})"
        elif result is not None:
            summary = f"no frame tracked in the last {period:.3g} s (the last: {state})"
        else:
            summary = "waiting for the first frame"
        health = Health(summary)
        self._report_errors(health, period, delta)
        if state == "lost":
            health.problem(ERROR, first_line(self.last_warnings.get("lost", "tracking lost")))
        elif delta["state_lost"]:
            health.problem(WARN, f"{delta['state_lost']} frames lost in the last {period:.3g} s, tracking again")
        if state == "weak":
            health.problem(WARN, "tracking weak: few verified matches or a high residual")
        if state == "skipped":
            health.problem(WARN, first_line(self.last_warnings.get("skipped", "frame skipped")))
        if self._paused:
            health.problem(WARN, "paused: frames are dropped until ~/resume")
        idle = time.monotonic() - self._last_set_time
        if idle >= self.params["sync_warning_s"]:
            health.problem(WARN, self._no_sync_text(idle))
        if delta["invalid"]:
            health.problem(WARN, f"{delta['invalid']} frames rejected in the last {period:.3g} s, the last: "
                           f"{self._last_rejection}")
        if delta["dropped_busy"] > delta["processed"]:  # slower than half the input rate
            health.problem(WARN, f"tracking {rate:.1f} of {received:.1f} frames/s received: the others are "
                           "dropped while busy")
        latency = self.latency_ms()
        dropped = sum(delta[f"dropped_{k}"] for k in ("busy", "paused", "sync", "time", "reset"))
        health.values.update({
            "profile": self.cfg.tracking.profile, "state": state,
            "frames tracked per s": f"{rate:.1f}", "frames received per s": f"{received:.1f}",
            "frames dropped in the period": str(dropped),
            "median track ms": f"{np.median(self._track_ms):.1f}" if self._track_ms else "-",
            **{f"{name.replace('_', ' ')} ms": "-" if math.isnan(ms) else f"{ms:.1f}" for name, ms in latency.items()},
            "frames tracked": str(self.counters["processed"]), "frames lost": str(self.counters["state_lost"]),
            "keyframes": str(self.counters["keyframes"]), "resets": str(self.counters["resets"]),
        })
        return health

    # ------------------------------------------------------------------ worker threads
    # Two stages, so that the next frame's decoding and keypoints overlap this frame's tracking:
    # the prepare thread takes _pending (decode, checks, undistort, Slam.prepare) into _prepared;
    # the track thread takes _prepared (Slam.process, publishing). Only the track thread calls
    # process / reset / finish on a Slam; the prepare thread creates one per camera, and the
    # track thread switches to it (finishing the old one) with the first frame prepared for it.

    def _prepare_delay(self) -> float | None:
        """(under _cond) Seconds until the next pending frame is prepared (None: wait to be notified)."""
        if not self._pending:
            return None
        if not self.params["drop_backlog"]:
            return 0.0  # every frame in order: _prepare waits for the free slot
        return prepare_delay(time.monotonic(), self._tracking_since, self._stage_s["track"],
                             self._stage_s["prepare"], bool(self._prepared))

    def _prepare_loop(self) -> None:
        # This thread already runs beside the track thread: Slam.prepare's side jobs run inline.
        run_inline_on_this_thread()
        while True:
            with self._cond:
                while not self._stop and (delay := self._prepare_delay()) != 0.0:
                    self._cond.wait(0.5 if delay is None else min(delay, 0.5))
                if self._stop:
                    return
                item = self._pending.popleft()
            start = time.monotonic()
            if not self._guarded("preparing a frame", lambda: self._prepare(item)):
                return
            with self._cond:
                self._stage_s["prepare"].append(time.monotonic() - start)

    def _prepare(self, item: _Input) -> None:
        if item.generation != self._generation:
            self.counters["dropped_reset"] += 1
            return
        decoded = self._decode(item)
        if decoded is None:
            return
        slam, frame = decoded
        prepared = _Prepared(item, slam, slam.prepare(frame))
        dropped = 0
        with self._cond:
            if self.params["drop_backlog"]:
                dropped = len(self._prepared)
                self._prepared.clear()
            else:  # every frame in order: wait for the track thread
                while self._prepared and not self._stop:
                    self._cond.wait(0.5)
            self._prepared.append(prepared)
            self._cond.notify_all()
        self.counters["dropped_busy"] += dropped

    def _track_loop(self) -> None:
        while True:
            with self._cond:
                while not self._stop and not self._prepared and self._applied_generation == self._generation:
                    self._cond.wait(0.5)
                if self._stop:
                    return
                generation = self._generation
                item = None if self._applied_generation != generation else self._prepared.popleft()
                start = self._tracking_since = time.monotonic()
                self._cond.notify_all()  # the prepare thread may wait for the free slot
            if item is None:
                step = lambda: self._apply_reset(generation)  # noqa: E731
            else:
                step = lambda: self._track(item)  # noqa: E731
            if not self._guarded("tracking", step):
                return
            with self._cond:
                self._tracking_since = None
                if item is not None:
                    self._stage_s["track"].append(time.monotonic() - start)
                self._cond.notify_all()  # idle: the prepare thread may be waiting for this

    def _apply_reset(self, generation: int) -> None:
        self._applied_generation = generation
        if self._slam is not None:
            self._save_ended_trajectory("reset")
            self._slam.reset()
        self._clear_outputs()

    def _clear_outputs(self) -> None:
        self._previous = None
        self._path = Path()
        self._path.header.frame_id = self.params["odom_frame"]
        if self._path_pub is not None:
            self._path_pub.publish(self._path)  # an empty path clears RViz's display

    def _slam_for(self, camera: PinholeCamera) -> Slam | None:
        """(prepare thread) The Slam for ``camera``: created on the first frame and when camera_info changes."""
        if self._preparing_slam is not None and camera == self._raw_camera:
            return self._preparing_slam
        try:
            slam = Slam(self.cfg, camera.without_distortion())
        except UserError as exc:
            self._reject("slam", f"cannot start tracking with this configuration: {exc}")
            return None
        if self._preparing_slam is not None:
            self._warn("camera_changed", f"camera_info changed ({_describe(self._raw_camera)} -> "
                       f"{_describe(camera)}): starting a new trajectory")
        self._preparing_slam, self._raw_camera = slam, camera
        self._maps = camera.undistort_maps() if camera.has_distortion else None  # once per camera
        self.get_logger().info(f"tracking with camera {_describe(camera)}")
        return slam

    def _decode(self, item: _Input) -> tuple[Slam, Frame] | None:
        """(prepare thread) The message pair as an undistorted core Frame, or None (warned)."""
        stamp = item.color.header.stamp
        seconds = stamp_to_seconds(stamp)
        where = f"frame at t={seconds:.6f}"
        try:
            color = image_to_rgb(item.color)
        except MessageError as exc:
            return self._reject("color", f"colour image on {self.topics['color']} ({where}): {exc}")
        scale = self.params["depth_scale"] or None
        try:
            depth, invalid = depth_to_metres(item.depth, scale)
        except MessageError as exc:
            return self._reject("depth", f"depth image on {self.topics['depth']} ({where}): {exc}")
        (ch, cw), (dh, dw) = color.shape[:2], depth.shape
        if (ch, cw) != (dh, dw):
            return self._reject("size", f"{where}: colour image {cw}x{ch} and depth image {dw}x{dh} differ in size")
        camera = item.camera
        if (cw, ch) != (camera.width, camera.height):
            return self._reject("size", f"{where}: images are {cw}x{ch} but camera_info says "
                                f"{camera.width}x{camera.height}")
        slam = self._slam_for(camera)
        if slam is None:
            return None
        if invalid:
            self.counters["invalid_depth_pixels"] += invalid
            self._warn("depth_values", f"{where}: {invalid} depth pixels are NaN, infinite or negative; "
                       "treated as missing (0)")
        color, depth = camera.undistort(color, depth, self._maps)
        depth_offset = (stamp_to_ns(item.depth.header.stamp) - stamp_to_ns(stamp)) / _NS
        frame = Frame(self._frame_index, seconds, color, depth, slam.camera, depth_offset=depth_offset)
        self._frame_index += 1  # unique within the node's life (a Slam keys its trajectory by it)
        return slam, frame

    def _track(self, item: _Prepared) -> None:
        """(track thread) Track a prepared frame with its Slam and publish the result."""
        if item.input.generation != self._applied_generation:
            self.counters["dropped_reset"] += 1
            return
        if item.slam is not self._slam:  # the first frame of a new camera
            if self._slam is not None:
                self.counters["resets"] += 1
                self._slam.finish()
                self._save_ended_trajectory("new camera")
                self._clear_outputs()
            self._slam = item.slam
        result = self._slam.process(item.prepared)
        if item.input.generation != self._generation:
            self.counters["dropped_reset"] += 1  # reset while tracking: the result belongs to the old trajectory
            return
        self._publish(result, item.prepared.frame, item.input)
        self._append_to_journal()

    def _append_to_journal(self) -> None:
        """(track thread) Every ``trajectory_save_period_s``, append the poses tracked since the last
        time to ``trajectory_path``: a node that is killed (no shutdown) keeps its trajectory up to then."""
        period, path = self.params["trajectory_save_period_s"], self._trajectory_file()
        now = time.monotonic()
        if period <= 0 or path is None or now < self._journal_due:
            return
        self._journal_due = now + period
        if self._journal is not None and self._journal.path != path:  # the parameter was changed
            self._keep_journal_as(None)
        if self._journal is None:
            self._journal = TumTrajectoryJournal(self._claim(path))
        try:
            self._journal.append(*self._slam.trajectory(start=self._journal.rows))
        except (OSError, UserError) as exc:
            self._journal.close()
            self._journal = None  # the next time starts the file anew, from the first pose
            self._warn("trajectory_save", f"cannot append the trajectory to {path}: {exc}; trying again in "
                       f"{period:g} s and at shutdown")

    def _child_frame(self, image_frame: str) -> str:
        name = self.params["camera_frame"] or image_frame
        if name:
            return name
        self._warn("frame_id", "colour images carry no frame_id and camera_frame is empty: using 'camera'",
                   period=math.inf)
        return "camera"

    def _publish(self, result: FrameResult, frame: Frame, item: _Input) -> None:
        # Before the outputs: whoever receives them finds the result and the counts up to date.
        self.last_result = result
        self.counters["processed"] += 1
        self.counters[f"state_{result.state}"] += 1
        stamp = item.color.header.stamp
        seconds = frame.timestamp
        odom, child, state = self.params["odom_frame"], self._child_frame(item.color.header.frame_id), result.state
        self.hardware_id = item.color.header.frame_id  # /diagnostics: the camera the frames come from
        if state == "lost":
            self._warn("lost", f"tracking lost at t={seconds:.6f} ({result.message or 'no verified pose'}): "
                       f"odometry covariance is {TRACKING_VARIANCE['lost']:g} until it recovers")
        elif state == "skipped":
            self._warn("skipped", f"frame at t={seconds:.6f} not tracked: {result.message}")
        pose = pose_stamped(result.pose, stamp, odom)  # one rotation conversion for every output
        if self._odometry_pub is not None:
            twist_from = self._previous if state != "skipped" else None
            try:
                msg = odometry(result.pose, stamp, odom, child, state, twist_from, pose_msg=pose.pose)
            except ValueError:  # no positive time step since the previous pose
                msg = odometry(result.pose, stamp, odom, child, state, pose_msg=pose.pose)
            self._odometry_pub.publish(msg)
            self._stamp_age_ms.append((self.get_clock().now().nanoseconds - stamp_to_ns(stamp)) / 1e6)
        if state in TRUSTED_STATES:
            self._previous = (result.pose, seconds)
            if self._pose_pub is not None:
                self._pose_pub.publish(pose)
            if self._transform_pub is not None:
                self._transform_pub.publish(transform_from_pose(pose, child))
            if self._path_pub is not None:
                append_path(self._path, pose, self.params["path_length"])
                if self._path_pub.get_subscription_count():
                    self._path_pub.publish(self._path)
            if result.is_keyframe:
                self._publish_keyframe(frame, pose, child)
        self._latency_ms.append(1000 * (time.monotonic() - item.synced_at))
        if "track_ms" in result.timings_ms:
            self._track_ms.append(result.timings_ms["track_ms"])
        if self._slam.uses_field and result.timings_ms.get("map_ms", 0.0) > 0.0:  # handed to mapping
            self._handoff_ms.append(result.timings_ms["map_ms"])

    def _publish_keyframe(self, frame: Frame, pose: PoseStamped, child: str) -> None:
        """Undistorted colour (rgb8), depth (32FC1 m), their camera and the pose, one stamp for all."""
        pubs = self._keyframe_pubs
        if not pubs:
            self.counters["keyframes"] += 1  # mapped in-process by the Slam
            return
        if not any(pub.get_subscription_count() for pub in pubs.values()):
            return
        stamp = pose.header.stamp
        self.counters["keyframes"] += 1
        pubs["camera_info"].publish(camera_info(frame.camera, stamp, child))
        pubs["color"].publish(rgb_image(frame.color, stamp, child))
        pubs["depth"].publish(depth_image(frame.depth, stamp, child, encoding="32FC1"))
        pubs["pose"].publish(pose)

    # ------------------------------------------------------------------ shutdown
    def _write_outputs(self) -> None:
        """Finish the core's queued work and write the trajectory (``trajectory_path``)."""
        if self._slam is not None:
            try:
                self._slam.finish()
            except Exception as exc:  # noqa: BLE001
                self._shutdown_logger().error(f"finishing tracking failed: {exc}")
        if self._journal is not None:
            self._journal.close()  # replaced by the whole trajectory, or kept should that write fail
        path = self._trajectory_file()
        if path is not None and not self._write_trajectory(path, self._shutdown_logger()) and self._journal is not None:
            self._shutdown_logger().warning(f"{path} keeps the {self._journal.rows} poses appended while tracking")

    def _save_ended_trajectory(self, why: str) -> None:
        """(track thread) A reset or a new camera ends the trajectory: keep it as the next numbered segment.

        The segments go next to ``trajectory_path`` (``trajectory.segment1.txt``, ...), so a
        restarted bag or a reset service call loses nothing; the trajectory still running at
        shutdown goes to ``trajectory_path`` itself."""
        if self._slam is None or not self._slam.frame_count:
            return
        self._segments += 1
        path = self._trajectory_file()
        if path is not None:
            self.get_logger().info(f"the trajectory ends ({why}): keeping it as segment {self._segments}")
            segment = segment_path(path, self._segments)
            written = self._write_trajectory(segment, self.get_logger())
            if self._journal is not None:  # trajectory_path belongs to the next trajectory
                self._keep_journal_as(None if written else segment)
        if self._on_trajectory_end is not None:
            self._on_trajectory_end(self._slam, why)

    def _trajectory_file(self) -> pathlib.Path | None:
        """``trajectory_path`` with ``~`` expanded (a ROS parameter reaches the node unexpanded), or None."""
        path = self.params["trajectory_path"]
        return pathlib.Path(path).expanduser() if path else None

    def _keep_journal_as(self, segment: pathlib.Path | None) -> None:
        """(track thread) Stop appending to trajectory_path: delete the file (``segment`` None: the
        trajectory was written elsewhere) or, when writing the segment failed (a full disk), move the
        poses appended so far there, which needs no space."""
        journal, self._journal = self._journal, None
        if segment is None:
            journal.discard()
            return
        journal.close()
        try:
            os.replace(journal.path, segment)
        except OSError as exc:
            self.get_logger().error(f"cannot move {journal.path} to {segment}: {exc}")
            return
        self.get_logger().warning(f"kept the {journal.rows} poses appended while tracking as {segment}")

    def _write_trajectory(self, path: pathlib.Path, log) -> bool:
        """The Slam's trajectory (since its last reset), BA-corrected, to ``path`` (TUM format);
        False when there was nothing to write or writing failed (logged)."""
        stamps, poses = self._slam.trajectory() if self._slam is not None else (np.zeros(0), np.zeros((0, 4, 4)))
        if not len(stamps):
            log.info(f"no tracked frames: {path} not written")
            return False
        try:
            write_tum_trajectory(self._claim(path), stamps, poses)
        except (OSError, UserError) as exc:
            log.error(f"cannot write the trajectory to {path}: {exc}")
            return False
        log.info(f"wrote {len(stamps)} poses (TUM format) to {path}")
        return True



def main(args: list[str] | None = None) -> int:
    """``ros2 run hero_slam_ros tracker`` / ``python -m hero_slam_ros.tracker``; returns the exit status."""
    return run_nodes(lambda: [TrackerNode()], NODE_NAME, args)


if __name__ == "__main__":
    sys.exit(main())
