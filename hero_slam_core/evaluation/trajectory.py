"""Trajectory accuracy the way the TUM RGB-D benchmark measures it (ATE and RPE).

The numbers must be comparable with published tables, so the rules follow the benchmark's
tools: timestamps associate greedily by increasing time difference (one-to-one, strictly
below ``max_difference``), the estimate is aligned to ground truth with a rigid
Horn/Umeyama fit (no scale, RGB-D has metric depth), and ATE is the RMSE of the aligned
position residuals. RPE compares relative motions over a fixed time (or frame) step.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ..errors import UserError
from ..io.trajectory_file import read_tum_trajectory

FAILED_ATE_M = 0.30  # the paper's rule: above 30 cm a sequence counts as FAILED


def associate(
    t_a: np.ndarray, t_b: np.ndarray, max_difference: float = 0.02, offset: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Match timestamps one-to-one: pairs with ``|a - (b + offset)| < max_difference``.

    Candidates are taken greedily by increasing difference (ties by a, then b), as the TUM
    ``associate.py`` does; only pairs inside a sorted search window are ever formed, so the
    cost is about O((N + M) log M + K) for K candidate pairs. Returns index arrays into
    ``t_a`` and ``t_b``, sorted by ``t_a``.
    """
    a = np.asarray(t_a, dtype=np.float64).reshape(-1)
    b = np.asarray(t_b, dtype=np.float64).reshape(-1)
    shifted = b + offset
    order_b = np.argsort(shifted, kind="stable")
    sorted_b = shifted[order_b]
    # A slightly widened window, then the exact test, so rounding never loses a pair.
    slack = max_difference * (1 + 1e-9) + 1e-12
    lo = np.searchsorted(sorted_b, a - slack, side="left")
    hi = np.searchsorted(sorted_b, a + slack, side="right")
    counts = hi - lo
    cand_a = np.repeat(np.arange(len(a)), counts)
    starts = np.repeat(lo - (np.cumsum(counts) - counts), counts)
    cand_b = order_b[np.arange(counts.sum()) + starts]
    diff = np.abs(a[cand_a] - shifted[cand_b])
    keep = diff < max_difference
    cand_a, cand_b, diff = cand_a[keep], cand_b[keep], diff[keep]
    order = np.lexsort((b[cand_b], a[cand_a], diff))

    used_a = np.zeros(len(a), dtype=bool)
    used_b = np.zeros(len(b), dtype=bool)
    idx_a, idx_b = [], []
    for i, j in zip(cand_a[order].tolist(), cand_b[order].tolist()):
        if not (used_a[i] or used_b[j]):
            used_a[i] = used_b[j] = True
            idx_a.append(i)
            idx_b.append(j)
    idx_a, idx_b = np.asarray(idx_a, dtype=np.int64), np.asarray(idx_b, dtype=np.int64)
    by_time = np.lexsort((b[idx_b], a[idx_a]))
    return idx_a[by_time], idx_b[by_time]


