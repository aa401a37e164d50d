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

import torch

from ..geometry import orthonormalise, se3_exp, skew


@dataclass
class Linearisation:
    """Robust residual rows at one pose: ``residuals`` in units of their noise sigma."""

    residuals: torch.Tensor  # (M,)
    jacobian: torch.Tensor  # (M, 6) d residual / d xi
    huber: float  # robust threshold, in sigmas

    @property
    def weights(self) -> torch.Tensor:
        """Iteratively reweighted least squares weights of the Huber cost."""
        magnitude = self.residuals.abs()
        return torch.where(magnitude <= self.huber, torch.ones_like(magnitude), self.huber / magnitude.clamp_min(1e-12))

    def cost(self) -> float:
        """Mean Huber cost per row (a mean, since a step may move rows in or out of view)."""
        magnitude = self.residuals.abs()
        rho = torch.where(magnitude <= self.huber, 0.5 * magnitude**2, self.huber * (magnitude - 0.5 * self.huber))
        return float(rho.mean())

    @staticmethod
    def concatenate(parts: list[Linearisation | None]) -> Linearisation | None:
        parts = [p for p in parts if p is not None and len(p.residuals)]
        if not parts:
            return None
        return Linearisation(
            torch.cat([p.residuals for p in parts]), torch.cat([p.jacobian for p in parts]), parts[0].huber
        )


def point_jacobian(points: torch.Tensor) -> torch.Tensor:
    """d X / d xi (..., 3, 6) of current-camera points ``X`` (..., 3) under ``T exp(xi)``."""
    minus_eye = -torch.eye(3, dtype=points.dtype, device=points.device).expand(*points.shape[:-1], 3, 3)
    return torch.cat([skew(points), minus_eye], dim=-1)


def projection_jacobian(fx: float, fy: float, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """d u / d X and d v / d X (..., 3) of the pinhole projection of camera points (..., 3)."""
    x, y, z = points[..., 0], points[..., 1], points[..., 2].clamp_min(1e-6)
    zero = torch.zeros_like(z)
    du = torch.stack([fx / z, zero, -fx * x / z**2], dim=-1)
    dv = torch.stack([zero, fy / z, -fy * y / z**2], dim=-1)
    return du, dv


def refine_pose(
    pose: torch.Tensor, linearise: Callable[[torch.Tensor], Linearisation | None], iterations: int,
    damping: float = 1e-3, converged: float = 1e-4,
) -> tuple[torch.Tensor, int]:
    """Levenberg-Marquardt from ``pose``; returns the refined pose and the accepted steps.

    A step is kept only when the robust cost falls; a rejected step raises the damping, so the
    result is never worse (by this cost) than the start. An accepted step below ``converged``
    (radians and metres: 0.1 mm) ends the refinement: the next would change nothing visible.
    """
    current = linearise(pose)
    if current is None:
        return pose, 0
    cost = current.cost()
    accepted = 0
    for _ in range(iterations):
        weights = current.weights
        weighted = current.jacobian * weights[:, None]
        hessian = current.jacobian.T @ weighted
        gradient = weighted.T @ current.residuals
        diagonal = torch.diagonal(hessian).clamp_min(1e-9)
        # Positive definite by the clamped diagonal; non-finite rows give a non-finite step.
        step = torch.linalg.solve(hessian + damping * torch.diag(diagonal), -gradient)
        if not bool(torch.isfinite(step).all()):
            break
        candidate = orthonormalise(pose @ se3_exp(step))
        trial = linearise(candidate)
        trial_cost = trial.cost() if trial is not None else float("inf")
        if trial_cost < cost:
            pose, current, cost, damping = candidate, trial, trial_cost, damping / 10
            accepted += 1
            if float(step.abs().max()) < converged:
                break
        else:
            damping *= 10
    return pose, accepted
