"""The ``tracker`` node: an RGB-D camera's topics in, odometry and keyframes out.

A thin adapter over :class:`hero_slam_core.slam.Slam` (issue 4): messages become
:class:`~hero_slam_core.datasets.base.Frame` objects, :class:`~hero_slam_core.slam.FrameResult`
objects become messages; the parameters become a core configuration (:mod:`.parameters`).

Threads. One executor thread runs every callback: the image, depth and camera_info callbacks
only check stamps and feed the core's :class:`~hero_slam_core.sync.ApproximateTimeSynchronizer`
(not thread-safe, hence one thread per node), and the services and timers are as short. A
:class:`~hero_slam_core.live_pipeline.LivePipeline` owns the Slam on two worker threads: its
prepare stage decodes, checks and undistorts a frame and runs ``Slam.prepare``, its track stage
runs ``Slam.process`` and publishes; with ``drop_backlog`` the newest frame replaces a waiting
one (live cameras), without it ``max_backlog`` frames wait in order (bag replay: slow the bag
down when the overflow warning shows).

Frames are decoded in the prepare stage, so frames dropped before it cost nothing; a reset
(service, time jump) makes both stages forget every waiting frame, and the track stage resets
the Slam. New camera_info starts a new Slam (a new trajectory).
Every output carries the colour image's header stamp as received (exact nanoseconds); the
node clock (``use_sim_time`` honoured) is only used to judge whether an input is stale.
"""

from __future__ import annotations

import math
import os
import pathlib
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
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_srvs.srv import Trigger

from hero_slam_core.binning import bin_colour, bin_depth, binning_factor
from hero_slam_core.datasets.base import Frame
from hero_slam_core.errors import UserError
from hero_slam_core.geometry import PinholeCamera
from hero_slam_core.io import TumTrajectoryJournal, write_tum_trajectory
from hero_slam_core.live_pipeline import LivePipeline
from hero_slam_core.slam import STATES, FrameResult, PreparedFrame, Slam, warm_up_torch
from hero_slam_core.sync import ApproximateTimeSynchronizer

