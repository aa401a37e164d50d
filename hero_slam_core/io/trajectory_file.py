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
from .atomic import write_text_atomic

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


def write_tum_trajectory(path: str | os.PathLike, timestamps: np.ndarray, poses: np.ndarray) -> None:
    """Write camera-to-world ``poses`` (N, 4, 4) at ``timestamps`` (N,) as a TUM file, atomically.

    Rotations are projected to the nearest rotation matrix, and quaternions are written
    normalised with ``qw >= 0`` so that identical poses always produce identical text.
    """
    timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) != len(timestamps):
        raise ValueError(f"need (N, 4, 4) poses for N timestamps, got {poses.shape} and {timestamps.shape}")
    if not (np.isfinite(poses).all() and np.isfinite(timestamps).all()):
        raise UserError(f"refusing to write non-finite poses or timestamps to {path}")
    quats = rotation_to_quaternion(poses[:, :3, :3])
    lines = [f"# {_COLUMNS}"]
    for stamp, pose, q in zip(timestamps, poses, quats):
        tx, ty, tz = pose[:3, 3]
        lines.append(
            f"{stamp:.6f} {tx:.9f} {ty:.9f} {tz:.9f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}"
        )
    write_text_atomic(path, "\n".join(lines) + "\n")
