"""TUM RGB-D reader: file lists, colour/depth association, ground-truth lookup, fr1/fr2/fr3 cameras.

The Kinect streams colour and depth at slightly different instants, so frames are built by
pairing each colour image with the nearest depth image (as the benchmark's ``associate.py``),
and ground truth (recorded at ~100 Hz by motion capture) is looked up at the colour timestamp.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..errors import DatasetError
from ..evaluation.trajectory import associate
from ..geometry import PinholeCamera
from ..io.trajectory_file import read_tum_trajectory
from .base import Frame, UndistortingSequence, read_color, read_depth

log = logging.getLogger(__name__)

DEPTH_SCALE = 5000.0  # png value / 5000 = metres
MAX_DEPTH_OFFSET = 0.02  # s, colour-depth pairing limit of the benchmark tools
GT_NEAREST_OFFSET = 0.02  # s, a ground-truth row this close is used as is
GT_BRACKET_OFFSET = 0.5  # s, otherwise interpolate if both neighbours are this close

FREIBURG_CAMERAS: dict[int, PinholeCamera] = {
    1: PinholeCamera(517.3, 516.5, 318.6, 255.3, 640, 480, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    2: PinholeCamera(520.9, 521.0, 325.1, 249.7, 640, 480, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    3: PinholeCamera(535.4, 539.2, 320.1, 247.6, 640, 480),
}
_FREIBURG_NAME = re.compile(r"(?:freiburg|fr)([123])(?![0-9])", re.IGNORECASE)


def camera_from_folder_name(name: str) -> PinholeCamera | None:
    """The raw (distorted) camera of a ``freiburgN``/``frN`` sequence folder, None if unnamed."""
    match = _FREIBURG_NAME.search(name)
    return FREIBURG_CAMERAS[int(match.group(1))] if match else None


def _finite_number(token: str) -> float | None:
    try:
        value = float(token)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def _data_lines(path: Path) -> list[tuple[int, float, list[str]]]:
    """(line number, timestamp, remaining tokens) of every data line of a TUM text file.

    Comments and blank lines are skipped, and so is any line whose first token is not a
    number: some published lists carry a ``timestamp filename`` header without its ``#``.
    """
    if not path.is_file():
        raise DatasetError(f"TUM file not found: {path}")
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        stamp = _finite_number(tokens[0])
        if stamp is None:
            log.debug("%s:%d: skipping non-data line %r", path, number, line)
            continue
        rows.append((number, stamp, tokens[1:]))
    return rows


def read_tum_list(path: Path) -> list[tuple[float, str]]:
    """``rgb.txt``/``depth.txt`` -> (timestamp, relative image path), sorted by time."""
    entries = []
    for number, stamp, rest in _data_lines(path):
        if not rest:
            raise DatasetError(f"{path}:{number}: expected 'timestamp filename'")
        entries.append((stamp, rest[0]))
    if not entries:
        raise DatasetError(f"no image entries in {path}")
    return sorted(entries)


def read_sorted_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth sorted by time (``pose_at`` bisects it)."""
    stamps, poses = read_tum_trajectory(path)
    order = np.argsort(stamps, kind="stable")
    return stamps[order], poses[order]


def pose_at(stamps: np.ndarray, poses: np.ndarray, t: float) -> np.ndarray | None:
    """Ground-truth pose at time ``t`` from a sorted trajectory.

    The nearest row if within ``GT_NEAREST_OFFSET``; else linear translation and slerp rotation
    between the bracketing rows if both lie within ``GT_BRACKET_OFFSET``; else None (no
    ground truth, e.g. before the motion capture started).
    """
    k = int(np.searchsorted(stamps, t, side="left"))  # stamps[k-1] < t <= stamps[k]
    nearest = min((j for j in (k - 1, k) if 0 <= j < len(stamps)), key=lambda j: abs(stamps[j] - t))
    if abs(stamps[nearest] - t) <= GT_NEAREST_OFFSET:
        return poses[nearest].copy()
    if not 0 < k < len(stamps) or t - stamps[k - 1] > GT_BRACKET_OFFSET or stamps[k] - t > GT_BRACKET_OFFSET:
        return None
    t0, t1 = stamps[k - 1], stamps[k]
    alpha = (t - t0) / (t1 - t0)
    pose = np.eye(4)
    pose[:3, :3] = Slerp([t0, t1], Rotation.from_matrix(poses[k - 1 : k + 1, :3, :3]))([t]).as_matrix()[0]
    pose[:3, 3] = (1 - alpha) * poses[k - 1, :3, 3] + alpha * poses[k, :3, 3]
    return pose


