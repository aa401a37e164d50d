"""Synthetic RGB-D sequences with exact ground truth, written as TUM RGB-D folders.

The demo and the tests need data whose true poses and geometry are known exactly and that
needs no download; :mod:`.synthetic_scene` renders the room, this module adds a hand-held
camera path and a Kinect-like sensor model and writes ``rgb/``, ``depth/``, ``rgb.txt``,
``depth.txt``, ``groundtruth.txt`` (so every TUM tool reads the folder), plus
``synthetic.json`` (intrinsics, seed, noise model, scene bounds) and ``mesh_gt.ply``.
"""

from __future__ import annotations

import inspect
import json
import logging
import math
import os
import shutil
import tempfile
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import DatasetError, UserError
from ..geometry import PinholeCamera
from ..io import make_folder
from .synthetic_scene import (
    Scene,
    View,
    distance_to_surfaces,
    make_scene,
    render_view,
    scene_mesh,
)
from .tum import DEPTH_SCALE, TumSequence

log = logging.getLogger(__name__)

GENERATOR_VERSION = 1
METADATA_FILE = "synthetic.json"
MESH_FILE = "mesh_gt.ply"
FRAME_RATE = 30.0  # Hz
MIN_CLEARANCE = 0.6  # m between the camera centre and any surface
BASE_FOCAL = 525.0  # Kinect focal length at 640 px width


@dataclass(frozen=True)
class SensorModel:
    """Kinect-like depth and colour imperfections (``asdict`` goes into synthetic.json)."""

    depth_sigma_base: float = 0.0012  # sigma(z) = base + quad * (z - offset)^2, metres
    depth_sigma_quad: float = 0.0019
    depth_sigma_offset: float = 0.4
    min_depth: float = 0.3
    max_depth: float = 5.0
    edge_jump: float = 0.05  # relative neighbour depth jump that marks a discontinuity
    grazing_deg: float = 75.0  # incidence angle beyond which the projector pattern is lost
    holes_per_frame: float = 3.0  # Poisson mean of random missing blobs
    hole_radius_px: tuple[float, float] = (2.0, 7.0)  # at 320 px width
    color_blur_px: float = 0.6
    color_noise: float = 2.0 / 255.0
    gain_amplitude: float = 0.03  # slow auto-exposure drift
    gain_period_s: float = 8.0

    def depth_sigma(self, z: np.ndarray) -> np.ndarray:
        return self.depth_sigma_base + self.depth_sigma_quad * (z - self.depth_sigma_offset) ** 2


SENSOR = SensorModel()


# ----------------------------------------------------------------------------- trajectory


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """Camera-to-world pose (OpenCV optical axes) at ``eye`` looking at ``target``, world z up."""
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = math.cos(roll), math.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = eye
    return pose


def camera_trajectory(scene: Scene, timestamps: np.ndarray, seed: int, pace: float = 1.0) -> np.ndarray:
    """Hand-held-like camera-to-world poses (N, 4, 4) at ``timestamps`` (s).

    The camera walks a loop in the furniture-free near half of the room at ~1.25 cm per
    frame, bobbing gently, and keeps the furniture in view with slowly wandering aim and
    roll (~0.5-1 degree per frame). ``pace`` scales every motion's speed (0.1: a tenth). Raises
    if a pose comes closer than ``MIN_CLEARANCE``.
    """
    rng = np.random.default_rng([seed, 0x7A])
    center, axes, height = np.array([0.0, -0.7]), np.array([0.75, 0.35]), 1.35
    # Arc length along the ellipse -> angle, so the walking speed is what we ask for.
    angles = np.linspace(0.0, 2 * np.pi, 2049)
    steps = np.linalg.norm(np.diff(axes * np.stack([np.cos(angles), np.sin(angles)], 1), axis=0), axis=1)
    arc = np.r_[0.0, np.cumsum(steps)]
    speed, direction = 0.375, rng.choice([-1.0, 1.0])
    phases = rng.uniform(0, 2 * np.pi, 7)
    t = (np.asarray(timestamps, dtype=np.float64) - timestamps[0]) * pace

    walked = speed * t + 0.04 * np.sin(2 * np.pi * t / 5.0 + phases[0])  # uneven pace
    angle = np.interp((rng.uniform(0, arc[-1]) + direction * walked) % arc[-1], arc, angles)
    eye = np.stack([
        center[0] + axes[0] * np.cos(angle),
        center[1] + axes[1] * np.sin(angle),
        height + 0.04 * np.sin(2 * np.pi * t / 6.0 + phases[1]) + 0.006 * np.sin(2 * np.pi * t / 1.1 + phases[2]),
    ], axis=1)
    # Aim at the furniture, then let yaw and pitch wander like a person looking around.
    to_target = scene.furniture_center - eye
    yaw = np.arctan2(to_target[:, 1], to_target[:, 0]) + np.deg2rad(
        12.0 * np.sin(2 * np.pi * t / 5.0 + phases[3]) + 3.0 * np.sin(2 * np.pi * t / 2.3 + phases[4]))
    pitch = np.arctan2(to_target[:, 2], np.linalg.norm(to_target[:, :2], axis=1)) + np.deg2rad(
        7.0 * np.sin(2 * np.pi * t / 4.0 + phases[5]))
    forward = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], axis=1)
    roll = np.deg2rad(3.0) * np.sin(2 * np.pi * t / 7.0 + phases[6])
    clearance = distance_to_surfaces(scene, eye)
    if clearance.min() < MIN_CLEARANCE:
        raise RuntimeError(f"camera path comes {clearance.min():.2f} m from a surface (seed {seed})")
    return np.stack([look_at(e, e + f, r) for e, f, r in zip(eye, forward, roll)])


