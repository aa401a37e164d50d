"""Pose optimisation of one frame against the summed tracking terms."""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import numpy as np
import torch

from ..config import TrackingConfig, uses_field
from ..frames import DeviceFrame
from ..geometry import (
    invert_pose,
    orthonormalise,
    se3_exp,
    se3_log,
    to_host,
    to_tensor,
    update_pose,
)
from .gauss_newton import Linearisation, refine_pose
from .quality import TrackingQuality
from .terms import TrackingContext, TrackingTerm


@dataclass
class TrackingResult:
    """Outcome of tracking one frame."""

    pose: torch.Tensor  # (4, 4) camera-to-world
    loss: float
    state: str  # ok | weak | lost
    quality: float  # 1 = as good as recent frames, towards 0 = worse
    terms: dict[str, float] = field(default_factory=dict)
    iterations: int = 0
    inliers: int | None = None  # verified keypoint matches, None without a feature front-end


MAX_MOTION_EXTRAPOLATION = 10.0  # at most this many times the last motion


def motion_ratio(timestamp: float, previous: float | None, before_previous: float | None) -> float:
    """Time since the last frame over the time between the last two: a live tracker that drops
    frames while busy sees irregular gaps (track 0, 1, then 6), and repeating one frame's motion
    across five frames' time starts the optimisation four frames short. 1 without usable stamps
    (missing, equal or out of order); at most ``MAX_MOTION_EXTRAPOLATION``."""
    if previous is None or before_previous is None or not previous > before_previous or not timestamp > previous:
        return 1.0
    return min((timestamp - previous) / (previous - before_previous), MAX_MOTION_EXTRAPOLATION)


def _scaled_motion(previous: np.ndarray, before_previous: np.ndarray, ratio: float) -> np.ndarray:
    """(T_{t-2}^-1 T_{t-1})^ratio of host poses: the last motion, in the camera frame, continued
    for ``ratio`` times its duration at the same twist."""
    motion = invert_pose(before_previous) @ previous
    return motion if ratio == 1.0 else se3_exp(ratio * se3_log(motion))


def constant_velocity_guess(
    previous: torch.Tensor, before_previous: torch.Tensor | None, ratio: float = 1.0
) -> torch.Tensor:
    """T_t = T_{t-1} (T_{t-2}^-1 T_{t-1})^ratio: repeat the last motion, scaled to the time
    elapsed (``motion_ratio``), or stand still at the start."""
    if before_previous is None:
        return previous.clone()
    host = to_host(previous)
    return to_tensor(orthonormalise(host @ _scaled_motion(host, to_host(before_previous), ratio)), previous)


def offset_motion(
    previous: torch.Tensor, before_previous: torch.Tensor | None, step_s: float, offset_s: float
) -> torch.Tensor | None:
    """T(t)^-1 T(t + offset): where the camera is ``offset_s`` after ``previous``, moving as it did
    over the ``step_s`` from ``before_previous`` (the pose of a depth image taken ``offset_s``
    after its colour image, in the colour camera). None without a motion or an offset."""
    if before_previous is None or offset_s == 0.0 or not step_s > 0 or not math.isfinite(offset_s):
        return None
    motion = _scaled_motion(to_host(previous), to_host(before_previous), offset_s / step_s)
    return to_tensor(motion, previous)


def adam_steps(cfg: TrackingConfig) -> int:
    """Adam steps per tracked frame: with ``keep_best`` the last iteration only scores its pose."""
    return cfg.iterations - 1 if cfg.keep_best else cfg.iterations


class Tracker:
    """Levenberg-Marquardt on the terms' residuals (where they offer them), then Adam on a pose
    update (axis-angle + translation) of the summed losses, keeping the lowest-loss pose."""

    def __init__(self, cfg: TrackingConfig, terms: list[TrackingTerm], lock: threading.Lock):
        if not terms:
            raise ValueError("the tracker needs at least one tracking term")
        self.cfg = cfg
        self.terms = terms
        self.lock = lock
        self.quality = TrackingQuality(cfg)

    def _loss_at(self, active: list[TrackingTerm], pose: torch.Tensor) -> float:
        with self.lock, torch.no_grad():
            return float(sum(sum(term.losses(pose).values()) for term in active))

    def track(self, frame: DeviceFrame, candidates: list[torch.Tensor], context: TrackingContext) -> TrackingResult:
        """Optimise from the lowest-loss candidate initial pose (motion-model guesses, and later
        feature-based estimates); several candidates make one bad guess harmless."""
        active = [term for term in self.terms if term.prepare(frame, context)]
        if not active:
            return TrackingResult(pose=candidates[0].clone(), loss=float("inf"), state="lost", quality=0.0)
        initial_pose = candidates[0]
        if len(candidates) > 1:
            initial_pose = min(candidates, key=lambda pose: self._loss_at(active, pose))
        if self.cfg.gauss_newton_iterations:
            initial_pose, _ = refine_pose(
                initial_pose,
                lambda pose, jacobian=True: Linearisation.concatenate([term.linearise(pose, jacobian) for term in active]),
                self.cfg.gauss_newton_iterations,
            )
        device = initial_pose.device
        rot = torch.zeros(3, device=device, requires_grad=True)
        trans = torch.zeros(3, device=device, requires_grad=True)
        optimiser = None  # none without a step: a scoring-only tracker never imports torch._dynamo
        if adam_steps(self.cfg):
            optimiser = torch.optim.Adam(
                [{"params": [rot], "lr": self.cfg.lr_rotation}, {"params": [trans], "lr": self.cfg.lr_translation}]
            )
        best_loss, best_pose, best_terms = float("inf"), initial_pose.clone(), {}
        last = self.cfg.iterations - 1
        for iteration in range(self.cfg.iterations):
            scoring_only = iteration == last and self.cfg.keep_best  # no step follows: no graph needed
            with self.lock, torch.set_grad_enabled(not scoring_only):
                # Without an optimiser the deltas stay zero: the pose is the initial one (no so3_exp).
                pose = update_pose(initial_pose, rot, trans) if optimiser is not None else initial_pose
                terms = {}
                for term in active:
                    terms.update(term.losses(pose))
                total = sum(terms.values())
                value = float(total.detach())
                if value < best_loss or not self.cfg.keep_best:
                    best_loss, best_pose = value, pose.detach().clone()
                    best_terms = {k: float(v.detach()) for k, v in terms.items()}
                if scoring_only:
                    break  # a step from here would never be evaluated
                optimiser.zero_grad(set_to_none=True)
                total.backward()
            optimiser.step()
        if not self.cfg.keep_best:
            with torch.no_grad():
                best_pose = update_pose(initial_pose, rot, trans)
        corr = context.correspondences
        inliers = corr.n_inliers if corr is not None else None
        even = frame.camera.width * frame.camera.height / 12  # the spread of an evenly covered image
        clustered = corr is not None and corr.verified and corr.inlier_spread < self.cfg.min_inlier_spread * even
        state, quality = self.quality.assess(
            best_loss, frame.valid_fraction, inliers, features_only=not uses_field(self.cfg),
            clustered=clustered,
        )
        return TrackingResult(
            pose=to_tensor(orthonormalise(to_host(best_pose)), best_pose), loss=best_loss, state=state, quality=quality, terms=best_terms,
            iterations=self.cfg.iterations, inliers=inliers,
        )
