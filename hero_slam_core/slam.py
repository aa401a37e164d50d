"""The SLAM system: one ``process(frame)`` call per frame, tracking then mapping.

Used identically by the CLI and the ROS nodes. Tracking runs in the caller's thread; mapping
runs inline or, with ``mapping.background``, in a worker thread that shares the field under a
lock. Poses of non-keyframes are kept relative to the keyframe they were tracked against, so
bundle adjustment's corrections reach the whole trajectory.

A ``Slam`` is also a :class:`~.mapping.map_view.MapView`: the ``slam`` node's mapper publishes
its mesh, cloud and map-to-odom correction from another thread while it tracks.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from .config import SlamConfig, uses_field
from .datasets.base import Frame
from .errors import ConfigError
from .features import make_front_end, make_retry_front_end
from .features.base import FrameFeatures, luminance
from .field import SceneField
from .frames import DeviceFrame
from .geometry import PinholeCamera, to_host
from .keyframes import KeyframeDatabase
from .mapping.bounds import configured_bounds
from .mapping.export import MeshSource, keyframe_cloud
from .mapping.map_builder import initialise_map, map_mesh
from .mapping.mapper import Mapper
from .parallel import in_background, named_thread, use_intra_op_threads
from .pose_log import GrowingArray, PoseLog
from .tracking.correspondence import (
    Association,
    FeatureAssociation,
    PosedView,
    Relocaliser,
)
from .tracking.quality import implausible_motion
from .tracking.terms import RenderingTerm, TrackingContext, TrackingTerm
from .tracking.tracker import (
    Tracker,
    TrackingResult,
    adam_steps,
    constant_velocity_guess,
    motion_ratio,
    offset_motion,
)
from .tracking.warping import WarpingTerm

log = logging.getLogger(__name__)

STATES = ("init", "ok", "weak", "lost", "skipped")
_STATE_RANK = {"lost": 0, "weak": 1, "ok": 2}
_MIN_VALID_DEPTH = 0.01  # frames with less valid depth than this share are skipped


def resolve_device(name: str) -> torch.device:
    """``auto`` picks CUDA when present; an unavailable CUDA request is an error, not a silent CPU run."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device '{name}' requested but CUDA is not available here (use --device cpu)")
    try:
        return torch.device(name)
    except RuntimeError:
        raise ConfigError(f"unknown device '{name}' (use auto, cpu or cuda)") from None


def warm_up_torch(cfg: SlamConfig) -> None:
    """torch.optim's first optimiser imports torch._dynamo (1.6 s, 70 MB here): a node calls
    this at startup so that its first frame does not pay it (and drop a second of camera
    frames). Nothing to do where no optimiser will run (feature_metric only scores its pose)."""
    if uses_field(cfg.tracking) or adam_steps(cfg.tracking):
        torch.optim.Adam([torch.zeros(1, requires_grad=True)])


@dataclass
class FrameResult:
    """What ``Slam.process`` reports for one frame."""

    index: int
    timestamp: float
    pose: np.ndarray  # 4x4 camera-to-world as tracked (before later bundle adjustment)
    state: str
    is_keyframe: bool = False
    loss: float = float("nan")
    quality: float = 0.0
    inliers: int | None = None  # verified keypoint matches (profiles with features)
    timings_ms: dict[str, float] = field(default_factory=dict)
    message: str = ""


Matched = tuple[tuple[PosedView, np.ndarray], ...]  # (view, matches into its keypoints and the frame's)


@dataclass
class PreparedFrame:
    """A frame after :meth:`Slam.prepare`: on the device, with its keypoints (None: skipped)."""

    frame: Frame
    device_frame: DeviceFrame | None
    features: FrameFeatures | None
    skip_reason: str = ""
    prepare_ms: float = 0.0  # counted in the frame's track_ms
    # Keypoint matches against the views that were the reference (and its anchor) when it was
    # prepared; tracking uses those still current (identity) and matches the others itself.
    matched: Matched = ()


@dataclass
class _TrackOutcome:
    """What :meth:`Slam._track` found for one frame."""

    result: TrackingResult
    message: str  # relocalisation or retry, for the log ("" when tracked plainly)
    against: int | None  # frame id of the view the warping losses compared against
    features: FrameFeatures | None  # the frame's own, or the denser ones a retry kept it with
    anchor: PosedView | None = None  # the keyframe it was relocalised against


