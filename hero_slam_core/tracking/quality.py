"""Tracking quality: is this frame's loss in line with the recent well-tracked frames?"""

from __future__ import annotations

from collections import deque
from statistics import median

from ..config import TrackingConfig

_HISTORY = 30
_LOSS_FLOOR = 1e-6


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
