"""Geometric verification of keypoint matches with depth: RANSAC PnP on 3D-2D correspondences.

The reference frame's depth lifts its keypoints to 3D; PnP + RANSAC finds the relative pose
that reprojects most of them onto their matches in the current image. The inliers feed the
keypoint losses and the verified pose becomes a candidate initial guess for tracking, which
is what keeps large inter-frame motions trackable.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry import PinholeCamera
from .base import FrameFeatures

_MIN_POINTS = 6  # below this PnP + RANSAC has no redundancy to verify anything
# RANSAC only has to find a consensus; ``min_inliers`` tests the inlier set re-selected at the
# refined pose, which grows when the minimal-sample pose was off (under fast motion a consensus
# of 24 refined to 42 inliers), as relocalisation in feature-based SLAM commonly does.
_MIN_CONSENSUS = 10
_REFINEMENT_ROUNDS = 2
# Levenberg-Marquardt steps per refinement round. OpenCV's default (20, to a change of
# FLT_EPSILON) goes on after convergence: on 885 rounds of the dev sequences (fr1xyz, fast, fast
# every 10th frame) 3 steps gave bit for bit its pose, 2 a few within 3e-5; 5 costs 0.31 ms a
# round against its 0.43.
_REFINEMENT_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 5, float(np.finfo(np.float32).eps))


@dataclass
class Correspondences:
    """Matches between a reference frame and the current one, lifted with the reference depth."""

    ref_pixels: np.ndarray  # (M, 2) float32 keypoints in the reference image
    cur_pixels: np.ndarray  # (M, 2) float32 their matches in the current image
    ref_points: np.ndarray  # (M, 3) float32 reference-camera points
    inliers: np.ndarray  # (M,) bool, consistent with ``relative``
    relative: np.ndarray | None  # 4x4 current-from-reference transform, None when unverified
    ref_indices: np.ndarray  # (M,) keypoint indices in the reference features
    cur_indices: np.ndarray  # (M,) keypoint indices in the current features
    cur_sigmas: np.ndarray  # (M,) localisation sigma (pixels) of the current keypoints
    ref_keypoints: np.ndarray  # (K, 2) float32 all the reference's keypoints, which ref_indices index

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum()) if self.relative is not None else 0

    @property
    def verified(self) -> bool:
        return self.relative is not None

    @property
    def inlier_spread(self) -> float:
        """sqrt(det) of the covariance of the inliers' current-image pixels (px^2): near 0 when
        they crowd into one spot, about 25 000 when they cover a 640x480 image evenly."""
        pixels = self.cur_pixels[self.inliers].astype(np.float64)
        if len(pixels) < 3:
            return 0.0
        return float(np.sqrt(max(np.linalg.det(np.cov(pixels.T)), 0.0)))


def keypoint_depths(pixels: np.ndarray, depth: np.ndarray, max_jump: float = 0.05) -> np.ndarray:
    """Depth at each keypoint's nearest pixel, 0 where missing or on a depth discontinuity.

    A keypoint on an object edge often has foreground and background within a pixel; its
    nearest-pixel depth is then a coin toss, so points whose 3x3 depth range exceeds
    ``max_jump`` times the depth are dropped.
    """
    h, w = depth.shape
    u = np.clip(np.rint(pixels[:, 0]).astype(int), 1, w - 2)
    v = np.clip(np.rint(pixels[:, 1]).astype(int), 1, h - 2)
    window = np.stack([depth[v + dv, u + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)], axis=1)
    z = depth[v, u]
    spread = window.max(axis=1) - np.where(window > 0, window, np.inf).min(axis=1)
    ok = (z > 0) & (window > 0).all(axis=1) & (spread <= max_jump * z)
    return np.where(ok, z, 0.0).astype(np.float32)


def _transform(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = cv2.Rodrigues(rvec)[0]
    out[:3, 3] = tvec.reshape(3)
    return out


def reprojection_errors(relative: np.ndarray, points: np.ndarray, pixels: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """Pixel distance between ``pixels`` and ``points`` moved by ``relative`` and projected."""
    moved = points @ relative[:3, :3].T + relative[:3, 3]
    z = np.maximum(moved[:, 2], 1e-6)
    u = camera.fx * moved[:, 0] / z + camera.cx
    v = camera.fy * moved[:, 1] / z + camera.cy
    error = np.hypot(u - pixels[:, 0], v - pixels[:, 1])
    return np.where(moved[:, 2] > 1e-3, error, np.inf)


def verify_matches(
    reference: FrameFeatures,
    current: FrameFeatures,
    matches: np.ndarray,
    reference_depths: np.ndarray,
    camera: PinholeCamera,
    threshold_px: float = 3.0,
    iterations: int = 200,
    min_inliers: int = 15,
    seed: int = 0,
) -> Correspondences:
    """RANSAC PnP (AP3P minimal sets, Levenberg-Marquardt refinement on the inliers).

    ``reference_depths`` (K,): :func:`keypoint_depths` of every reference keypoint, worked out
    once per reference (a tracked frame is matched against one reference many times)."""
    z = reference_depths[matches[:, 0]] if len(matches) else np.zeros(0, np.float32)
    keep = z > 0
    matches = matches[keep]
    ref_px = reference.keypoints[matches[:, 0]].astype(np.float32)
    cur_px = current.keypoints[matches[:, 1]].astype(np.float32)
    z = z[keep]
    points = np.stack(
        [(ref_px[:, 0] - camera.cx) / camera.fx * z, (ref_px[:, 1] - camera.cy) / camera.fy * z, z], axis=1
    ).astype(np.float32).reshape(-1, 3)
    result = Correspondences(
        ref_px, cur_px, points, np.zeros(len(matches), dtype=bool), None, matches[:, 0], matches[:, 1],
        current.keypoint_sigmas(matches[:, 1]), reference.keypoints,
    )
    if len(matches) < max(_MIN_POINTS, min_inliers):
        return result
    cv2.setRNGSeed(seed)
    k = camera.K.astype(np.float64)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        points.astype(np.float64), cur_px.astype(np.float64), k, None,
        iterationsCount=iterations, reprojectionError=threshold_px, confidence=0.999, flags=cv2.SOLVEPNP_AP3P,
    )
    if not ok or inliers is None or len(inliers) < min(min_inliers, _MIN_CONSENSUS):
        return result
    # Re-select the inliers at the refined pose and refine again: the RANSAC inlier set was
    # chosen at a minimal-sample pose, and one more round roughly halves the pose error.
    # A keypoint from a coarse pyramid level may sit further off (tolerance scaled by its sigma).
    tolerance = threshold_px * np.maximum(result.cur_sigmas, 1.0)
    mask = np.zeros(len(points), dtype=bool)
    mask[inliers[:, 0]] = True
    for _ in range(_REFINEMENT_ROUNDS):
        rvec, tvec = cv2.solvePnPRefineLM(
            points[mask].astype(np.float64), cur_px[mask].astype(np.float64), k, None, rvec, tvec,
            criteria=_REFINEMENT_CRITERIA,
        )
        relative = _transform(rvec, tvec)
        mask = reprojection_errors(relative, points, cur_px, camera) < tolerance
        if mask.sum() < min_inliers:
            return result
    result.inliers = mask
    result.relative = relative
    return result