@dataclass(frozen=True)
class _TumEntry:
    timestamp: float
    color_path: Path
    depth_path: Path
    gt_pose: np.ndarray | None
    depth_offset: float  # depth stamp - colour stamp (s)


class TumSequence(UndistortingSequence):
    """A TUM RGB-D sequence folder (``rgb.txt``, ``depth.txt``, optional ``groundtruth.txt``).

    ``camera`` overrides the intrinsics/distortion otherwise chosen by the ``freiburgN``/``frN``
    in the folder name (for TUM-format recordings of other cameras, the CLI's ``--camera``).
    Frames come out undistorted; :attr:`camera` is the distortion-free camera they match.
    """

    def __init__(
        self,
        root: Path,
        start: int = 0,
        end: int | None = None,
        interval: int = 1,
        camera: PinholeCamera | None = None,
    ):
        super().__init__(root, start, end, interval)
        raw = camera if camera is not None else camera_from_folder_name(self.name)
        if raw is None:
            raise DatasetError(
                f"{self.root}: cannot tell the TUM camera (no freiburg1/2/3 or fr1/2/3 in the folder "
                "name); pass --camera fx,fy,cx,cy[,k1,k2,p1,p2[,k3]]"
            )
        self._set_raw_camera(raw)

        gt_path = self.root / "groundtruth.txt"
        self._trajectory = read_sorted_trajectory(gt_path) if gt_path.is_file() else None
        self._entries: list[_TumEntry] = self.select(self._paired_entries())
        for entry in self._entries:
            for path in (entry.color_path, entry.depth_path):
                if not path.is_file():
                    raise DatasetError(f"image listed in {self.root} not found: {path}")

    def _paired_entries(self) -> list[_TumEntry]:
        rgb = read_tum_list(self.root / "rgb.txt")
        depth = read_tum_list(self.root / "depth.txt")
        rgb_idx, depth_idx = associate(np.array([t for t, _ in rgb]), np.array([t for t, _ in depth]), MAX_DEPTH_OFFSET)
        pairs = list(zip(rgb_idx.tolist(), depth_idx.tolist()))
        if not pairs:
            raise DatasetError(f"{self.root}: no colour image has a depth image within {MAX_DEPTH_OFFSET} s")
        if len(pairs) < len(rgb):
            log.info("%s: %d of %d colour frames have no depth within %.2f s and are dropped",
                     self.root, len(rgb) - len(pairs), len(rgb), MAX_DEPTH_OFFSET)
        entries = []
        for i, j in pairs:
            stamp = rgb[i][0]
            gt = pose_at(*self._trajectory, stamp) if self._trajectory is not None else None
            entries.append(_TumEntry(stamp, self.root / rgb[i][1], self.root / depth[j][1], gt, depth[j][0] - stamp))
        return entries

    @property
    def timestamps(self) -> np.ndarray:
        return np.array([e.timestamp for e in self._entries], dtype=np.float64)

    @property
    def gt_poses(self) -> np.ndarray | None:
        """Poses of the selected frames, or None unless every one of them has ground truth."""
        if any(e.gt_pose is None for e in self._entries):
            return None
        return np.stack([e.gt_pose for e in self._entries])

    @property
    def gt_trajectory(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Every ``groundtruth.txt`` row (the evaluation does its own association)."""
        return self._trajectory

    def __len__(self) -> int:
        return len(self._entries)

    def load_raw(self, i: int) -> Frame:
        entry = self._entries[i]
        size = (self._raw_camera.width, self._raw_camera.height)
        color = read_color(entry.color_path, size)
        depth = read_depth(entry.depth_path, DEPTH_SCALE, size)
        gt = None if entry.gt_pose is None else entry.gt_pose.copy()
        return Frame(i, entry.timestamp, color, depth, self._raw_camera, gt, entry.depth_offset)
