"""ScanNet reader (``color/N.jpg``, ``depth/N.png`` in mm, ``pose/N.txt``, ``intrinsic/intrinsic_depth.txt``).

ScanNet's colour camera has a larger image than its depth camera; frames are produced at the
depth resolution with the depth intrinsics (colour resized to match), and frames whose
tracked pose failed (``-inf`` entries) are left out, since they have no ground truth.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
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

log = logging.getLogger(__name__)

SCANNET_DEPTH_SCALE = 1000.0  # millimetres
SCANNET_FPS = 30.0  # the sensor's rate; timestamps are frame number / fps
_COLOR_SUFFIXES = (".jpg", ".png")  # preference order when both exist


def read_matrix(path: Path, shapes: tuple[tuple[int, int], ...]) -> np.ndarray:
    """A whitespace-separated numeric matrix file with one of the allowed ``shapes``."""
    matrix = read_number_table(path, "matrix file")
    if matrix.shape not in shapes:
        allowed = " or ".join(f"{r}x{c}" for r, c in shapes)
        raise DatasetError(f"{path}: expected a {allowed} matrix, got {matrix.shape[0]}x{matrix.shape[1]}")
    return matrix


def _color_images(folder: Path) -> dict[int, Path]:
    """Frame number -> colour image path, for files named ``N.jpg`` / ``N.png``."""
    images: dict[int, Path] = {}
    for suffix in reversed(_COLOR_SUFFIXES):  # later (preferred) suffixes overwrite
        for path in folder.glob(f"*{suffix}"):
            if path.stem.isdigit():
                images[int(path.stem)] = path
    return images


class ScanNetSequence(NumberedSequence):
    """A ScanNet scene folder exported by the ScanNet ``SensReader`` (or in its layout)."""

    fps = SCANNET_FPS

    def __init__(self, root: Path, start: int = 0, end: int | None = None, interval: int = 1):
        super().__init__(root, start, end, interval)
        for sub in ("color", "depth", "pose"):
            if not (self.root / sub).is_dir():
                raise DatasetError(f"ScanNet folder has no {sub}/ directory: {self.root / sub}")
        images = _color_images(self.root / "color")
        if not images:
            raise DatasetError(f"no N.jpg / N.png colour images in {self.root / 'color'}")

        entries, skipped = [], []
        for number in sorted(images):
            pose = read_matrix(self.root / "pose" / f"{number}.txt", ((4, 4),))
            if not np.isfinite(pose).all():
                skipped.append(number)
                continue
            entries.append(NumberedEntry(number, images[number], self.root / "depth" / f"{number}.png", pose))
        if skipped:
            log.warning("%s: skipping %d frames with invalid (non-finite) poses: %s%s", self.root,
                        len(skipped), ", ".join(map(str, skipped[:10])), " ..." if len(skipped) > 10 else "")
        if not entries:
            raise DatasetError(f"{self.root}: every frame has an invalid pose")
        self._entries: list[NumberedEntry] = self.select(entries)
        for entry in self._entries:
            if not entry.depth_path.is_file():
                raise DatasetError(f"depth image not found: {entry.depth_path}")
        self.camera = self._depth_camera(self._entries[0].depth_path)

    def _depth_camera(self, first_depth: Path) -> PinholeCamera:
        """Depth intrinsics at the size of the depth images (read from the first one)."""
        path = self.root / "intrinsic" / "intrinsic_depth.txt"
        K = read_matrix(path, ((4, 4), (3, 3)))
        height, width = read_depth(first_depth, SCANNET_DEPTH_SCALE).shape
        try:
            return PinholeCamera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height)
        except UserError as error:
            raise DatasetError(f"{path}: {error}") from None

    def read_images(self, entry: NumberedEntry) -> tuple[np.ndarray, np.ndarray]:
        size = (self.camera.width, self.camera.height)
        depth = read_depth(entry.depth_path, SCANNET_DEPTH_SCALE, size)
        color = read_color(entry.color_path)
        if (color.shape[1], color.shape[0]) != size:
            color = cv2.resize(color, size, interpolation=cv2.INTER_AREA)
        return color, depth
