"""Tracking quality: is this frame's loss in line with the recent well-tracked frames?"""

from __future__ import annotations

import math
from collections import deque
from statistics import median

import numpy as np

from ..config import TrackingConfig
from ..geometry import rotation_angle

_HISTORY = 30
_LOSS_FLOOR = 1e-6
_SHORTEST_STEP_S = 1 / 30  # camera drivers bunch stamps; a motion limit is judged over a frame's time at least


def implausible_motion(previous: np.ndarray, pose: np.ndarray, elapsed_s: float, max_speed_m_s: float,
                       max_turn_deg_s: float) -> str | None:
    """Why a camera cannot have gone from ``previous`` to ``pose`` (host camera-to-world) in
    ``elapsed_s``: faster than either limit (0: none), over at least a 30-Hz frame's time. None
    when it can, or without a usable time step (not positive: missing or repeated stamps)."""
    if not elapsed_s > 0:
        return None
    span = max(elapsed_s, _SHORTEST_STEP_S)
    distance = float(np.linalg.norm(pose[:3, 3] - previous[:3, 3]))
    angle = math.degrees(rotation_angle(previous[:3, :3].T @ pose[:3, :3]))
    if not (0 < max_speed_m_s * span < distance or 0 < max_turn_deg_s * span < angle):
        return None
    return (f"the pose jumped {distance:.2f} m and {angle:.0f} deg in {elapsed_s:.3f} s since the last tracked frame "
            f"(faster than tracking.max_speed_m_s = {max_speed_m_s:g} or max_turn_deg_s = {max_turn_deg_s:g}): "
            "wrong matches, not motion")


class TrackingQuality:
    """Classifies frames ok / weak / lost from the loss relative to a running median.

    Absolute loss values depend on the scene and the configured weights; a ratio to the
    recent accepted frames does not. Too little valid depth caps the state at ``weak``.
    """

    def __init__(self, cfg: TrackingConfig):
        self.cfg = cfg
        self.history: deque[float] = deque(maxlen=_HISTORY)

    def reset(self) -> None:
        self.history.clear()

    def assess(
        self, loss: float, valid_fraction: float, inliers: int | None = None, features_only: bool = False,
        clustered: bool = False,
    ) -> tuple[str, float]:
        """State and a score in [0, 1] from the loss ratio and, with features, the inlier count.

        ``inliers`` is None when no feature verification ran (rendering profile); 0 when it
        ran and failed. With ``features_only`` (no field to fall back on) a failed
        verification means lost: the loss then lacks its keypoint terms, so its ratio to
        the history says nothing. ``clustered`` (verified inliers crowded into one spot, see
        ``tracking.min_inlier_spread``) caps the state at weak, like too little valid depth.
        """
        if loss != loss or loss == float("inf"):
            return "lost", 0.0
        reference = median(self.history) if self.history else loss
        # The floor keeps noise-free input (a median of ~0) from making every later frame lost.
        ratio = loss / max(reference, _LOSS_FLOOR)
        quality = min(1.0, 1.0 / max(ratio, 1e-12))
        if inliers is not None:
            quality = min(quality, inliers / max(self.cfg.weak_inliers, 1))
        if ratio > self.cfg.lost_loss_ratio:
            return "lost", quality
        state = "weak" if ratio > self.cfg.weak_loss_ratio else "ok"
        if inliers is not None and inliers < self.cfg.weak_inliers:
            if features_only and inliers == 0:
                return "lost", quality
            state = "weak"
        if valid_fraction < self.cfg.min_valid_fraction or clustered:
            state = "weak"
        if state == "ok":
            self.history.append(loss)
        return state, quality
