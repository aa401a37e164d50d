"""End to end: `hero-slam demo` generates a synthetic room, runs the CPU profile and writes outputs
whose trajectory and mesh match the generator's ground truth."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hero_slam_core.datasets import open_dataset
from hero_slam_core.evaluation import ate, mesh_metrics, visible_mask
from hero_slam_core.io import read_mesh, read_tum_trajectory

REPO = Path(__file__).resolve().parents[1]
FRAMES = 40


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    result = subprocess.run(
        [sys.executable, "-m", "hero_slam_core.cli", "demo", "--out", str(out), "--frames", str(FRAMES), "--quiet"],
        capture_output=True, text=True, cwd=REPO, timeout=900,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return out, result.stdout


@pytest.mark.slow
def test_demo_trajectory_is_accurate(demo_run):
    out, stdout = demo_run
    assert "ATE RMSE: " in stdout
    metrics = json.loads((out / "result" / "metrics.json").read_text())
    assert metrics["frames"] == FRAMES and metrics["states"]["init"] == 1
    assert metrics["states"]["lost"] == 0
    assert metrics["ate_rmse_cm"] < 3.0, metrics["ate_rmse_cm"]
    # The written file agrees with the reported figure and has one line per frame, own stamps.
    seq = open_dataset("synthetic", out / "sequence")
    stamps, poses = read_tum_trajectory(out / "result" / "trajectory.txt")
    assert np.allclose(stamps, seq.timestamps, atol=1e-6)
    gt = seq.gt_trajectory
    assert abs(100 * ate(gt[0], gt[1], stamps, poses).rmse - metrics["ate_rmse_cm"]) < 0.01
    assert (out / "result" / "trajectory.png").stat().st_size > 10_000


@pytest.mark.slow
def test_demo_mesh_matches_ground_truth(demo_run):
    out, _ = demo_run
    seq = open_dataset("synthetic", out / "sequence")
    frames = [seq[i] for i in range(0, len(seq), 5)]
    poses = np.stack([f.gt_pose for f in frames])
    depths = [f.depth for f in frames]

    def observed(points):
        return visible_mask(points, poses, seq.camera, depths, tolerance=0.05)

    mesh = read_mesh(out / "result" / "mesh.ply")
    assert mesh.visual.vertex_colors.shape[0] == len(mesh.vertices)
    metrics = mesh_metrics(mesh, read_mesh(seq.mesh_path), n_points=100_000, visibility=observed)
    assert metrics.accuracy < 0.05 and metrics.completion < 0.05, metrics
    assert metrics.completion_ratio > 0.8, metrics
    cloud = read_mesh_points(out / "result" / "cloud.ply")
    assert len(cloud) > 1000


def read_mesh_points(path):
    import trimesh

    return np.asarray(trimesh.load(path, process=False).vertices)
