"""What a map publisher reads, whoever builds the map.

The ``mapper`` node publishes from a :class:`~.map_builder.MapBuilder` it feeds with keyframes;
inside the ``slam`` node it publishes from the tracker's :class:`~hero_slam_core.slam.Slam`,
which maps as it tracks. Both offer this view, safe to call from another thread.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class MapView(Protocol):
    generation: int  # changes on every reset: what was published from the old map is stale
    version: int  # changes whenever keyframes or their poses change (within one generation)

    @property
    def initialised(self) -> bool:
        """True once the first keyframe is mapped."""

    def mesh(self, voxel: float | None = None):
        """Coloured trimesh of the field (empty without one)."""

    def cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) and colours (N, 3, float [0, 1]) of the stored keyframe pixels."""

    def keyframe_trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Timestamps (N,) and refined camera-to-world poses (N, 4, 4) of the keyframes, in time order."""

    def newest_stamp(self) -> float | None:
        """Timestamp of the newest keyframe (None before the first)."""

    def correction(self) -> np.ndarray:
        """map_to_odom: the newest keyframe's refined pose times the inverse of its tracked pose."""