# ----------------------------------------------------------------------------- sensor model


def _valid_depth_mask(view: View, rng: np.random.Generator, sensor: SensorModel) -> np.ndarray:
    """Where a structured-light sensor returns depth: not at edges, grazing angles or holes."""
    z = view.depth
    jump = np.zeros_like(z)
    for axis in (0, 1):
        diff = np.abs(np.diff(z, axis=axis))
        pad_before = [(1, 0) if a == axis else (0, 0) for a in range(2)]
        pad_after = [(0, 1) if a == axis else (0, 0) for a in range(2)]
        jump = np.maximum(jump, np.maximum(np.pad(diff, pad_before), np.pad(diff, pad_after)))
    edge = jump > sensor.edge_jump * z
    # The shadow band beside an edge is ragged: widen it by one pixel at random.
    widened = cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    edge |= widened & (rng.random(z.shape) < 0.5)
    grazing = view.incidence_cos < math.cos(math.radians(sensor.grazing_deg))

    height, width = z.shape
    holes = np.zeros(z.shape, np.uint8)
    for _ in range(rng.poisson(sensor.holes_per_frame)):
        center = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        radii = tuple(int(round(r * width / 320.0)) for r in rng.uniform(*sensor.hole_radius_px, size=2))
        cv2.ellipse(holes, center, radii, float(rng.uniform(0, 180)), 0, 360, 1, thickness=-1)
    return ~(edge | grazing | holes.astype(bool))


def sense_depth(view: View, rng: np.random.Generator | None, sensor: SensorModel = SENSOR) -> np.ndarray:
    """uint16 depth image (metres x 5000, 0 = missing); ``rng=None`` gives the ideal sensor."""
    z = view.depth
    if rng is not None:
        valid = _valid_depth_mask(view, rng, sensor)
        z = np.where(valid, z + rng.normal(size=z.shape) * sensor.depth_sigma(z), 0.0)
    z = np.where((z >= sensor.min_depth) & (z <= sensor.max_depth), z, 0.0)
    return np.round(z * DEPTH_SCALE).astype(np.uint16)


def sense_color(view: View, timestamp: float, rng: np.random.Generator | None, gain_phase: float,
                sensor: SensorModel = SENSOR) -> np.ndarray:
    """uint8 RGB image: optics blur, slow gain drift and per-pixel noise (none when ``rng=None``)."""
    color = view.color
    if rng is not None:
        gain = 1.0 + sensor.gain_amplitude * math.sin(2 * math.pi * timestamp / sensor.gain_period_s + gain_phase)
        color = cv2.GaussianBlur(color, (0, 0), sensor.color_blur_px) * np.float32(gain)
        color = color + rng.normal(scale=sensor.color_noise, size=color.shape).astype(np.float32)
    return np.round(np.clip(color, 0.0, 1.0) * 255.0).astype(np.uint8)


# ----------------------------------------------------------------------------- writing


def default_camera(width: int, height: int, fx: float | None = None) -> PinholeCamera:
    """Kinect-like intrinsics scaled to the image size, principal point at the centre."""
    focal = BASE_FOCAL * width / 640.0 if fx is None else float(fx)
    return PinholeCamera(focal, focal, (width - 1) / 2.0, (height - 1) / 2.0, width, height)


def _request(n_frames: int, width: int, height: int, seed: int, fx: float | None, noise: bool,
             pace: float = 1.0) -> dict:
    """The metadata fields that identify a generated sequence (what ``ensure_sequence`` compares)."""
    if not pace > 0:
        raise UserError(f"synthetic camera pace must be > 0, got {pace}")
    if n_frames < 1:
        raise UserError(f"synthetic sequence needs at least 1 frame, got {n_frames}")
    if width < 16 or height < 16:
        raise UserError(f"synthetic image size must be at least 16x16, got {width}x{height}")
    camera = default_camera(width, height, fx)  # raises for a non-positive fx
    return {
        "version": GENERATOR_VERSION, "seed": int(seed), "frame_count": int(n_frames),
        "width": int(width), "height": int(height), "fx": camera.fx, "noise_enabled": bool(noise),
        "pace": float(pace),
    }


