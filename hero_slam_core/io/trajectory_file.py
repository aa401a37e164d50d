"""TUM trajectory files: ``timestamp tx ty tz qx qy qz qw`` per line, camera-to-world.

This is the format evo and the TUM benchmark tools read, so our estimates are written in it
and ground truth is read from it. Reading is strict (a malformed row is an error naming the
file and line, not a silently dropped pose) but tolerant of the format's variants: ``#``
comments, blank lines, and commas or tabs as separators.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..geometry import quaternion_to_rotation, rotation_to_quaternion
from .atomic import make_folder, write_text_atomic

_COLUMNS = "timestamp tx ty tz qx qy qz qw"


def _parse_row(text: str, where: str) -> list[float]:
    fields = text.replace(",", " ").split()
    if len(fields) != 8:
        raise UserError(f"{where}: expected 8 values ({_COLUMNS}), got {len(fields)}: '{text.strip()}'")
    try:
        values = [float(v) for v in fields]
    except ValueError:
        raise UserError(f"{where}: not a number in '{text.strip()}'") from None
    if not all(math.isfinite(v) for v in values):
        raise UserError(f"{where}: non-finite value in '{text.strip()}'")
    if math.sqrt(sum(q * q for q in values[4:])) < 1e-9:
        raise UserError(f"{where}: quaternion is zero in '{text.strip()}'")
    return values


def read_tum_trajectory(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory -> timestamps (N,) float64 and poses (N, 4, 4) camera-to-world.

    Rows keep their file order; quaternions are normalised.
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as exc:
        raise UserError(f"cannot read trajectory file {path}: {exc.strerror or exc}") from None
    rows = [
        _parse_row(line, f"{path}:{number}")
        for number, line in enumerate(lines, start=1)
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not rows:
        raise UserError(f"trajectory file {path} holds no poses")
    data = np.asarray(rows, dtype=np.float64)
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, :3, :3] = quaternion_to_rotation(data[:, 4:8])
    poses[:, :3, 3] = data[:, 1:4]
    return data[:, 0].copy(), poses


def _tum_lines(path: str | os.PathLike, timestamps: np.ndarray, poses: np.ndarray) -> list[str]:
    """One TUM line per pose; rotations projected to the nearest rotation matrix, quaternions
    normalised with ``qw >= 0`` so that identical poses always produce identical text."""
    timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) != len(timestamps):
        raise ValueError(f"need (N, 4, 4) poses for N timestamps, got {poses.shape} and {timestamps.shape}")
    if not (np.isfinite(poses).all() and np.isfinite(timestamps).all()):
        raise UserError(f"refusing to write non-finite poses or timestamps to {path}")
    quats = rotation_to_quaternion(poses[:, :3, :3])
    return [f"{stamp:.6f} {pose[0, 3]:.9f} {pose[1, 3]:.9f} {pose[2, 3]:.9f} "
            f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}" for stamp, pose, q in zip(timestamps, poses, quats)]


def write_tum_trajectory(path: str | os.PathLike, timestamps: np.ndarray, poses: np.ndarray) -> None:
    """Write camera-to-world ``poses`` (N, 4, 4) at ``timestamps`` (N,) as a TUM file, atomically."""
    write_text_atomic(path, "\n".join([f"# {_COLUMNS}", *_tum_lines(path, timestamps, poses)]) + "\n")


class TumTrajectoryJournal:
    """A TUM trajectory file that grows by appending, for a process that can die without warning
    (a killed node, a power cut) and must not take the whole trajectory with it.

    Rewriting the whole file atomically costs 0.7 s an hour of 30 Hz poses, and growing; each
    :meth:`append` writes only the new lines, flushed to disk (whole lines: a reader sees the
    file up to the last append). The owner replaces the file atomically with the final
    trajectory when it ends normally. Not thread-safe.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.rows = 0  # poses written
        self._file = None

    def append(self, timestamps: np.ndarray, poses: np.ndarray) -> None:
        """Append these poses (the first call starts the file, replacing what was there)."""
        lines = _tum_lines(self.path, timestamps, poses)
        if not lines:
            return
        if self._file is None:
            make_folder(self.path.parent)
            self._file = open(self.path, "w", encoding="utf-8")  # noqa: SIM115 - kept open between appends
            lines.insert(0, f"# {_COLUMNS}")
        self._file.write("\n".join(lines) + "\n")
        self._file.flush()
        os.fsync(self._file.fileno())
        self.rows += len(timestamps)

    def close(self) -> None:
        """Stop appending (the file stays)."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def discard(self) -> None:
        """Close and delete the file: its trajectory was written elsewhere; the next append starts anew."""
        self.close()
        self.path.unlink(missing_ok=True)
        self.rows = 0
