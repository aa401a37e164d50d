"""Tests for ATE/RPE, timestamp association, mesh metrics, visibility and plots."""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from realdata import real_data
from scipy.spatial.transform import Rotation

from hero_slam_core.errors import UserError
from hero_slam_core.evaluation import (
    align_rigid,
    associate,
    ate,
    depth_l1,
    evaluate_files,
    mesh_metrics,
    plot_trajectories,
    rpe,
    sample_surface,
    visible_mask,
)
from hero_slam_core.evaluation.plot import _view_axes
from hero_slam_core.geometry import PinholeCamera
from hero_slam_core.io import write_tum_trajectory


def helix_poses(stamps: np.ndarray) -> np.ndarray:
    """A smooth 3-D camera path with changing orientation (camera-to-world)."""
    poses = np.tile(np.eye(4), (len(stamps), 1, 1))
    poses[:, :3, 3] = np.stack([np.cos(stamps), np.sin(0.7 * stamps), 0.2 * stamps], axis=1)
    poses[:, :3, :3] = Rotation.from_rotvec(np.stack([0.1 * stamps, 0.3 * np.sin(stamps), 0 * stamps], 1)).as_matrix()
    return poses


def rigid(rotvec, translation) -> np.ndarray:
    transform = np.eye(4)
    transform[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    transform[:3, 3] = translation
    return transform


# --- association -------------------------------------------------------------------------


def tum_rule_reference(a, b, max_difference, offset):
    """The benchmark's rule written naively: every pair, sorted, taken greedily."""
    candidates = sorted(
        (abs(ta - (tb + offset)), ta, tb, i, j)
        for i, ta in enumerate(a)
        for j, tb in enumerate(b)
        if abs(ta - (tb + offset)) < max_difference
    )
    used_a, used_b, matches = set(), set(), []
    for _, ta, tb, i, j in candidates:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            matches.append((ta, tb, i, j))
    matches.sort()
    return [m[2] for m in matches], [m[3] for m in matches]


@pytest.mark.parametrize("seed", range(4))
def test_associate_matches_brute_force_reference(seed):
    rng = np.random.default_rng(seed)
    a = np.sort(100 + np.arange(300) / 30.0 + rng.normal(0, 0.004, 300))
    b = 100 + np.arange(1000) / 100.0 + rng.normal(0, 0.002, 1000)
    b = rng.permutation(b)  # unsorted input must work too
    offset = rng.uniform(-0.01, 0.01)
    idx_a, idx_b = associate(a, b, 0.02, offset)
    ref_a, ref_b = tum_rule_reference(a.tolist(), b.tolist(), 0.02, offset)
    assert len(ref_a) > 250
    assert idx_a.tolist() == ref_a and idx_b.tolist() == ref_b


def test_associate_is_one_to_one_and_strict():
    idx_a, idx_b = associate([0.0, 0.001, 1.0], [0.0005, 1.25, 5.0], 0.25)
    assert idx_a.tolist() == [0] and idx_b.tolist() == [0]  # |1.0 - 1.25| is not < 0.25
    idx_a, idx_b = associate([1.0, 2.0], [1.5, 2.25], 0.25, offset=-0.5)
    assert idx_a.tolist() == [0] and idx_b.tolist() == [0]  # b + offset: 1.0 and 1.75
    idx_a, idx_b = associate([2.0, 1.0], [1.5], 1.0)
    assert idx_a.tolist() == [1] and idx_b.tolist() == [0]  # equal differences: earlier a wins
    idx_a, idx_b = associate([], [1.0], 0.02)
    assert len(idx_a) == 0 and len(idx_b) == 0


def test_associate_3000_by_3000_is_fast_and_exact():
    rng = np.random.default_rng(7)
    a = rng.uniform(0, 30, 3000)
    b = rng.uniform(0, 30, 3000)
    start = time.perf_counter()
    idx_a, idx_b = associate(a, b, 0.02)
    elapsed = time.perf_counter() - start
    # Independent reference: the full difference matrix, candidates taken greedily.
    diff = np.abs(a[:, None] - b[None, :])
    ii, jj = np.nonzero(diff < 0.02)
    order = np.lexsort((b[jj], a[ii], diff[ii, jj]))
    free_a, free_b, pairs = np.ones(3000, bool), np.ones(3000, bool), []
    for i, j in zip(ii[order], jj[order]):
        if free_a[i] and free_b[j]:
            free_a[i] = free_b[j] = False
            pairs.append((a[i], i, j))
    pairs.sort()
    assert idx_a.tolist() == [p[1] for p in pairs] and idx_b.tolist() == [p[2] for p in pairs]
    assert elapsed < 1.0


# --- alignment ---------------------------------------------------------------------------


def horn_quaternion(model: np.ndarray, data: np.ndarray) -> np.ndarray:
    """Horn (1987): the rotation is the top eigenvector of a 4x4 symmetric matrix."""
    m = (model - model.mean(0)).T @ (data - data.mean(0))
    sxx, sxy, sxz, syx, syy, syz, szx, szy, szz = m.ravel()
    n = np.array(
        [
            [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
            [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
            [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
            [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
        ]
    )
    w, x, y, z = np.linalg.eigh(n)[1][:, -1]
    return Rotation.from_quat([x, y, z, w]).as_matrix()


@pytest.mark.parametrize("seed", range(3))
def test_align_rigid_agrees_with_horn_quaternion_method(seed):
    rng = np.random.default_rng(seed)
    est = rng.normal(size=(200, 3)) * [3, 1, 0.5]
    truth = rigid(rng.normal(size=3), rng.normal(size=3))
    gt = est @ truth[:3, :3].T + truth[:3, 3] + rng.normal(0, 0.05, (200, 3))
    rotation, translation = align_rigid(est, gt)
    np.testing.assert_allclose(rotation, horn_quaternion(est, gt), atol=1e-9)
    np.testing.assert_allclose(translation, gt.mean(0) - rotation @ est.mean(0), atol=1e-9)
    np.testing.assert_allclose(rotation, truth[:3, :3], atol=0.02)


def test_align_rigid_never_returns_a_reflection():
    est = np.random.default_rng(3).normal(size=(50, 3))
    mirrored = est * [1, 1, -1]
    rotation, _ = align_rigid(est, mirrored)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)


# --- ATE -----------------------------------------------------------------------------------


def test_ate_of_rigidly_moved_copy_is_zero():
    stamps = np.arange(0, 20, 0.01)
    gt = helix_poses(stamps)
    moved = rigid([0.3, -1.2, 2.0], [5, -3, 1]) @ gt
    est_stamps = stamps[::3] + 0.004  # 30 Hz estimate, clock jitter below the threshold
    result = ate(stamps, gt, est_stamps, moved[::3])
    assert result.n_matched == len(est_stamps)
    assert result.rmse < 1e-9 and result.max < 1e-9
    np.testing.assert_allclose(result.aligned_xyz, gt[::3, :3, 3], atol=1e-9)
    assert not result.failed


@pytest.mark.parametrize("magnitude, failed", [(0.012, False), (0.29, False), (0.31, True)])
def test_ate_of_known_zero_mean_noise(magnitude, failed):
    # The camera holds each position for two frames; the estimate errs by +d u then -d u,
    # so the best rigid alignment is the identity and the RMSE is exactly d.
    rng = np.random.default_rng(5)
    places = np.cumsum(rng.normal(0, 0.1, (400, 3)), axis=0)
    directions = rng.normal(size=(400, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    gt_xyz = np.repeat(places, 2, axis=0)
    est_xyz = gt_xyz + magnitude * np.stack([directions, -directions], axis=1).reshape(-1, 3)
    stamps = np.arange(800) * 0.1
    result = ate(stamps, gt_xyz, stamps, est_xyz)
    assert result.rmse == pytest.approx(magnitude, abs=1e-12)
    assert result.std == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(result.R, np.eye(3), atol=1e-12)
    assert result.failed is failed


def test_ate_with_too_few_matches_is_a_user_error():
    stamps = np.arange(100) * 0.1
    poses = helix_poses(stamps)
    with pytest.raises(UserError, match=r"only 2 of 100 estimated poses .* within 0.02 s \(need at least 3\)"):
        ate(stamps, poses, np.r_[stamps[:2], stamps[2:] + 10.0], poses)


def test_ate_on_published_rgbdslam_fr1_xyz():
    folder = real_data("tum_groundtruth")
    report = evaluate_files(folder / "freiburg1_xyz-groundtruth.txt", folder / "freiburg1_xyz-rgbdslam.txt")
    assert report.splitlines()[0] == "ATE RMSE: 1.347 cm"  # the TUM tool's figure
    assert "matched pairs: 786" in report.splitlines()


def test_ate_on_published_orb_fr2_desk():
    folder = real_data("tum_groundtruth")
    report = evaluate_files(folder / "fr2_desk_groundtruth.txt", folder / "fr2_desk_ORB.txt")
    assert report.splitlines()[0] == "ATE RMSE: 0.814 cm"  # TUM tool / evo: about 0.81 cm


# --- RPE -----------------------------------------------------------------------------------


def straight_line(stamps: np.ndarray, speed: float, yaw_rate: float) -> np.ndarray:
    poses = np.tile(np.eye(4), (len(stamps), 1, 1))
    poses[:, 0, 3] = speed * stamps
    poses[:, :3, :3] = Rotation.from_rotvec(np.outer(yaw_rate * stamps, [0, 0, 1])).as_matrix()
    return poses


def test_rpe_of_scaled_motion_is_scale_error_times_speed():
    stamps = np.arange(301) / 30.0
    gt = straight_line(stamps, 0.5, 0.2)
    est = gt.copy()
    est[:, :3, 3] *= 1.04
    est = rigid([0.5, 0.1, -2], [1, 2, 3]) @ est  # RPE ignores the global frame
    result = rpe(stamps, gt, stamps, est, delta=1.0)
    assert result.n_pairs == 270  # i -> i + 30, pairs landing on the last pose dropped (TUM rule)
    np.testing.assert_allclose(result.trans_errors, 0.04 * 0.5, atol=1e-12)
    assert result.rot_rmse_deg < 1e-5
    frames = rpe(stamps, gt, stamps, est, delta=3, delta_unit="frames")
    assert frames.n_pairs == 297
    assert frames.trans_rmse == pytest.approx(0.04 * 0.5 * 0.1, abs=1e-12)


def test_rpe_rotation_drift_in_degrees_per_second():
    stamps = np.arange(0, 10.001, 0.05)
    gt = straight_line(stamps, 0.0, 0.1)
    est = straight_line(stamps, 0.0, 0.1 + np.radians(2.0))
    result = rpe(stamps, gt, stamps + 0.003, est, delta=0.5)
    np.testing.assert_allclose(result.rot_errors_deg, 1.0, atol=1e-6)
    assert result.trans_rmse < 1e-12 and result.rot_rmse_deg == pytest.approx(1.0, abs=1e-6)


def test_rpe_composes_relative_motions_like_the_tum_tool():
    # One pair: ground truth turns 90 deg while moving 1 m along x, the estimate only moves.
    # The tool's error (E_0^-1 E_1)(G_0^-1 G_1)^-1 has translation |(1, 1, 0)| = sqrt(2).
    gt = np.stack([np.eye(4), rigid([0, 0, np.pi / 2], [1, 0, 0]), np.eye(4)])
    est = np.stack([np.eye(4), rigid([0, 0, 0], [1, 0, 0]), np.eye(4)])
    result = rpe([0.0, 1.0, 2.0], gt, [0.0, 1.0, 2.0], est, delta=1.0)
    assert result.n_pairs == 1
    assert result.trans_rmse == pytest.approx(np.sqrt(2), abs=1e-12)
    assert result.rot_rmse_deg == pytest.approx(90.0, abs=1e-9)


def test_rpe_errors():
    stamps = np.arange(10) * 0.1
    poses = straight_line(stamps, 1.0, 0.0)
    with pytest.raises(UserError, match="no pose pairs 5.0 s apart"):
        rpe(stamps, poses, stamps, poses, delta=5.0)
    with pytest.raises(UserError, match="delta unit"):
        rpe(stamps, poses, stamps, poses, delta_unit="m")


def test_evaluate_files_report_format(tmp_path):
    stamps = np.arange(0, 10, 0.01)
    gt = helix_poses(stamps)
    est = gt[::3].copy()
    est[:, :3, 3] += np.random.default_rng(2).normal(0, 0.4, (len(est), 3))
    write_tum_trajectory(tmp_path / "gt.txt", stamps, gt)
    write_tum_trajectory(tmp_path / "est.txt", stamps[::3], est)
    lines = evaluate_files(tmp_path / "gt.txt", tmp_path / "est.txt", rpe_delta=2, rpe_unit="frames").splitlines()
    assert re.fullmatch(r"ATE RMSE: \d+\.\d{3} cm", lines[0])
    assert lines[1] == f"matched pairs: {len(est)}"
    assert re.fullmatch(r"RPE trans: \d+\.\d{3} cm per 2 frames", lines[6])
    assert re.fullmatch(r"RPE rot: \d+\.\d{3} deg per 2 frames", lines[7])
    assert lines[-1] == "FAILED: ATE RMSE above 30 cm"
    per_second = evaluate_files(tmp_path / "gt.txt", tmp_path / "est.txt").splitlines()
    assert per_second[6].endswith(" cm/s") and per_second[7].endswith(" deg/s")


# --- mesh metrics --------------------------------------------------------------------------


def plane(size: float, cells: int = 20, keep=lambda centers: np.ones(len(centers), bool)) -> trimesh.Trimesh:
    """A flat square in z = 0 over [0, size]^2 made of grid triangles; ``keep`` filters faces."""
    ticks = np.linspace(0, size, cells + 1)
    xx, yy = np.meshgrid(ticks, ticks)
    vertices = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], axis=1)
    ids = np.arange(xx.size).reshape(cells + 1, cells + 1)
    a, b, c, d = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel(), ids[1:, :-1].ravel(), ids[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    faces = faces[keep(vertices[faces].mean(axis=1))]
    return trimesh.Trimesh(vertices, faces, process=False)


def test_sample_surface_is_on_the_surface_and_reproducible():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=2.0)
    points = sample_surface(sphere, 5000, seed=3)
    assert points.shape == (5000, 3)
    assert np.abs(np.linalg.norm(points, axis=1) - 2.0).max() < 0.02  # on the facets
    np.testing.assert_array_equal(points, sample_surface(sphere, 5000, seed=3))
    assert not np.array_equal(points, sample_surface(sphere, 5000, seed=4))


def test_identical_meshes_score_perfectly():
    mesh = trimesh.creation.icosphere(subdivisions=3)
    metrics = mesh_metrics(mesh, mesh.copy(), n_points=20_000)
    assert (metrics.accuracy, metrics.completion, metrics.completion_ratio) == (0.0, 0.0, 1.0)
    assert metrics.n_reconstruction == metrics.n_truth == 20_000


def test_plane_offset_by_3cm_gives_3cm():
    truth = plane(1.0)
    shifted = truth.copy()
    shifted.apply_translation([0, 0, 0.03])
    metrics = mesh_metrics(shifted, truth, n_points=50_000)
    assert metrics.accuracy == pytest.approx(0.03, abs=5e-4)
    assert metrics.completion == pytest.approx(0.03, abs=5e-4)
    assert metrics.completion_ratio == 1.0
    assert mesh_metrics(shifted, truth, n_points=50_000, threshold=0.02).completion_ratio == 0.0


def test_concentric_sphere_3cm_larger():
    truth = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    larger = trimesh.creation.icosphere(subdivisions=5, radius=1.03)
    metrics = mesh_metrics(larger, truth, n_points=50_000)
    assert metrics.accuracy == pytest.approx(0.03, abs=2e-3)
    assert metrics.completion == pytest.approx(0.03, abs=2e-3)


def test_half_missing_reconstruction_halves_completion_ratio():
    truth = plane(10.0)
    half = plane(10.0, keep=lambda centers: centers[:, 0] < 5.0)
    metrics = mesh_metrics(half, truth, n_points=50_000)
    # Truth points within 5 cm of the cut still count: 0.5 + 0.05 / 10.
    assert metrics.completion_ratio == pytest.approx(0.505, abs=0.01)
    # Every reconstructed point lies on the truth, so accuracy is only the sampling gap: the
    # mean nearest-neighbour distance of a uniform sample of density rho is 1 / (2 sqrt(rho)).
    assert metrics.accuracy == pytest.approx(0.5 / np.sqrt(50_000 / 100.0), rel=0.05)
    assert metrics.completion == pytest.approx(0.5 * 2.5, rel=0.05)  # missing half is 2.5 m away on average


CAMERA = PinholeCamera(500.0, 500.0, 319.5, 239.5, 640, 480)


def test_visible_mask_in_front_behind_and_outside():
    points = np.array([[0, 0, 2.0], [0, 0, -2.0], [10, 0, 2.0], [0.5, 0.3, 1.03], [0, 0, 0.5]])
    np.testing.assert_array_equal(visible_mask(points, np.eye(4)[None], CAMERA), [1, 0, 0, 1, 1])
    np.testing.assert_array_equal(visible_mask(points, np.eye(4)[None], CAMERA, max_depth=1.5), [0, 0, 0, 1, 1])
    wall = np.full((480, 640), 1.0)
    # Only points at most 5 cm behind the observed wall at 1 m count (and those in front).
    np.testing.assert_array_equal(visible_mask(points, np.eye(4)[None], CAMERA, [wall]), [0, 0, 0, 1, 1])
    holes = wall.copy()
    holes[239:241, 319:321] = 0  # invalid depth where the on-axis point projects
    np.testing.assert_array_equal(visible_mask(points, np.eye(4)[None], CAMERA, [holes]), [0, 0, 0, 1, 0])
    turned = rigid([0, np.pi, 0], [0, 0, 0])  # a second camera looking down -z
    np.testing.assert_array_equal(visible_mask(points, np.stack([np.eye(4), turned]), CAMERA), [1, 1, 0, 1, 1])


def test_visible_mask_rejects_wrong_depth_size():
    with pytest.raises(UserError, match="depth map 0 is 320x240, camera is 640x480"):
        visible_mask(np.zeros((1, 3)), np.eye(4)[None], CAMERA, [np.ones((240, 320))])


def test_visible_mask_is_fast_for_200k_points():
    rng = np.random.default_rng(0)
    points = rng.uniform(-3, 3, (200_000, 3))
    poses = np.tile(np.eye(4), (100, 1, 1))
    poses[:, :3, :3] = Rotation.random(100, random_state=1).as_matrix()
    depths = [np.full((480, 640), 1.0)] * 100
    start = time.perf_counter()
    seen = visible_mask(points, poses, CAMERA, depths)
    # A guard against a per-point evaluation (its frame transforms alone take ~50 s here), not a
    # timing figure: the vectorised mask takes 1-2 s, 7.7 s once with four jobs on the two cores.
    assert time.perf_counter() - start < 20.0
    # Cross-check a sample against a per-point, per-frame evaluation.
    for i in rng.choice(len(points), 300, replace=False):
        local = [(pose[:3, :3].T @ (points[i] - pose[:3, 3])) for pose in poses]
        expected = any(
            p[2] > 0 and 0 <= round(500 * p[0] / p[2] + 319.5) < 640 and 0 <= round(500 * p[1] / p[2] + 239.5) < 480
            and p[2] <= 1.05
            for p in local
        )
        assert seen[i] == expected


def test_visibility_culling_excludes_unobserved_truth():
    truth = plane(2.0)
    half = plane(2.0, keep=lambda centers: centers[:, 0] < 1.0)
    # A camera 1 m above (0.5, 1), looking down, sees only x < ~1 (narrow field of view).
    pose = rigid([np.pi, 0, 0], [0.5, 1.0, 1.0])
    camera = PinholeCamera(1000.0, 1000.0, 249.5, 249.5, 500, 1000)
    seen = lambda points: visible_mask(points, pose[None], camera)
    culled = mesh_metrics(half, truth, n_points=40_000, visibility=seen)
    unculled = mesh_metrics(half, truth, n_points=40_000)
    assert culled.completion_ratio > 0.99 and unculled.completion_ratio < 0.6
    assert culled.n_truth < 0.55 * 40_000


def test_depth_l1_ignores_invalid_pixels():
    measured = np.array([[1.0, 2.0], [0.0, np.nan]])
    rendered = np.array([[1.1, 1.7], [5.0, 5.0]])
    assert depth_l1(rendered, measured) == pytest.approx(0.2)
    with pytest.raises(UserError, match="no valid pixels"):
        depth_l1(rendered, np.zeros((2, 2)))


# --- plots ---------------------------------------------------------------------------------


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_plot_trajectories_with_and_without_ground_truth(tmp_path):
    stamps = np.arange(0, 10, 0.05)
    gt = helix_poses(stamps)[:, :3, 3]
    est = gt + 0.02
    with_gt = tmp_path / "plots" / "traj.png"
    plot_trajectories(with_gt, est, gt, "fr1/xyz")
    assert png_size(with_gt) == (1100, 500)
    assert with_gt.stat().st_size > 20_000
    alone = tmp_path / "alone.png"
    plot_trajectories(alone, est, None, "")
    assert png_size(alone) == (1100, 500) and alone.stat().st_size > 20_000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["alone.png", "plots"]


def test_plot_view_axes_follow_extent():
    xyz = np.array([[0, 0, 0], [2.0, 0.5, 5.0]])  # z widest, then x, then y
    assert _view_axes(xyz) == ((2, 0), (2, 1))
