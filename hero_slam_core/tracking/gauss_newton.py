"""Levenberg-Marquardt pose refinement on the warping residuals.

First-order steps (Adam) on the warping losses barely move a verified keypoint pose in the few
iterations a live tracker can afford; the same photometric, depth and reprojection residuals
solved as a robust least-squares problem converge in two or three steps. Terms that can
linearise their residuals offer :class:`Linearisation` rows; the tracker refines its initial pose
with them and then evaluates the configured losses as before.

The pose variable is a right perturbation of the camera-to-world pose, ``T' = T exp(xi)`` with
``xi = [omega, v]`` in the current camera's axes, so a camera-frame point ``X`` of the
reference moves to ``exp(-xi) X ~ X + [X]x omega - v``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from ..geometry import PinholeProjection, se3_exp, to_host, to_tensor


@dataclass
class Linearisation:
    """Robust residual rows at one pose: ``residuals`` in units of their noise sigma.

    ``mask`` marks the rows that count (None: all). A term keeps rows of patches out of view
    in place and masks them, which costs less than gathering the visible ones (on a CPU the
    warping residuals are a few thousand rows: the count of tensor operations sets the time).
    """

    residuals: torch.Tensor  # (M,)
    # (6, M) d residual / d xi, one row per pose direction (the normal equations and the
    # columns' assembly run about 3x faster this way round); None where only the cost is wanted.
    jacobian: torch.Tensor | None
    huber: float  # robust threshold, in sigmas
    mask: torch.Tensor | None = None  # (M,) bool

    @property
    def weights(self) -> torch.Tensor:
        """Iteratively reweighted least squares weights of the Huber cost (0 on masked rows)."""
        weights = self.residuals.abs().clamp_min_(self.huber).reciprocal_().mul_(self.huber)  # 1 inside the threshold
        return weights if self.mask is None else weights * self.mask

    @property
    def rows(self) -> int:
        """Rows that count."""
        return len(self.residuals) if self.mask is None else int(self.mask.sum())

    def cost(self) -> float:
        """Mean Huber cost per counted row (a mean, since a step may move rows in or out of
        view); infinite when no row counts. Huber's rho as (r^2 - max(|r| - huber, 0)^2) / 2:
        both branches in half the tensor operations."""
        count = self.rows
        if not count:
            return float("inf")
        excess = (self.residuals.abs() - self.huber).clamp_min_(0)
        twice_rho = torch.addcmul(self.residuals * self.residuals, excess, excess, value=-1)
        return float((twice_rho if self.mask is None else twice_rho * self.mask).sum()) / (2 * count)

    @staticmethod
    def concatenate(parts: list[Linearisation | None]) -> Linearisation | None:
        parts = [p for p in parts if p is not None and len(p.residuals)]
        if not parts:
            return None
        if len(parts) == 1:
            return parts[0]
        masks = None
        if any(p.mask is not None for p in parts):
            masks = torch.cat([p.mask if p.mask is not None else torch.ones_like(p.residuals, dtype=torch.bool)
                               for p in parts])
        jacobian = None if any(p.jacobian is None for p in parts) else torch.cat([p.jacobian for p in parts], dim=1)
        return Linearisation(torch.cat([p.residuals for p in parts]), jacobian, parts[0].huber, masks)


def image_jacobian(
    projection: PinholeProjection, normalised: torch.Tensor, inverse_z: torch.Tensor,
    slope_u: torch.Tensor, slope_v: torch.Tensor,
) -> torch.Tensor:
    """d I(pi(X)) / d xi (6, ...) of an image with slopes ``slope_u``, ``slope_v`` at the
    projections of current-camera points, given by their normalised coordinates (2, ...) and
    1 / z (``projection.normalise``), under ``T exp(xi)``, in closed form (the chain through the
    3x6 point Jacobian, multiplied out: a few elementwise products instead of batched small
    matrix products). Slopes (1, 0) and (0, 1) give d u / d xi and d v / d xi. The slopes
    broadcast against the points' shape: slopes of several images stacked in front, (K, ...),
    give their K Jacobians (6, K, ...) from one call."""
    xn, yn = normalised
    a, b = projection.fx * slope_u, projection.fy * slope_v
    c = torch.addcmul(a * xn, b, yn)
    negative_inverse_z = -inverse_z
    return torch.stack([torch.addcmul(b, yn, c), torch.addcmul(a, xn, c).neg_(), a * yn - b * xn,
                        a * negative_inverse_z, b * negative_inverse_z, c * inverse_z])


def depth_jacobian(points: torch.Tensor) -> torch.Tensor:
    """d z / d xi (6, ...) of current-camera points, channel first (3, ...), under ``T exp(xi)``."""
    x, y, _ = points
    zero = torch.zeros_like(x)
    return torch.stack([-y, x, zero, zero, zero, -torch.ones_like(zero)])


def refine_pose(
    pose: torch.Tensor, linearise: Callable[..., Linearisation | None], iterations: int,
    damping: float = 1e-3, converged: float = 1e-4,
) -> tuple[torch.Tensor, int]:
    """Levenberg-Marquardt from ``pose``; returns the refined pose and the accepted steps.

    A step is kept only when the robust cost falls; a rejected step raises the damping, so the
    result is never worse (by this cost) than the start, and it is a pose that was linearised, so
    a term may keep what it computed there (exp of a twist is a rotation to rounding; the caller
    re-projects its final pose onto SO(3)). An accepted step below ``converged`` (radians and
    metres: 0.1 mm) ends the refinement: the next would change nothing visible.
    ``linearise(pose, jacobian=False)`` may leave the Jacobian out: a trial pose that no step
    will leave from (the last one, or one reached by a step below ``converged``) is only judged
    by its cost (a third of a linearisation's work saved).
    """
    current = linearise(pose)
    if current is None:
        return pose, 0
    cost = current.cost()
    accepted = 0
    host = to_host(pose)  # the pose algebra of one pose runs on the host (see geometry)
    for iteration in range(iterations):
        weights = current.weights
        weighted = current.jacobian * weights
        hessian = weighted @ current.jacobian.T
        gradient = weighted @ current.residuals
        diagonal = torch.diagonal(hessian).clamp_min(1e-9)
        # Positive definite by the clamped diagonal; non-finite rows give a non-finite step.
        step = to_host(torch.linalg.solve(hessian + damping * torch.diag(diagonal), -gradient))
        if not np.isfinite(step).all():
            break
        candidate_host = host @ se3_exp(step)
        candidate = to_tensor(candidate_host, pose)
        small = np.abs(step).max() < converged  # accepted, it ends the refinement
        trial = linearise(candidate, jacobian=iteration < iterations - 1 and not small)
        trial_cost = trial.cost() if trial is not None else float("inf")
        if trial_cost < cost:
            host, pose, current, cost, damping = candidate_host, candidate, trial, trial_cost, damping / 10
            accepted += 1
            if small:
                break
        else:
            damping *= 10
    return pose, accepted