from .conversions import (
    TRACKING_VARIANCE,
    MessageError,
    append_path,
    camera_from_info,
    camera_info,
    compressed_depth_to_metres,
    compressed_to_rgb,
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
_NS = 1_000_000_000
_AHEAD_OF_THE_CLOCK_NS = _NS  # colour stamps later than this node's clock by more: warned about
COUNTERS = (
    "color", "depth", "camera_info", "synced", "processed", "keyframes", "resets", "errors", "invalid",
    "invalid_depth_pixels", "dropped_busy", "dropped_paused", "dropped_reset", "dropped_time", "stamps_ahead",
    *(f"state_{state}" for state in STATES),
)

# Outputs: reliable, volatile (what RViz and most consumers subscribe with).
OUTPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
PATH_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
KEYFRAME_QOS = OUTPUT_QOS  # the mapper must not miss a keyframe: reliable, depth 10


def tracker_specs(profile: str) -> list[Spec]:
    """The tracker's parameters; ``profile`` is the default tracking profile (tracker: feature_metric,
    slam: hybrid)."""
    return core_specs(profile) + _TRACKER_SPECS


_TRACKER_SPECS: list[Spec] = [
    Spec("qos", "sensor_data", "input QoS: sensor_data (best effort; matches every camera driver), reliable "
         "(only reliable publishers), system_default", choices=QOS_CHOICES),
    Spec("image_transport", "raw", "raw: sensor_msgs/Image on color/image and depth/image; compressed: "
         "image_transport's compressed colour (JPEG or PNG) on color/image/compressed and compressedDepth "
         "(PNG or RVL) on depth/image/compressedDepth, as recorded bags often carry them",
         choices=("raw", "compressed")),
    Spec("queue_size", 10, "per-topic synchroniser queue and input history depth (messages)", minimum=1, maximum=1000),
    Spec("slop", 0.02, "largest stamp difference (s) between the colour and depth images of one frame",
         minimum=0.0, maximum=1.0),
    Spec("target_width", 640, "frames are binned (each f x f block of pixels averaged) by the whole factor f "
         "that brings their width nearest this before tracking, the intrinsics with them, and keyframes go to "
         "the mapper binned (0 = as received): the profiles are tuned at 640x480, and a 1280x720 frame costs "
         "the per-pixel stages three times as much", minimum=0, maximum=100000),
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
    """One synchronised frame waiting for the prepare stage (undecoded: dropped frames cost nothing)."""

    color: Image
    depth: Image
    camera: PinholeCamera  # raw camera of the matched camera_info (with its distortion)
    synced_at: float  # time.monotonic() when the synchroniser emitted it


@dataclass
class _Prepared:
    """A decoded frame after Slam.prepare, waiting for the track stage."""

    input: _Input
    slam: Slam
    prepared: PreparedFrame


_PLAUSIBLE_STAMP_AGE_MS = 60_000.0  # beyond, the image stamps come from another clock


def stamp_age_text(ms: float) -> str:
    """The stats line's stamp-to-odometry: milliseconds, or what an implausible age means (a bag
    played without /clock carries its recording's stamps, years behind this node's clock)."""
    if math.isnan(ms):
        return "- ms"
    if abs(ms) <= _PLAUSIBLE_STAMP_AGE_MS:
        return f"{ms:.0f} ms"
    seconds = abs(ms) / 1000
    unit, size = next((u, n) for u, n in (("years", 365.25 * 86400), ("days", 86400), ("h", 3600), ("min", 60))
                      if seconds >= n)
    where = "behind" if ms > 0 else "ahead of"
    return (f"- (the image stamps are {seconds / size:.1f} {unit} {where} this node's clock: a bag played without "
            "/clock? hero-slam replay --clock with use_sim_time:=true)")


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
        called in the track stage before a reset or a new camera discards the Slam's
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

        # The worker stages (only the track stage calls process / reset / finish on a Slam; the
        # prepare stage creates one per camera, and the track stage switches to it, finishing the
        # old one, with the first frame prepared for it).
        self._pipeline: LivePipeline[_Input, _Prepared, FrameResult] = LivePipeline(
            self._prepare, self._track, self._deliver, self._apply_reset, newest_only=p["drop_backlog"],
            max_backlog=p["max_backlog"], guard=self._guarded, counters=self.counters,
            opencv_on_callers=not self._in_process_mapping)
        # Prepare-stage state.
        self._preparing_slam: Slam | None = None
        self._raw_camera: PinholeCamera | None = None
        self._binning = 1  # target_width's factor for the raw camera
        self._maps = None
        self._frame_index = 0
        # Track-stage state.
        self._slam: Slam | None = None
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
        self._compressed = p["image_transport"] == "compressed"
        # image_transport's names: the remapped image topic and the transport's suffix after it.
        images = {"color": "color/image", "depth": "depth/image"}
        if self._compressed:
            images = {"color": f"{self.resolve_topic_name('color/image')}/compressed",
                      "depth": f"{self.resolve_topic_name('depth/image')}/compressedDepth"}
        image_type = CompressedImage if self._compressed else Image
        self._inputs = {
            "color": self._subscription(image_type, images["color"], self._on_color, qos),
            "depth": self._subscription(image_type, images["depth"], self._on_depth, qos),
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
        self._pipeline.start(self._start_worker)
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
        self._warn_if_ahead_of_the_clock(ns)
        self._last_color_ns = ns
        self._feed("color", ns / _NS, msg)

    def _warn_if_ahead_of_the_clock(self, ns: int) -> None:
        """A frame stamped in this node's future was taken by a clock that is not this node's:
        tracked as stamped (its stamps order the frames), but whoever pairs its outputs with
        other data by time should know (counted in ``stamps_ahead``, a WARN on /diagnostics)."""
        now = self.get_clock().now().nanoseconds
        if ns - now <= _AHEAD_OF_THE_CLOCK_NS:
            return
        self.counters["stamps_ahead"] += 1
        ahead = (ns - now) / _NS
        if not self.get_parameter("use_sim_time").value:
            cause = ("the camera's clock is not this machine's: synchronise them (chrony, PTP), or stamp the images "
                     "on this machine")
        elif now == 0:
            cause = "no /clock message has arrived yet (use_sim_time is set: a bag played with --clock publishes it)"
        elif ahead <= self.params["max_forward_jump_s"]:
            cause = "the frames run ahead of /clock (is it published often enough for the playback rate?)"
        else:
            cause = "the images carry stamps of another clock than /clock's"
        self._warn("time_future", f"colour image stamped {ahead:.3f} s ahead of this node's clock ({ns / _NS:.6f} "
                   f"against {now / _NS:.6f}): {cause}; tracked as stamped")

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
        if self._pipeline.submit(_Input(items["color"], items["depth"], items["camera_info"], time.monotonic())):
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
        self._pipeline.reset()
        self.counters["resets"] += 1

    def frames_waiting(self) -> tuple[int, int]:
        """Frames waiting for the prepare stage, and prepared frames waiting for the track stage."""
        return self._pipeline.waiting()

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
        self.counters["dropped_paused"] += self._pipeline.drop_waiting()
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
        latency = self.latency_ms()
        track = (f"{np.median(self._track_ms):.0f} (p90 {np.percentile(self._track_ms, 90):.0f})"
                 if self._track_ms else "-")
        states = ", ".join(f"{s} {delta[f'state_{s}']}" for s in ("ok", "weak", "lost") if delta[f"state_{s}"])
        handoff = (f", mapping hand-off {np.median(self._handoff_ms):.0f} ms (max {max(self._handoff_ms):.0f})"
                   if self._handoff_ms else "")
        self.get_logger().info(
            f"{delta['processed'] / period:.1f} frames/s tracked of {delta['color'] / period:.1f}/s received "
            f"({states or 'none tracked'}); dropped in the last {period:.0f} s: {sum(dropped.values())} "
            f"({', '.join(f'{k} {v}' for k, v in dropped.items())}); median track {track} ms, "
            f"stamp-to-odometry {stamp_age_text(latency['stamp_to_odometry'])}, sync-to-publish "
            f"{'-' if math.isnan(latency['sync_to_publish']) else round(latency['sync_to_publish'])} ms{handoff}"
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
        if delta["stamps_ahead"]:
            health.problem(WARN, f"{delta['stamps_ahead']} frames stamped ahead of this node's clock in the last "
                           f"{period:.3g} s, the last: {first_line(self.last_warnings.get('time_future', ''))}")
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

    # ------------------------------------------------------------------ worker stages (LivePipeline)
    def _prepare(self, item: _Input) -> _Prepared | None:
        """(prepare stage) Decode and prepare a frame; None when it was rejected (warned)."""
        decoded = self._decode(item)
        if decoded is None:
            return None
        slam, frame = decoded
        return _Prepared(item, slam, slam.prepare(frame))

    def _apply_reset(self) -> None:
        """(track stage) End the trajectory and start the next one."""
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
        """(prepare stage) The Slam for ``camera``: created on the first frame and when camera_info changes."""
        if self._preparing_slam is not None and camera == self._raw_camera:
            return self._preparing_slam
        binning = binning_factor(camera.width, self.params["target_width"])
        try:
            binned = camera.binned(binning)  # refused: an image fewer rows high than the factor
            slam = Slam(self.cfg, binned.without_distortion())
        except UserError as exc:
            self._reject("slam", f"cannot start tracking with this configuration: {exc}")
            return None
        if self._preparing_slam is not None:
            self._warn("camera_changed", f"camera_info changed ({_describe(self._raw_camera)} -> "
                       f"{_describe(camera)}): starting a new trajectory")
        self._preparing_slam, self._raw_camera, self._binning = slam, camera, binning
        self._maps = binned.undistort_maps() if binned.has_distortion else None  # once per camera
        binned_text = f" (binned {binning}x{binning} to {binned.width}x{binned.height}: target_width)" \
            if binning > 1 else ""
        self.get_logger().info(f"tracking with camera {_describe(camera)}{binned_text}")
        return slam

    def _decode(self, item: _Input) -> tuple[Slam, Frame] | None:
        """(prepare stage) The message pair as an undistorted core Frame, binned for tracking
        (``target_width``), or None (warned). Raw images are checked against camera_info before
        decoding and binned as they are decoded; compressed ones once decoded."""
        stamp = item.color.header.stamp
        seconds = stamp_to_seconds(stamp)
        where = f"frame at t={seconds:.6f}"
        camera, scale = item.camera, self.params["depth_scale"] or None
        if self._compressed:
            decoded = self._decode_images(where, lambda: compressed_to_rgb(item.color),
                                          lambda: compressed_depth_to_metres(item.depth, scale))
            if decoded is None:
                return None
            color, (depth, invalid) = decoded
            (ch, cw), (dh, dw) = color.shape[:2], depth.shape
        else:
            (cw, ch), (dw, dh) = (item.color.width, item.color.height), (item.depth.width, item.depth.height)
        if (ch, cw) != (dh, dw):
            return self._reject("size", f"{where}: colour image {cw}x{ch} and depth image {dw}x{dh} differ in size")
        if (cw, ch) != (camera.width, camera.height):
            return self._reject("size", f"{where}: images are {cw}x{ch} but camera_info says "
                                f"{camera.width}x{camera.height}")
        slam = self._slam_for(camera)
        if slam is None:
            return None
        if self._compressed:
            color, depth = bin_colour(color, self._binning), bin_depth(depth, self._binning)
        else:
            decoded = self._decode_images(where, lambda: image_to_rgb(item.color, self._binning),
                                          lambda: depth_to_metres(item.depth, scale, self._binning))
            if decoded is None:
                return None
            color, (depth, invalid) = decoded
        if invalid:
            self.counters["invalid_depth_pixels"] += invalid
            self._warn("depth_values", f"{where}: {invalid} depth pixels are NaN, infinite or negative; "
                       "treated as missing (0)")
        color, depth = camera.binned(self._binning).undistort(color, depth, self._maps)
        depth_offset = (stamp_to_ns(item.depth.header.stamp) - stamp_to_ns(stamp)) / _NS
        frame = Frame(self._frame_index, seconds, color, depth, slam.camera, depth_offset=depth_offset)
        self._frame_index += 1  # unique within the node's life (a Slam keys its trajectory by it)
        return slam, frame

    def _decode_images(self, where: str, color: Callable[[], np.ndarray],
                       depth: Callable[[], tuple[np.ndarray, int]]) -> tuple[np.ndarray, tuple[np.ndarray, int]] | None:
        """(prepare stage) Both images decoded, or None with a warning naming the topic and the problem."""
        try:
            rgb = color()
        except MessageError as exc:
            return self._reject("color", f"colour image on {self.topics['color']} ({where}): {exc}")
        try:
            return rgb, depth()
        except MessageError as exc:
            return self._reject("depth", f"depth image on {self.topics['depth']} ({where}): {exc}")

    def _track(self, item: _Prepared) -> FrameResult:
        """(track stage) Track a prepared frame with its Slam."""
        if item.slam is not self._slam:  # the first frame of a new camera
            if self._slam is not None:
                self.counters["resets"] += 1
                self._slam.finish()
                self._save_ended_trajectory("new camera")
                self._clear_outputs()
            self._slam = item.slam
        return self._slam.process(item.prepared)

    def _deliver(self, item: _Prepared, result: FrameResult) -> None:
        """(track stage) Publish a frame's result and keep its pose."""
        self._publish(result, item.prepared.frame, item.input)
        self._append_to_journal()

    def _append_to_journal(self) -> None:
        """(track stage) Every ``trajectory_save_period_s``, append the poses tracked since the last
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
    def _request_stop(self) -> None:
        super()._request_stop()
        self._pipeline.stop()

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
        """(track stage) A reset or a new camera ends the trajectory: keep it as the next numbered segment.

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
        """(track stage) Stop appending to trajectory_path: delete the file (``segment`` None: the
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