def _metadata(request: dict, camera: PinholeCamera, scene: Scene) -> dict:
    objects = [
        {"name": b.name, "type": "box", "min": b.lo.tolist(), "max": b.hi.tolist()} for b in scene.boxes
    ] + [{"name": "sphere", "type": "sphere", "center": scene.sphere.center.tolist(),
          "radius": scene.sphere.radius}]
    return {
        "generator": __name__, "version": request["version"], "seed": request["seed"],
        "frame_count": request["frame_count"], "rate_hz": FRAME_RATE, "pace": request["pace"],
        "fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy,
        "width": camera.width, "height": camera.height, "depth_scale": DEPTH_SCALE,
        "noise": {"enabled": request["noise_enabled"], **asdict(SENSOR)},
        "scene_bounds": scene.bounds.tolist(), "objects": objects, "mesh": MESH_FILE,
    }


def _write_image(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise DatasetError(f"cannot write image: {path}")


def _write_folder(folder: Path, request: dict) -> None:
    """Render and write every file of the sequence into ``folder`` (an empty temp folder)."""
    seed, noise = request["seed"], request["noise_enabled"]
    camera = default_camera(request["width"], request["height"], request["fx"])
    scene = make_scene(seed)
    stamps = np.arange(request["frame_count"]) / FRAME_RATE
    poses = camera_trajectory(scene, stamps, seed, request["pace"])
    gain_phase = float(np.random.default_rng([seed, 0x6A1]).uniform(0, 2 * np.pi))
    (folder / "rgb").mkdir()
    (folder / "depth").mkdir()
    rgb_lines = ["# color images", "# timestamp filename"]
    depth_lines = ["# depth maps", "# timestamp filename"]
    gt_lines = ["# ground truth trajectory (camera-to-world, OpenCV optical axes)", "# timestamp tx ty tz qx qy qz qw"]
    for index, (stamp, pose) in enumerate(zip(stamps, poses)):
        name = f"{stamp:.6f}"
        view = render_view(scene, camera, pose)
        depth_rng = np.random.default_rng([seed, index, 1]) if noise else None
        color_rng = np.random.default_rng([seed, index, 2]) if noise else None
        color = sense_color(view, float(stamp), color_rng, gain_phase)
        _write_image(folder / "rgb" / f"{name}.png", cv2.cvtColor(color, cv2.COLOR_RGB2BGR))
        _write_image(folder / "depth" / f"{name}.png", sense_depth(view, depth_rng))
        rgb_lines.append(f"{name} rgb/{name}.png")
        depth_lines.append(f"{name} depth/{name}.png")
        quat = Rotation.from_matrix(pose[:3, :3]).as_quat()  # x, y, z, w as TUM
        gt_lines.append(f"{name} " + " ".join(f"{v:.9f}" for v in (*pose[:3, 3], *quat)))
    for file_name, lines in (("rgb.txt", rgb_lines), ("depth.txt", depth_lines), ("groundtruth.txt", gt_lines)):
        (folder / file_name).write_text("\n".join(lines) + "\n")
    scene_mesh(scene).export(folder / MESH_FILE)
    (folder / METADATA_FILE).write_text(json.dumps(_metadata(request, camera, scene), indent=2) + "\n")


def generate_sequence(out_dir: Path, n_frames: int = 60, width: int = 320, height: int = 240, seed: int = 0,
                      fx: float | None = None, noise: bool = True, overwrite: bool = False,
                      pace: float = 1.0) -> Path:
    """Render a synthetic TUM-layout sequence into ``out_dir`` atomically and return it.

    Everything is written to a temporary folder beside ``out_dir`` and renamed into place, so
    a crash never leaves a half-written sequence. An existing non-empty ``out_dir`` is
    refused unless ``overwrite``. ``fx`` defaults to 525 scaled by ``width / 640``; ``pace``
    scales the camera's speed (1 = walking, ~1.25 cm per frame at 30 Hz).
    """
    out_dir = Path(out_dir)
    request = _request(n_frames, width, height, seed, fx, noise, pace)
    if out_dir.exists() and not out_dir.is_dir():
        raise DatasetError(f"synthetic sequence target exists and is not a folder: {out_dir}")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not overwrite:
        raise DatasetError(f"synthetic sequence folder already exists and is not empty: {out_dir} "
                           "(pass overwrite=True to replace it)")
    make_folder(out_dir.parent)
    began = time.perf_counter()
    temp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    old = None
    try:
        _write_folder(temp, request)
        if out_dir.is_dir() and any(out_dir.iterdir()):
            old = out_dir.with_name(f".{out_dir.name}.old-{uuid.uuid4().hex[:8]}")
            os.replace(out_dir, old)
        os.replace(temp, out_dir)
    except BaseException:
        shutil.rmtree(temp, ignore_errors=True)
        if old is not None and not out_dir.exists():
            os.replace(old, out_dir)  # put the previous sequence back
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    log.info("wrote synthetic sequence %s: %d frames %dx%d, seed %d, noise %s (%.1f s)", out_dir, n_frames,
             width, height, seed, "on" if noise else "off", time.perf_counter() - began)
    return out_dir


def _existing_request(metadata: dict) -> dict | None:
    try:
        return {
            "version": metadata["version"], "seed": metadata["seed"], "frame_count": metadata["frame_count"],
            "width": metadata["width"], "height": metadata["height"], "fx": metadata["fx"],
            "noise_enabled": metadata["noise"]["enabled"], "pace": metadata.get("pace", 1.0),
        }
    except (KeyError, TypeError):
        return None


def ensure_sequence(out_dir: Path, **kwargs) -> Path:
    """``out_dir`` holding the sequence ``generate_sequence(out_dir, **kwargs)`` would write.

    Reuses a folder whose synthetic.json matches; regenerates a stale synthetic folder; never
    replaces a non-empty folder that is not a synthetic sequence.
    """
    out_dir = Path(out_dir)
    bound = inspect.signature(generate_sequence).bind(out_dir, **kwargs)
    bound.apply_defaults()
    arguments = {k: v for k, v in bound.arguments.items() if k not in ("out_dir", "overwrite")}
    wanted = _request(**arguments)
    meta_path = out_dir / METADATA_FILE
    if not meta_path.is_file():
        return generate_sequence(out_dir, **arguments)
    try:
        existing = _existing_request(json.loads(meta_path.read_text()))
    except (OSError, json.JSONDecodeError):
        existing = None
    if existing == wanted and all((out_dir / f).is_file() for f in ("rgb.txt", "depth.txt", MESH_FILE)):
        log.info("reusing synthetic sequence %s", out_dir)
        return out_dir
    log.info("synthetic sequence %s does not match the request; regenerating", out_dir)
    return generate_sequence(out_dir, **arguments, overwrite=True)


# ----------------------------------------------------------------------------- reading


def _camera_of(metadata: dict) -> PinholeCamera:
    return PinholeCamera(metadata["fx"], metadata["fy"], metadata["cx"], metadata["cy"],
                         metadata["width"], metadata["height"])


def read_metadata(root: Path) -> dict:
    """synthetic.json of a sequence folder, checked; DatasetError naming the file otherwise."""
    path = Path(root) / METADATA_FILE
    if not path.is_file():
        raise DatasetError(f"synthetic sequence metadata not found: {path}")
    try:
        metadata = json.loads(path.read_text())
        if not isinstance(metadata, dict):
            raise ValueError("expected a JSON object")
        for key in ("fx", "fy", "cx", "cy"):
            if not isinstance(metadata[key], (int, float)) or isinstance(metadata[key], bool):
                raise ValueError(f"'{key}' must be a number")
        for key in ("width", "height", "frame_count"):
            if not isinstance(metadata[key], int) or isinstance(metadata[key], bool) or metadata[key] <= 0:
                raise ValueError(f"'{key}' must be a positive integer")
        bounds = np.asarray(metadata["scene_bounds"], dtype=np.float64)
        if bounds.shape != (3, 2) or not np.all(bounds[:, 0] < bounds[:, 1]):
            raise ValueError("'scene_bounds' must be [[xmin, xmax], [ymin, ymax], [zmin, zmax]]")
        _camera_of(metadata)
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path} is not valid JSON: {exc}") from None
    except KeyError as exc:
        raise DatasetError(f"{path}: missing key {exc}") from None
    except (TypeError, ValueError, UserError) as exc:
        raise DatasetError(f"{path}: {exc}") from None
    return metadata


class SyntheticSequence(TumSequence):
    """A folder written by :func:`generate_sequence`, read as TUM with its own intrinsics."""

    def __init__(self, root: Path, start: int = 0, end: int | None = None, interval: int = 1):
        self.metadata = read_metadata(root)
        super().__init__(root, start, end, interval, camera=_camera_of(self.metadata))

    @property
    def scene_bounds(self) -> np.ndarray:
        """(3, 2) room extent [[xmin, xmax], [ymin, ymax], [zmin, zmax]] in metres."""
        return np.asarray(self.metadata["scene_bounds"], dtype=np.float64)

    @property
    def mesh_path(self) -> Path:
        """The ground-truth mesh (``mesh_gt.ply``)."""
        path = self.root / MESH_FILE
        if not path.is_file():
            raise DatasetError(f"ground-truth mesh not found: {path}")
        return path
