"""Replica reader for the NICE-SLAM renders (``results/frameNNNNNN.jpg``, ``depthNNNNNN.png``, ``traj.txt``).

The renders are synthetic and distortion-free, carry no timestamps and have one pose per
frame number in ``traj.txt`` (row-major 4x4 camera-to-world, OpenCV axes).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from ..errors import DatasetError, UserError
from ..geometry import PinholeCamera
from .base import (
    NumberedEntry,
    NumberedSequence,
    read_color,
    read_depth,
    read_number_table,
)

REPLICA_CAMERA = PinholeCamera(600.0, 600.0, 599.5, 339.5, 1200, 680)
REPLICA_DEPTH_SCALE = 6553.5  # png value / 6553.5 = metres
REPLICA_FPS = 30.0  # nominal rate of the renders; timestamps are frame number / fps
_FRAME_NAME = re.compile(r"frame(\d+)\.jpg")
_CAM_PARAMS_KEYS = ("w", "h", "fx", "fy", "cx", "cy", "scale")


def read_cam_params(path: Path) -> tuple[PinholeCamera, float]:
    """``cam_params.json`` (``{"camera": {w, h, fx, fy, cx, cy, scale}}``) -> camera, depth scale."""
    try:
        params = json.loads(path.read_text())["camera"]
        values = {key: float(params[key]) for key in _CAM_PARAMS_KEYS}
    except json.JSONDecodeError as error:
        raise DatasetError(f"{path} is not valid JSON: {error}") from None
    except (KeyError, TypeError, ValueError) as error:
        raise DatasetError(
            f"{path}: expected {{\"camera\": {{{', '.join(_CAM_PARAMS_KEYS)}}}}} with numbers ({error!r})"
        ) from None
    if values["scale"] <= 0:
        raise DatasetError(f"{path}: depth scale must be positive, got {values['scale']}")
    try:
        camera = PinholeCamera(values["fx"], values["fy"], values["cx"], values["cy"],
                               int(values["w"]), int(values["h"]))
    except UserError as error:
        raise DatasetError(f"{path}: {error}") from None
    return camera, values["scale"]


def read_traj(path: Path) -> np.ndarray:
    """``traj.txt`` (16 numbers per line) -> camera-to-world poses (N, 4, 4)."""
    rows = read_number_table(path, "Replica trajectory")
    if rows.shape[1] != 16 or not np.isfinite(rows).all():
        raise DatasetError(f"{path}: each line must hold 16 finite numbers (a row-major 4x4 pose)")
    return rows.reshape(-1, 4, 4)


class ReplicaSequence(NumberedSequence):
    """A NICE-SLAM Replica scene folder; frames are the ``frame*.jpg`` images present.

    Intrinsics and depth scale come from ``cam_params.json`` in the folder or one level up
    (where the NICE-SLAM download keeps it), else the standard Replica values.
    """

    fps = REPLICA_FPS

    def __init__(self, root: Path, start: int = 0, end: int | None = None, interval: int = 1):
        super().__init__(root, start, end, interval)
        params = next((p for p in (self.root / "cam_params.json", self.root.parent / "cam_params.json")
                       if p.is_file()), None)
        self.camera, self.depth_scale = (
            read_cam_params(params) if params is not None else (REPLICA_CAMERA, REPLICA_DEPTH_SCALE)
        )
        results = self.root / "results"
        if not results.is_dir():
            raise DatasetError(f"Replica folder has no results/ directory: {results}")
        frames = sorted(
            (int(m.group(1)), m.group(1)) for m in map(_FRAME_NAME.fullmatch, (p.name for p in results.iterdir())) if m
        )
        if not frames:
            raise DatasetError(f"no frameNNNNNN.jpg images in {results}")
        poses = read_traj(self.root / "traj.txt")
        if len(poses) <= frames[-1][0]:
            raise DatasetError(
                f"{self.root / 'traj.txt'} has {len(poses)} poses but {results} has frames up to "
                f"number {frames[-1][0]}"
            )
        self._entries: list[NumberedEntry] = self.select([
            NumberedEntry(number, results / f"frame{digits}.jpg", results / f"depth{digits}.png", poses[number])
            for number, digits in frames
        ])
        for entry in self._entries:
            if not entry.depth_path.is_file():
                raise DatasetError(f"depth image not found: {entry.depth_path}")

    def read_images(self, entry: NumberedEntry) -> tuple[np.ndarray, np.ndarray]:
        size = (self.camera.width, self.camera.height)
        color = read_color(entry.color_path, size)
        depth = read_depth(entry.depth_path, self.depth_scale, size)
        return color, depth
