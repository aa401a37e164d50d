"""The mapping half of :class:`~hero_slam_core.slam.Slam`, for a process that receives keyframes.

A separate mapper (the ``mapper`` ROS node) gets keyframes with the tracker's poses and no
frames in between. :class:`MapBuilder` builds the same map as ``Slam`` does from them: the
first keyframe fixes the scene bounds (configured, or estimated from its depth), creates the
field and the keyframe database and fits the field to it; every later keyframe is added to the
database and (every ``ba_every`` keyframes) bundle adjustment refines field and poses.

The pieces Slam and MapBuilder share are the module functions :func:`initialise_map` (bounds,
field, mapper, first-frame fit) and :func:`map_mesh` (marching cubes with Slam's culling);
``Slam._initialise_field`` and ``Slam.mesh`` can call them unchanged.

Thread safety: ``lock`` guards the field, the keyframe database and the pose snapshot (the
core :class:`~.mapper.Mapper` takes it per iteration, so a reader waits for one iteration, not
for a whole bundle adjustment); a second lock serialises the writers (``add_keyframe``,
``reset``), so a reset waits for a running bundle adjustment to end.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np
import torch

from ..config import SlamConfig
from ..datasets.base import Frame
from ..field import SceneField
from ..frames import DeviceFrame
from ..geometry import PinholeCamera
from ..keyframes import KeyframeDatabase
from ..parallel import use_intra_op_threads
from .bounds import bounds_from_frames, configured_bounds
from .export import MeshSource, extract_mesh, keyframe_cloud
from .mapper import Mapper

log = logging.getLogger(__name__)

_MIN_VALID_DEPTH = 0.01  # as Slam: a keyframe with less valid depth than this share is refused


@dataclass
class MapState:
    """What :func:`initialise_map` builds: the bounds used, the field and its mapper."""

    bounds: np.ndarray
    field: SceneField
    mapper: Mapper
    loss: float


def initialise_map(
    cfg: SlamConfig,
    bounds: np.ndarray | None,
    raw: Frame,
    frame: DeviceFrame,
    pose: torch.Tensor,
    keyframes: KeyframeDatabase,
    generator: torch.Generator,
    lock: threading.Lock,
    device: torch.device,
) -> MapState:
    """Bounds (``bounds`` or estimated from ``raw``'s depth), field, mapper, first-frame fit.

    ``Slam._initialise_field`` is this function plus its timing and background worker.
    """
    if bounds is None:
        bounds = bounds_from_frames(
            [raw], [pose.detach().cpu().numpy().astype(np.float64)], cfg.scene.bounds_margin, cfg.render.far
        )
        log.info("scene bounds estimated from the first frame: %s", np.round(bounds, 2).tolist())
    field = SceneField(cfg.field, torch.as_tensor(bounds, dtype=torch.float32)).to(device)
    mapper = Mapper(cfg, field, keyframes, generator, lock)
    loss = mapper.initialise(frame, pose)
    return MapState(np.asarray(bounds, dtype=np.float64), field, mapper, loss)


def map_mesh(cfg: SlamConfig, source: MeshSource, device: torch.device, voxel: float | None = None):
    """Slam's mesh: marching cubes at ``voxel`` (default ``output.mesh_voxel``) within the
    truncation distance of the keyframes' depth, culled to what they saw with a tolerance of
    twice the truncation (at least 5 cm). Needs no lock: ``source`` is a copy
    (:meth:`MeshSource.capture`, taken under the lock)."""
    return extract_mesh(source, voxel or cfg.output.mesh_voxel, device,
                        cull_tolerance=max(0.05, 2 * cfg.render.truncation), band_distance=cfg.render.truncation)


class MapBuilder:
    """Builds and refines the map from keyframes with known (tracked) poses; a :class:`.MapView`.

    ``add_keyframe(frame, pose)`` takes a :class:`~hero_slam_core.datasets.base.Frame`
    (undistorted, ``frame.camera`` equal to ``camera``) and its 4x4 camera-to-world pose as the
    tracker estimated it. Keyframes are keyed by ``frame.index`` (``keyframe_poses``,
    ``keyframe_trajectory``); :meth:`correction` is the map-to-odom transform that bundle
    adjustment implies for the newest keyframe.
    """

    def __init__(self, cfg: SlamConfig, camera: PinholeCamera, bounds: np.ndarray | None = None,
                 ba_every: int = 1):
        from ..slam import resolve_device  # slam imports this module's siblings

        if ba_every < 1:
            raise ValueError(f"ba_every must be >= 1, got {ba_every}")
        self.cfg = cfg
        self.camera = camera
        self.device = resolve_device(cfg.device)
        self.configured_bounds = (np.asarray(bounds, dtype=np.float64) if bounds is not None
                                  else configured_bounds(cfg.scene.bounds))
        self.ba_every = int(ba_every)
        self.lock = threading.Lock()  # the field's lock (shared with the Mapper)
        self._writer = threading.Lock()
        self.generation = 0
        self.reset()

    # ------------------------------------------------------------------ lifecycle
    def reset(self) -> None:
        """Forget the map and every keyframe (waits for a running bundle adjustment)."""
        with self._writer, self.lock:
            self.generation += 1  # a viewer clears what it published from the previous map
            self.generator = torch.Generator().manual_seed(self.cfg.seed)
            self.bounds: np.ndarray | None = self.configured_bounds
            self.field: SceneField | None = None
            self.keyframes: KeyframeDatabase | None = None
            self.mapper: Mapper | None = None
            self._poses: dict[int, np.ndarray] = {}  # refined pose of every keyframe ever added
            self._stamps: dict[int, float] = {}
            self._received: dict[int, np.ndarray] = {}  # pose as received (float32-rounded)
            self._newest: int | None = None
            self._adjusted: int | None = None  # newest keyframe a bundle adjustment refined (or the first)
            self._since_ba = 0
            self.version = 0  # bumped whenever the map changes (a node republishes on change)
            self.last_loss = float("nan")

    @property
    def initialised(self) -> bool:
        return self.field is not None

    def __len__(self) -> int:
        """Keyframes added since the last reset (including ones the database has since thinned out)."""
        return len(self._poses)

    # ------------------------------------------------------------------ input
    def add_keyframe(self, frame: Frame, pose: np.ndarray) -> bool:
        """Add a keyframe at its tracked pose; fit the field (first) or bundle-adjust (later,
        every ``ba_every`` keyframes). True when the field was fitted or adjusted.

        Raises ValueError for a frame of another camera, a non-finite pose, non-finite depth
        or too little valid depth; nothing changes then.
        """
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise ValueError(f"keyframe {frame.index}: the pose must be a finite 4x4 matrix")
        if frame.camera != self.camera:
            raise ValueError(f"keyframe {frame.index}: its camera differs from the map's camera")
        if not np.isfinite(frame.depth).all():
            raise ValueError(f"keyframe {frame.index}: the depth has non-finite values")
        valid = float((frame.depth > 0).mean())
        if valid < _MIN_VALID_DEPTH:
            raise ValueError(f"keyframe {frame.index}: only {valid:.1%} of its pixels have depth")
        with self._writer:
            use_intra_op_threads(self.cfg.threads)  # per thread: the caller's
            device_frame = DeviceFrame.from_frame(frame, self.device)
            tensor = torch.as_tensor(pose, dtype=torch.float32, device=self.device)
            received = tensor.cpu().numpy().astype(np.float64)
            if self.field is None:
                keyframes = KeyframeDatabase(self.cfg.keyframes, self.camera, self.device, seed=self.cfg.seed)
                # Seeded like Slam's reset, without moving the process's global RNG (the tracker's;
                # manual_seed also seeds CUDA's, so that state is saved and restored too).
                with torch.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []):
                    torch.manual_seed(self.cfg.seed)
                    state = initialise_map(self.cfg, self.bounds, frame, device_frame, tensor, keyframes,
                                           self.generator, self.lock, self.device)
                with self.lock:
                    keyframes.add(device_frame, tensor)
                    self.bounds, self.keyframes, self.mapper = state.bounds, keyframes, state.mapper
                    self.field = state.field
                    self.last_loss = state.loss
                    self._remember(frame, received)
                    self._adjusted = frame.index  # fixed: its correction is the identity
                return True
            with self.lock:
                self.keyframes.add(device_frame, tensor)
                self._remember(frame, received)
            self._since_ba += 1
            if self._since_ba < self.ba_every:
                return False
            self._since_ba = 0
            self.last_loss = self.mapper.bundle_adjust(device_frame, tensor)
            with self.lock:
                self._snapshot()
                self._adjusted = frame.index
            return True

    def _remember(self, frame: Frame, received: np.ndarray) -> None:
        self._received[frame.index] = received
        self._stamps[frame.index] = float(frame.timestamp)
        self._newest = frame.index
        self._snapshot()

    def _snapshot(self) -> None:
        poses = self.keyframes.poses.detach().cpu().numpy().astype(np.float64)
        for frame_id, pose in zip(self.keyframes.frame_ids, poses):
            self._poses[frame_id] = pose
        self.version += 1

    # ------------------------------------------------------------------ outputs
    def keyframe_poses(self) -> dict[int, np.ndarray]:
        """Refined camera-to-world pose of every keyframe since the reset, by frame index."""
        with self.lock:
            return {k: v.copy() for k, v in self._poses.items()}

    def keyframe_trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Timestamps (N,) and refined poses (N, 4, 4) of the keyframes, in time order (TUM writing)."""
        with self.lock:
            ids = sorted(self._poses, key=lambda k: (self._stamps[k], k))
            if not ids:
                return np.zeros(0), np.zeros((0, 4, 4))
            return np.array([self._stamps[k] for k in ids]), np.stack([self._poses[k] for k in ids])

    def newest_stamp(self) -> float | None:
        """Timestamp of the newest keyframe (None before the first)."""
        with self.lock:
            return None if self._newest is None else self._stamps[self._newest]

    def correction(self) -> np.ndarray:
        """map_to_odom: refined @ inv(as received) of the newest keyframe that bundle adjustment
        has refined (identity before the first keyframe).

        Applied on the left of a tracker pose it gives the pose in the refined map. A keyframe
        still waiting for its bundle adjustment (``ba_every`` > 1, or a reader while it runs)
        would give the identity, as if the map had no drift to correct: its predecessor's
        correction is the better estimate, and map_to_odom does not jump back and forth.
        """
        with self.lock:
            if self._adjusted is None:
                return np.eye(4)
            return self._poses[self._adjusted] @ np.linalg.inv(self._received[self._adjusted])

    def mesh(self, voxel: float | None = None):
        """Coloured triangle mesh of the field (an empty trimesh before the first keyframe)."""
        import trimesh

        with self.lock:
            if self.field is None:
                return trimesh.Trimesh()
            source = MeshSource.capture(self.field, self.bounds, self.keyframes)
        return map_mesh(self.cfg, source, self.device, voxel)

    def cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) and colours (N, 3, float [0, 1]) of the stored keyframe pixels at their refined poses."""
        with self.lock:
            if self.keyframes is None:
                return np.zeros((0, 3)), np.zeros((0, 3))
            return keyframe_cloud(self.keyframes, self.cfg.output.cloud_points, self.cfg.seed)