class Slam:
    """Neural implicit RGB-D SLAM on a stream of frames from one camera."""

    def __init__(
        self,
        cfg: SlamConfig,
        camera: PinholeCamera,
        bounds: np.ndarray | None = None,
        extra_terms: list[TrackingTerm] | None = None,
    ):
        self.cfg = cfg
        self.camera = camera
        self.device = resolve_device(cfg.device)
        use_intra_op_threads(self.cfg.threads)  # per thread: a node prepares, tracks and maps on three
        self.bounds = bounds if bounds is not None else configured_bounds(cfg.scene.bounds)
        self.extra_terms = list(extra_terms or [])
        profile = cfg.tracking.profile
        self.uses_field = uses_field(cfg.tracking)
        # Built here so that a missing weight file is reported before any frame arrives.
        self.association = (
            FeatureAssociation(cfg.features, make_front_end(cfg.features, self.device), cfg.seed,
                               make_retry_front_end(cfg.features, self.device))
            if profile != "rendering" else None
        )
        # Guards the field: tracker and mapper iterations never interleave their forward/backward.
        self.lock = threading.Lock()
        self._poses_lock = threading.Lock()  # keyframe poses: written by tracking and mapping, read by viewers
        self.generation = 0
        self.reset()

    # ----------------------------------------------------------------- lifecycle
    def reset(self) -> None:
        """Forget the map and the trajectory (a node's reset service, a restarted bag)."""
        if getattr(self, "_worker", None) is not None:
            self.finish()
        torch.manual_seed(self.cfg.seed)
        with self.lock, self._poses_lock:  # a viewer in another thread sees the old map or the new one
            self.generation += 1
            self.version = 0  # bumped whenever keyframes or their poses change
            self.generator = torch.Generator().manual_seed(self.cfg.seed)
            self.field: SceneField | None = None
            self.keyframes: KeyframeDatabase | None = None
            self.mapper: Mapper | None = None
            self.tracker: Tracker | None = None
            self._initialised = False
            self._reference: PosedView | None = None
            self._reference_support: int | None = None  # inliers of the first frame tracked against it
            self._supported: PosedView | None = None  # newest frame that kept the reference
            # The keyframe the reference was relocalised against (None: it was tracked).
            self._reference_anchor: PosedView | None = None
            self._latest: PosedView | None = None  # newest tracked (not lost) frame
            self.relocaliser = (
                Relocaliser(self.association, self.cfg.tracking.relocalisation_keyframes,
                            self.cfg.tracking.relocalisation_min_inliers)
                if self.association is not None else None
            )
            self._poses = PoseLog()
            self._keyframe_stamps: dict[int, float] = {}
            self._keyframe_poses: dict[int, np.ndarray] = {}  # refined by bundle adjustment
            self._newest_keyframe_as_tracked: np.ndarray | None = None  # before bundle adjustment
            self._last_pose: torch.Tensor | None = None
            self._before_last_pose: torch.Tensor | None = None
            self._last_stamps: tuple[float | None, float | None] = (None, None)  # of those two poses
            self._trusted: tuple[np.ndarray, float] | None = None  # the last tracked (not lost) pose, host, and stamp
            self._since_keyframe = 0
            self._since_map = 0
            self._last_keyframe_id: int | None = None
            self._queue: queue.Queue | None = None
            self._worker: threading.Thread | None = None
            self._worker_error: BaseException | None = None
            self.timings: dict[str, GrowingArray] = {"track_ms": GrowingArray(), "map_ms": GrowingArray()}
            self.relocalisations = 0
            self.dense_retries = 0  # lost frames kept tracked by the denser retry detector
            self._retry_failed = False  # since the last tracked frame

    @property
    def initialised(self) -> bool:
        return self._initialised

    @property
    def reference_frame_id(self) -> int | None:
        """Frame id of the view the next frame's warping losses compare against (None: none yet)."""
        return self._reference.frame_id if self._reference is not None else None

    def _initialise(self, frame: DeviceFrame, raw: Frame, pose: torch.Tensor) -> None:
        terms: list[TrackingTerm] = []
        if self.association is not None:
            terms.append(WarpingTerm(self.cfg.warping))
        if self.uses_field:
            # The keyframes' pixels are the map's (bundle adjustment, cloud): only a field needs them,
            # and a live feature_metric tracker would otherwise fill max_keyframes of memory for nothing.
            self.keyframes = KeyframeDatabase(self.cfg.keyframes, self.camera, self.device, seed=self.cfg.seed)
            self._initialise_field(frame, raw, pose)
            terms.insert(0, RenderingTerm(
                lambda: self.field, self.cfg.render, self.cfg.loss, self.cfg.tracking.n_pixels,
                self.cfg.tracking.border, self.generator,
            ))
        self.tracker = Tracker(self.cfg.tracking, [*terms, *self.extra_terms], self.lock)
        self._map(frame, pose, is_keyframe=True, run_mapping=False)
        self._initialised = True  # last: a viewer in another thread sees a complete first map

    def _initialise_field(self, frame: DeviceFrame, raw: Frame, pose: torch.Tensor) -> None:
        start = time.perf_counter()
        state = initialise_map(self.cfg, self.bounds, raw, frame, pose, self.keyframes, self.generator, self.lock,
                               self.device)
        self.bounds, self.field, self.mapper = state.bounds, state.field, state.mapper
        self.timings["map_ms"].append(1000 * (time.perf_counter() - start))
        if self.cfg.mapping.background:
            self._queue = queue.Queue(maxsize=4)
            self._worker = named_thread(self._mapping_loop, "hero-slam-mapper")
            self._worker.start()

    def finish(self) -> None:
        """Let queued mapping work complete and stop the mapping thread."""
        if self._worker is not None:
            self._queue.put(None)
            self._worker.join()
            self._worker = None
        self._raise_worker_error()

    # ------------------------------------------------------------------ per frame
    def prepare(self, frame: Frame) -> PreparedFrame:
        """The per-frame work that needs no tracking state: depth checks, the device copy, keypoints
        and their matches against the current reference (used by ``process`` if it still is).

        ``process`` calls it; a live node calls it for the next frame in another thread while
        ``process`` tracks this one (the front-end's detector is used by this method only).
        """
        use_intra_op_threads(self.cfg.threads)
        start = time.perf_counter()
        valid = np.count_nonzero(frame.depth > 0) / frame.depth.size
        finite = bool(np.isfinite(frame.depth).all())
        if valid < _MIN_VALID_DEPTH or not finite:
            reason = "non-finite depth values" if not finite else f"only {valid:.1%} valid depth"
            return PreparedFrame(frame, None, None, skip_reason=reason)
        # The luminance once, for the keypoint detector and the photometric residuals' planes.
        grey = luminance(frame.color) if self.association is not None else None
        device_frame = DeviceFrame.from_frame(
            frame, self.device, valid_fraction=valid, grey_blur_px=self.cfg.warping.grey_blur_px, grey=grey
        )
        features, matched = None, ()
        if self.association is not None:
            lookups = None
            if {"rgb", "depth"} & set(self.cfg.warping.losses):  # the patch residuals' sampling planes,
                lookups = in_background(device_frame.compute_lookups)  # on another core meanwhile
            features = self.association.detect(frame.color, grey)
            # Matching here, not in tracking: a live tracker's track stage is its bottleneck.
            matched = tuple((view, self.association.match(view, features)) for view in self._match_targets())
            if lookups is not None:
                lookups.result()
        return PreparedFrame(frame, device_frame, features, prepare_ms=1000 * (time.perf_counter() - start),
                             matched=matched)

    def _match_targets(self) -> list[PosedView]:
        """The views the next frame is matched against first: the reference and its anchor (read
        once each: the track stage may replace them meanwhile, which costs a match, not a mistake)."""
        return [view for view in (self._reference, self._reference_anchor) if view is not None]

    def process(self, frame: Frame | PreparedFrame, initial_pose: np.ndarray | None = None) -> FrameResult:
        """Track one frame (raw or from :meth:`prepare`) and update the map; ``initial_pose``
        fixes the first frame's pose."""
        self._raise_worker_error()
        use_intra_op_threads(self.cfg.threads)
        prepared = frame if isinstance(frame, PreparedFrame) else self.prepare(frame)
        frame, device_frame, features = prepared.frame, prepared.device_frame, prepared.features
        if device_frame is None:
            log.warning("frame %d (t=%.6f) skipped: %s", frame.index, frame.timestamp, prepared.skip_reason)
            pose = self._last_pose.cpu().numpy() if self._last_pose is not None else np.eye(4)
            return FrameResult(frame.index, frame.timestamp, pose, "skipped", message=prepared.skip_reason)
        if not self.initialised:
            start_pose = np.eye(4) if initial_pose is None else np.asarray(initial_pose, dtype=np.float64)
            pose = torch.as_tensor(start_pose, dtype=torch.float32, device=self.device)
            start = time.perf_counter()
            self._initialise(device_frame, frame, pose)
            init_ms = 1000 * (time.perf_counter() - start)
            self._record(frame.index, frame.timestamp, pose, keyframe=True)
            self._remember(pose, frame.timestamp)
            self._trusted = (start_pose, frame.timestamp)
            if features is not None:
                self._keep_reference(device_frame, frame, features, pose, keyframe=True, tracked_against=None)
            return FrameResult(frame.index, frame.timestamp, start_pose, "init", is_keyframe=True, quality=1.0,
                               timings_ms={"map_ms": init_ms})

        start = time.perf_counter()
        outcome = self._track(device_frame, features, prepared.matched)
        result, message, features = outcome.result, outcome.message, outcome.features
        result, message = self._judge_motion(result, message, frame.timestamp)
        device_frame.release_depth_lookups()
        track_ms = prepared.prepare_ms + 1000 * (time.perf_counter() - start)
        self.timings["track_ms"].append(track_ms)
        if message:
            log.info("frame %d: %s", frame.index, message)

        self._since_keyframe += 1
        self._since_map += 1
        is_keyframe = result.state != "lost" and self._since_keyframe >= self.cfg.keyframes.every
        run_mapping = self.uses_field and result.state != "lost" and self._since_map >= self.cfg.mapping.map_every
        self._record(frame.index, frame.timestamp, result.pose, keyframe=is_keyframe)
        # The motion model always continues from the newest estimate (a stale seed would make
        # one bad frame unrecoverable); a lost frame only stays out of the map.
        self._remember(result.pose, frame.timestamp)
        if result.state == "lost":
            self._before_last_pose = None  # no velocity from a lost frame: it would compound the error
        else:
            self._retry_failed = False
            if features is not None:
                self._keep_reference(device_frame, frame, features, result.pose, is_keyframe, outcome.against,
                                     result.inliers or 0, outcome.anchor)
        map_ms = 0.0
        if is_keyframe or run_mapping:
            if is_keyframe:
                self._since_keyframe = 0
            if run_mapping:
                self._since_map = 0
            start = time.perf_counter()
            if self._worker is not None:
                self._queue.put((device_frame, result.pose, is_keyframe, run_mapping))
            else:
                self._map(device_frame, result.pose, is_keyframe, run_mapping)
            map_ms = 1000 * (time.perf_counter() - start)
            self.timings["map_ms"].append(map_ms)
        return FrameResult(
            frame.index, frame.timestamp, result.pose.cpu().numpy().astype(np.float64), result.state,
            is_keyframe=is_keyframe, loss=result.loss, quality=result.quality, inliers=result.inliers,
            timings_ms={"track_ms": track_ms, "map_ms": map_ms}, message=message,
        )

    def _judge_motion(self, result: TrackingResult, message: str, timestamp: float) -> tuple[TrackingResult, str]:
        """A tracked pose the camera cannot have reached since the last trusted one (see
        ``tracking.max_speed_m_s``) is lost and keeps the previous pose, so the next frame starts
        from where the camera was; otherwise the pose becomes the trusted one."""
        if result.state == "lost":
            return result, message
        pose = to_host(result.pose)
        if self._trusted is not None:
            t = self.cfg.tracking
            jump = implausible_motion(self._trusted[0], pose, timestamp - self._trusted[1], t.max_speed_m_s,
                                      t.max_turn_deg_s)
            if jump is not None:
                return replace(result, state="lost", quality=0.0, pose=self._last_pose.clone()), jump
        self._trusted = (pose, timestamp)
        return result, message

    def _track(self, frame: DeviceFrame, features, matched: Matched) -> _TrackOutcome:
        """Track from the motion-model and feature-based candidates; relocalise when lost.
        ``matched``: the prepare step's matches (see PreparedFrame)."""
        association = None
        if features is not None and self._reference is not None:
            association = self._associate(self._reference, features, matched)
            if self._reference_anchor is not None:
                association = self._better_supported(association, self._reference_anchor, features, matched)
        candidates = []
        if association is not None and association.pose is not None:
            candidates.append(association.pose)
        # A well-supported verified pose is stronger evidence than a motion model; otherwise the
        # motion-model guesses compete with it (the tracker starts from the lowest-loss one).
        if not candidates or association.correspondences.n_inliers < self.cfg.tracking.weak_inliers:
            if self.cfg.tracking.constant_velocity and self._before_last_pose is not None:
                ratio = motion_ratio(frame.timestamp, *self._last_stamps)
                candidates.append(constant_velocity_guess(self._last_pose, self._before_last_pose, ratio))
            candidates.append(self._last_pose.clone())
        # The frame's own velocity (from the last pose to its verified guess) where there is one.
        guess = association.pose if association is not None else None
        depth_motion = self._depth_motion(frame.depth_offset, guess, frame.timestamp)
        result = self.tracker.track(frame, candidates, self._context(association, features, depth_motion))
        against = association.view.frame_id if association is not None else None
        if result.state == "ok" or self.relocaliser is None:
            return _TrackOutcome(result, "", against, features)
        # Weak or lost: a recent keyframe may explain this frame better than the reference does
        # (a jump back to a known place, or the reference was a poor one), or the newest tracked
        # frame may (fast motion took the camera away from an older reference).
        exclude = self._reference.frame_id if self._reference is not None else None
        have = result.inliers or 0
        recent = self._newest_views()
        for found in self.relocaliser.candidates(features, exclude=exclude, recent=recent):
            if found.correspondences.n_inliers <= have:
                break
            retry = self.tracker.track(frame, [found.pose], self._context(found, features, depth_motion))
            # More inliers with the same state is evidence for a keyframe, not for a newer frame
            # than the reference (closer in time, it has more anyway): that one must do better.
            newer = any(found.view is view for view in recent)
            if _STATE_RANK[retry.state] > _STATE_RANK[result.state] or (
                not newer and retry.state == result.state and (retry.inliers or 0) > have
            ):
                self.relocalisations += 1
                kind = "frame" if newer else "keyframe"
                message = f"relocalised against {kind} {found.view.frame_id} ({retry.inliers} inliers)"
                return _TrackOutcome(retry, message, found.view.frame_id, features, None if newer else found.view)
        if result.state == "lost" and self._latest is not None and not self._retry_failed:
            # Denser keypoints in this frame and the newest tracked one; a failed retry (about
            # 70 ms on 2 cores) is not repeated until a frame is tracked again.
            self._retry_failed = True
            dense = self.association.associate_densely(self._latest, frame.color.cpu().numpy())
            if dense is not None and dense[0].pose is not None:
                found, dense_features = dense
                retry = self.tracker.track(frame, [found.pose], self._context(found, dense_features, depth_motion))
                if retry.state != "lost":
                    self.dense_retries += 1
                    message = f"tracked with denser keypoints against frame {found.view.frame_id} ({retry.inliers} inliers)"
                    return _TrackOutcome(retry, message, found.view.frame_id, dense_features)
        return _TrackOutcome(result, "tracking lost" if result.state == "lost" else "", against, features)

    def _associate(self, view: PosedView, features, matched: Matched) -> Association:
        """Match (unless the prepare step did, against this very view) and verify."""
        matches = next((found for target, found in matched if target is view), None)
        if matches is None:
            matches = self.association.match(view, features)
        return self.association.verify(view, features, matches)

    def _better_supported(self, association: Association, anchor: PosedView, features, matched: Matched
                          ) -> Association:
        """The association with the reference or with the keyframe the reference was relocalised
        against, whichever verifies more inliers: a frame relocalised by a few inliers may be a
        poor one (motion blur leaves few, misplaced corners) whose wrong matches still verify,
        while the keyframe that placed it is seen well from the frames after it."""
        other = self._associate(anchor, features, matched)
        if other.pose is None:
            return association
        if association.pose is None or other.correspondences.n_inliers > association.correspondences.n_inliers:
            return other
        return association

    def _newest_views(self) -> list[PosedView]:
        """The newest tracked frame and the newest that kept the reference (often the same):
        what a weak or lost frame tries besides the keyframes, and what may become the reference
        when it was relocalised against one."""
        return [view for view in (self._latest, self._supported) if view is not None]

    def _context(self, association: Association | None, features, depth_motion: torch.Tensor | None) -> TrackingContext:
        if association is None:
            return TrackingContext(features=features, depth_motion=depth_motion)
        return TrackingContext(
            reference=association.view.frame, reference_pose=association.view.pose,
            correspondences=association.correspondences, features=features, depth_motion=depth_motion,
            reference_depth_motion=association.view.depth_motion,
        )

    def _depth_motion(self, depth_offset: float, pose: torch.Tensor | None, timestamp: float) -> torch.Tensor | None:
        """T_colour^-1 T_depth of the frame about to be tracked, its depth image ``depth_offset``
        seconds from its colour image: at the velocity from the last remembered pose to ``pose``
        (its verified guess), else of the last motion. None when compensation is off, or
        without an offset or a motion."""
        if not self.cfg.tracking.depth_time_compensation or self._last_pose is None:
            return None
        last = self._last_stamps[0]
        if pose is not None and last is not None:
            return offset_motion(pose, self._last_pose, timestamp - last, depth_offset)
        arrival = self._last_arrival()
        return offset_motion(self._last_pose, *arrival, depth_offset) if arrival is not None else None

    def _last_arrival(self) -> tuple[torch.Tensor, float] | None:
        """The pose before the last remembered one and the seconds between the two (None
        without both): how the camera arrived at its last pose."""
        last, before_last = self._last_stamps
        if last is None or before_last is None or self._before_last_pose is None:
            return None
        return self._before_last_pose, last - before_last

    def _keep_reference(
        self, frame: DeviceFrame, raw: Frame, features, pose: torch.Tensor, keyframe: bool,
        tracked_against: int | None, inliers: int = 0, anchor: PosedView | None = None,
    ) -> None:
        """Choose the reference (below) and free the lookup planes of frames that are neither
        the reference nor its successor (keyframes kept for relocalisation hold many frames)."""
        held = [view.frame for view in (self._reference, self._supported) if view is not None] + [frame]
        self._choose_reference(frame, raw, features, pose, keyframe, tracked_against, inliers, anchor)
        kept = {id(view.frame) for view in (self._reference, self._supported) if view is not None}
        for candidate in held:
            if id(candidate) not in kept:
                candidate.release_lookups()

    def _choose_reference(
        self, frame: DeviceFrame, raw: Frame, features, pose: torch.Tensor, keyframe: bool,
        tracked_against: int | None, inliers: int, anchor: PosedView | None,
    ) -> None:
        """Keep the reference while this frame still shares enough verified matches with it.

        Once a frame falls below, the newest frame that still had that support becomes the
        reference (its pose is the better one: the frame that fell below is already seen from
        further away), or this frame when there is none. A frame relocalised against one of the
        newest frames makes that frame the reference, for the same reason; one relocalised
        against a keyframe becomes the reference with that keyframe as its ``anchor``, which the
        frames after it also try (:meth:`_better_supported`). A frame tracked against the anchor
        leaves both as they are: its pose is no better evidence than the relocalised frame's (a
        frame whose pose is off would carry its error on as the reference). Keyframes also serve
        relocalisation.
        """
        compensate = self.cfg.tracking.depth_time_compensation and frame.depth_offset != 0.0
        view = PosedView(frame, features, raw.depth, pose.detach(), self._last_arrival() if compensate else None)
        newer = next((v for v in self._newest_views() if v.frame_id == tracked_against), None)
        self._latest = view
        if keyframe:
            self.relocaliser.add(view)
        if self._reference_anchor is not None and tracked_against == self._reference_anchor.frame_id:
            return  # placed from the anchor: the reference stays
        keep = self.cfg.tracking.reference_keep_inliers
        against_reference = self._reference is not None and tracked_against == self._reference.frame_id
        if against_reference and keep < 1:
            if self._reference_support is None:
                self._reference_support = inliers
            if inliers >= keep * self._reference_support:
                self._supported = view
                return
            if self._supported is not None:
                self._set_reference(self._supported, None, None)
                return
        if not against_reference and newer is not None:
            self._set_reference(newer, inliers, view)
            return
        self._set_reference(view, None, None, anchor)

    def _set_reference(self, view: PosedView, support: int | None, supported: PosedView | None,
                       anchor: PosedView | None = None) -> None:
        self._reference, self._reference_support, self._supported = view, support, supported
        self._reference_anchor = anchor

    def _remember(self, pose: torch.Tensor, timestamp: float) -> None:
        """The motion model's last two poses and their stamps."""
        self._before_last_pose, self._last_pose = self._last_pose, pose.detach()
        self._last_stamps = (timestamp, self._last_stamps[0])

    def _record(self, frame_id: int, timestamp: float, pose: torch.Tensor, keyframe: bool) -> None:
        """Store the pose relative to its keyframe (itself when it becomes one)."""
        pose_np = pose.detach().cpu().numpy().astype(np.float64)
        with self._poses_lock:
            if keyframe:
                self._keyframe_poses[frame_id] = pose_np
                self._newest_keyframe_as_tracked = pose_np
                self._keyframe_stamps[frame_id] = timestamp
                reference = frame_id
            else:
                reference = self._last_keyframe_id
            self._poses.append(timestamp, reference, np.linalg.inv(self._keyframe_poses[reference]) @ pose_np)
            if keyframe:
                self._last_keyframe_id = frame_id

    def _map(self, frame: DeviceFrame, pose: torch.Tensor, is_keyframe: bool, run_mapping: bool) -> None:
        if self.keyframes is not None:
            if is_keyframe:
                with self.lock:  # a viewer's cloud() or mesh() reads the keyframes under it
                    self.keyframes.add(frame, pose)
            if run_mapping:
                self.mapper.bundle_adjust(frame, pose)
        self._snapshot_keyframes()

    def _snapshot_keyframes(self) -> None:
        """The refined keyframe poses into the trajectory; a new map version either way."""
        poses = self.keyframes.poses.cpu().numpy().astype(np.float64) if self.keyframes is not None else ()
        with self._poses_lock:
            for frame_id, pose in zip(self.keyframes.frame_ids if self.keyframes is not None else (), poses):
                self._keyframe_poses[frame_id] = pose
            self.version += 1

    def _mapping_loop(self) -> None:
        use_intra_op_threads(self.cfg.threads)
        while True:
            item = self._queue.get()
            if item is None:
                return
            try:
                self._map(*item)
            except BaseException as exc:  # surfaced to the caller on its next call
                self._worker_error = exc
                return

    def _raise_worker_error(self) -> None:
        if self._worker_error is not None:
            error, self._worker_error = self._worker_error, None
            raise RuntimeError("the mapping thread failed") from error

    # -------------------------------------------------------------------- outputs
    def trajectory(self, start: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Timestamps (N,) and camera-to-world poses (N, 4, 4) of every processed frame from the
        ``start``-th on (a live node appends only the new ones to its file), BA-corrected."""
        with self._poses_lock:
            return self._poses.trajectory(self._keyframe_poses, start)

    @property
    def frame_count(self) -> int:
        """Frames in the trajectory (since the last reset)."""
        with self._poses_lock:
            return len(self._poses)

    def keyframe_trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Timestamps (N,) and refined poses (N, 4, 4) of the keyframes, in time order."""
        with self._poses_lock:
            ids = sorted(self._keyframe_poses, key=lambda k: (self._keyframe_stamps[k], k))
            if not ids:
                return np.zeros(0), np.zeros((0, 4, 4))
            return (np.array([self._keyframe_stamps[k] for k in ids]),
                    np.stack([self._keyframe_poses[k] for k in ids]))

    def newest_stamp(self) -> float | None:
        """Timestamp of the newest keyframe (None before the first)."""
        with self._poses_lock:
            newest = self._last_keyframe_id
            return None if newest is None else self._keyframe_stamps[newest]

    def correction(self) -> np.ndarray:
        """map_to_odom: refined @ inv(as tracked) of the newest keyframe (identity before the first)."""
        with self._poses_lock:
            newest = self._last_keyframe_id
            if newest is None:
                return np.eye(4)
            return self._keyframe_poses[newest] @ np.linalg.inv(self._newest_keyframe_as_tracked)

    def mesh(self, voxel: float | None = None):
        """Coloured triangle mesh of the current field (empty before initialisation or without a field)."""
        import trimesh

        with self.lock:
            if self.field is None or not self._initialised:
                return trimesh.Trimesh()
            source = MeshSource.capture(self.field, self.bounds, self.keyframes)
        return map_mesh(self.cfg, source, self.device, voxel)

    def cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """Coloured points of the stored keyframe pixels at their refined poses (none without a field)."""
        with self.lock:
            if self.keyframes is None or not self._initialised:
                return np.zeros((0, 3)), np.zeros((0, 3))
            return keyframe_cloud(self.keyframes, self.cfg.output.cloud_points, self.cfg.seed)