def align_rigid(est_xyz: np.ndarray, gt_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation and translation with ``R @ est + t ~ gt`` (Umeyama, no scale).

    The SVD solution is corrected for reflections, so R is always a proper rotation.
    """
    est = np.asarray(est_xyz, dtype=np.float64)
    gt = np.asarray(gt_xyz, dtype=np.float64)
    if est.shape != gt.shape or est.ndim != 2 or est.shape[1] != 3:
        raise ValueError(f"need two (N, 3) point sets, got {est.shape} and {gt.shape}")
    mu_est, mu_gt = est.mean(axis=0), gt.mean(axis=0)
    cross = (est - mu_est).T @ (gt - mu_gt)
    u, _, vt = np.linalg.svd(cross)
    sign = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rotation = vt.T @ np.diag([1.0, 1.0, sign]) @ u.T
    return rotation, mu_gt - rotation @ mu_est


def _positions(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses or (N, 3) positions -> (N, 3) positions."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim == 3 and poses.shape[1:] == (4, 4):
        return poses[:, :3, 3]
    if poses.ndim == 2 and poses.shape[1] == 3:
        return poses
    raise ValueError(f"need (N, 4, 4) poses or (N, 3) positions, got {poses.shape}")


@dataclass
class AteResult:
    """Absolute trajectory error after rigid alignment; distances in metres."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    n_matched: int
    timestamps: np.ndarray  # (n,) ground-truth stamps of the matched pairs
    aligned_xyz: np.ndarray  # (n, 3) estimate positions after alignment
    gt_xyz: np.ndarray  # (n, 3) matched ground-truth positions
    residuals: np.ndarray  # (n,) position error per matched pair
    R: np.ndarray
    t: np.ndarray

    @property
    def failed(self) -> bool:
        return self.rmse > FAILED_ATE_M


def ate(
    gt_t: np.ndarray, gt_poses: np.ndarray, est_t: np.ndarray, est_poses: np.ndarray,
    max_difference: float = 0.02,
) -> AteResult:
    """ATE of an estimate against ground truth (poses camera-to-world, or positions)."""
    gt_all, est_all = _positions(gt_poses), _positions(est_poses)
    idx_gt, idx_est = associate(gt_t, est_t, max_difference)
    if len(idx_gt) < 3:
        raise UserError(
            f"only {len(idx_gt)} of {len(est_all)} estimated poses have a ground-truth timestamp within "
            f"{max_difference} s (need at least 3): do both trajectories use the same clock?"
        )
    gt_xyz, est_xyz = gt_all[idx_gt], est_all[idx_est]
    rotation, translation = align_rigid(est_xyz, gt_xyz)
    aligned = est_xyz @ rotation.T + translation
    residuals = np.linalg.norm(aligned - gt_xyz, axis=1)
    return AteResult(
        rmse=float(np.sqrt(np.mean(residuals**2))),
        mean=float(residuals.mean()),
        median=float(np.median(residuals)),
        std=float(residuals.std()),
        min=float(residuals.min()),
        max=float(residuals.max()),
        n_matched=len(residuals),
        timestamps=np.asarray(gt_t, dtype=np.float64)[idx_gt],
        aligned_xyz=aligned,
        gt_xyz=gt_xyz,
        residuals=residuals,
        R=rotation,
        t=translation,
    )


@dataclass
class RpeResult:
    """Relative pose error over pairs ``delta`` apart (metres and degrees per step)."""

    trans_rmse: float
    rot_rmse_deg: float
    trans_mean: float
    rot_mean_deg: float
    n_pairs: int
    delta: float
    delta_unit: str
    trans_errors: np.ndarray
    rot_errors_deg: np.ndarray


def _nearest_index(sorted_values: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Index of the nearest element of a non-empty ascending array per query (ties: lower)."""
    if len(sorted_values) == 1:
        return np.zeros(len(queries), dtype=np.int64)
    right = np.clip(np.searchsorted(sorted_values, queries), 1, len(sorted_values) - 1)
    left = right - 1
    pick_right = np.abs(sorted_values[right] - queries) < np.abs(queries - sorted_values[left])
    return np.where(pick_right, right, left)


def _invert(poses: np.ndarray) -> np.ndarray:
    inverse = np.zeros_like(poses)
    rt = np.swapaxes(poses[:, :3, :3], 1, 2)
    inverse[:, :3, :3] = rt
    inverse[:, :3, 3] = -(rt @ poses[:, :3, 3:])[..., 0]
    inverse[:, 3, 3] = 1.0
    return inverse


def _by_time(stamps: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    stamps = np.asarray(stamps, dtype=np.float64)
    order = np.argsort(stamps, kind="stable")
    return stamps[order], np.asarray(poses, dtype=np.float64)[order]


def rpe(
    gt_t: np.ndarray, gt_poses: np.ndarray, est_t: np.ndarray, est_poses: np.ndarray,
    delta: float = 1.0, delta_unit: str = "s", max_difference: float = 0.02,
) -> RpeResult:
    """RPE with the TUM ``evaluate_rpe --fixed_delta`` rules, all pairs (no sampling).

    Every estimated pose i is paired with the pose j nearest to ``delta`` later (in seconds
    for ``delta_unit='s'``, in frames for ``'frames'``); as in the TUM tool, a pair whose j
    falls on the last pose is dropped (it usually means the step ran past the end). Each pose
    takes the nearest ground-truth pose, and pairs whose ground truth is more than
    ``max_difference`` seconds away are skipped (the TUM tool uses twice the ground-truth
    period, 0.02 s for TUM's 100 Hz ground truth). The error of a pair is, as in the tool's
    code, ``(E_i^-1 E_j) (G_i^-1 G_j)^-1``: its translation norm and rotation angle.
    """
    if delta_unit not in ("s", "frames"):
        raise UserError(f"RPE delta unit must be 's' or 'frames', got '{delta_unit}'")
    if not delta > 0:
        raise UserError(f"RPE delta must be positive, got {delta}")
    if len(gt_t) == 0 or len(est_t) < 2:
        raise UserError(f"RPE needs ground truth and at least 2 estimated poses, got {len(gt_t)} and {len(est_t)}")
    est_t, est_poses = _by_time(est_t, est_poses)
    gt_t, gt_poses = _by_time(gt_t, gt_poses)

    gt_index = _nearest_index(gt_t, est_t)
    has_gt = np.abs(gt_t[gt_index] - est_t) <= max_difference
    steps = est_t if delta_unit == "s" else np.arange(len(est_t), dtype=np.float64)
    first = np.arange(len(est_t))
    second = _nearest_index(steps, steps + delta)
    keep = (second != len(est_t) - 1) & has_gt[first] & has_gt[second]
    first, second = first[keep], second[keep]
    if len(first) == 0:
        raise UserError(
            f"no pose pairs {delta} {delta_unit} apart with ground truth within {max_difference} s: "
            "is the trajectory long enough and on the ground truth's clock?"
        )
    est_rel = _invert(est_poses[first]) @ est_poses[second]
    gt_rel = _invert(gt_poses[gt_index[first]]) @ gt_poses[gt_index[second]]
    error = est_rel @ _invert(gt_rel)
    trans = np.linalg.norm(error[:, :3, 3], axis=1)
    cos = (np.trace(error[:, :3, :3], axis1=1, axis2=2) - 1) / 2
    rot = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return RpeResult(
        trans_rmse=float(np.sqrt(np.mean(trans**2))),
        rot_rmse_deg=float(np.sqrt(np.mean(rot**2))),
        trans_mean=float(trans.mean()),
        rot_mean_deg=float(rot.mean()),
        n_pairs=len(trans),
        delta=float(delta),
        delta_unit=delta_unit,
        trans_errors=trans,
        rot_errors_deg=rot,
    )


def _per_step(delta: float, unit: str) -> str:
    """'/s' (or '/frame') for a unit step, otherwise an explicit ' per 0.5 s' / ' per 2 frames'."""
    if delta == 1.0:
        return "/s" if unit == "s" else "/frame"
    return f" per {delta:g} {'s' if unit == 's' else 'frames'}"


def evaluate_files(
    gt_path: str | os.PathLike, est_path: str | os.PathLike, max_difference: float = 0.02,
    rpe_delta: float = 1.0, rpe_unit: str = "s",
) -> str:
    """Evaluate a TUM-format estimate against ground truth; a short human-readable report."""
    gt_t, gt_poses = read_tum_trajectory(gt_path)
    est_t, est_poses = read_tum_trajectory(est_path)
    result = ate(gt_t, gt_poses, est_t, est_poses, max_difference)
    relative = rpe(gt_t, gt_poses, est_t, est_poses, rpe_delta, rpe_unit, max_difference)
    step = _per_step(rpe_delta, rpe_unit)
    lines = [
        f"ATE RMSE: {result.rmse * 100:.3f} cm",
        f"matched pairs: {result.n_matched}",
        f"ATE mean: {result.mean * 100:.3f} cm",
        f"ATE median: {result.median * 100:.3f} cm",
        f"ATE max: {result.max * 100:.3f} cm",
        f"RPE pairs: {relative.n_pairs}",
        f"RPE trans: {relative.trans_rmse * 100:.3f} cm{step}",
        f"RPE rot: {relative.rot_rmse_deg:.3f} deg{step}",
    ]
    if result.failed:
        lines.append(f"FAILED: ATE RMSE above {FAILED_ATE_M * 100:.0f} cm")
    return "\n".join(lines)
