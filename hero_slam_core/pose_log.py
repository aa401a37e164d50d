"""Append-only per-frame records in preallocated numpy arrays.

A live tracker records 30 frames a second for hours. One Python object per frame (a pose array,
its timestamp, a dict entry) cost about 500 bytes and, mixed with each frame's large transient
buffers, kept the heap from giving freed memory back; rows in arrays that double when full take
120 bytes a frame (up to twice that reserved) and a few dozen allocations in a whole run.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

_INITIAL_ROWS = 1024


class GrowingArray:
    """Rows of one shape and dtype, appended at amortised constant cost.

    ``values`` is a view of the rows written so far; a later append never changes them (a full
    buffer is copied into one twice its size), so a reader may keep the view without a lock.
    """

    def __init__(self, row_shape: tuple[int, ...] = (), dtype: type = np.float64):
        self._data = np.empty((_INITIAL_ROWS, *row_shape), dtype=dtype)
        self._count = 0

    def append(self, row) -> None:
        if self._count == len(self._data):
            grown = np.empty((2 * len(self._data), *self._data.shape[1:]), dtype=self._data.dtype)
            grown[: self._count] = self._data
            self._data = grown
        self._data[self._count] = row
        self._count += 1

    def __len__(self) -> int:
        return self._count

    @property
    def values(self) -> np.ndarray:
        return self._data[: self._count]


class PoseLog:
    """Every processed frame's timestamp and pose relative to the keyframe it was tracked against.

    Poses are stored relative so that bundle adjustment's later corrections of the keyframes
    reach every frame when the trajectory is composed. Not thread-safe: :class:`~.slam.Slam`
    appends and reads under its poses lock.
    """

    def __init__(self):
        self._stamps = GrowingArray()
        self._references = GrowingArray(dtype=np.int64)
        self._relative = GrowingArray((3, 4))  # the bottom row of a rigid transform is implied

    def append(self, timestamp: float, reference: int, relative: np.ndarray) -> None:
        self._stamps.append(timestamp)
        self._references.append(reference)
        self._relative.append(relative[:3])

    def __len__(self) -> int:
        return len(self._stamps)

    def trajectory(self, keyframe_poses: Mapping[int, np.ndarray], start: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Timestamps (N,) and camera-to-world poses (N, 4, 4) of the rows from ``start`` on: each
        keyframe's pose now @ relative."""
        count = len(self) - start
        if count <= 0:
            return np.zeros(0), np.zeros((0, 4, 4))
        ids, which = np.unique(self._references.values[start:], return_inverse=True)
        relative = np.zeros((count, 4, 4))
        relative[:, :3] = self._relative.values[start:]
        relative[:, 3, 3] = 1.0
        keyframes = np.stack([keyframe_poses[int(i)] for i in ids])
        return self._stamps.values[start:].copy(), keyframes[which] @ relative
