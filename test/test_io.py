"""Tests for atomic writes, TUM trajectory files and PLY meshes/clouds."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import trimesh
from realdata import real_data
from scipy.spatial.transform import Rotation

from hero_slam_core.errors import UserError
from hero_slam_core.io import (
    TumTrajectoryJournal,
    atomic_write,
    read_mesh,
    read_tum_trajectory,
    write_cloud_ply,
    write_json_atomic,
    write_mesh_ply,
    write_text_atomic,
    write_tum_trajectory,
)


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.uniform(-5, 5, (n, 3))
    return poses


# --- atomic writes -----------------------------------------------------------------------


def test_atomic_write_replaces_file_and_leaves_no_temporaries(tmp_path):
    target = tmp_path / "sub" / "out.txt"
    write_text_atomic(target, "first\n")
    write_text_atomic(target, "second\n")
    assert target.read_text() == "second\n"
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.txt"]
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask  # normal permissions, not a private temp's


def test_atomic_write_keeps_old_file_on_failure(tmp_path):
    target = tmp_path / "out.json"
    write_text_atomic(target, "old")
    with pytest.raises(RuntimeError):
        with atomic_write(target) as tmp:
            assert tmp.parent == target.parent and tmp.suffix == ".json"
            tmp.write_text("half-written")
            raise RuntimeError("crash while writing")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_write_json_atomic_accepts_numpy_values(tmp_path):
    target = tmp_path / "report.json"
    write_json_atomic(target, {"rmse": np.float32(0.5), "n": np.int64(3), "xyz": np.arange(3.0), "p": tmp_path})
    assert json.loads(target.read_text()) == {"rmse": 0.5, "n": 3, "xyz": [0.0, 1.0, 2.0], "p": str(tmp_path)}
    with pytest.raises(TypeError, match="object"):
        write_json_atomic(target, {"bad": object()})
    assert json.loads(target.read_text())["n"] == 3  # a failed write leaves the old report


# --- TUM trajectories --------------------------------------------------------------------


def test_tum_round_trip_preserves_poses(tmp_path):
    poses = random_poses(50)
    stamps = 1305031102.175304 + np.arange(50) / 30.0
    path = tmp_path / "traj.txt"
    write_tum_trajectory(path, stamps, poses)
    read_stamps, read_poses = read_tum_trajectory(path)
    np.testing.assert_allclose(read_stamps, stamps, atol=5e-7 + 1e-9, rtol=0)  # 6 decimals
    np.testing.assert_allclose(read_poses, poses, atol=2e-8)
    rows = [line.split() for line in path.read_text().splitlines() if not line.startswith("#")]
    assert all(len(row) == 8 and len(row[0].split(".")[1]) == 6 for row in rows)
    quats = np.array([[float(v) for v in row[4:]] for row in rows])
    assert (quats[:, 3] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0, atol=1e-8)


def test_tum_writer_projects_noisy_rotation_and_flips_qw(tmp_path):
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat([0.0, 0.0, np.sin(1.5), -np.cos(1.5)]).as_matrix() * 1.001  # not orthonormal
    path = tmp_path / "one.txt"
    write_tum_trajectory(path, [1.0], pose[None])
    qx, qy, qz, qw = (float(v) for v in path.read_text().splitlines()[1].split()[4:])
    assert qw >= 0
    np.testing.assert_allclose([qx, qy, qz, qw], [0, 0, -np.sin(1.5), np.cos(1.5)], atol=1e-6)


def test_tum_reader_tolerates_comments_blank_lines_commas_and_tabs(tmp_path):
    path = tmp_path / "gt.txt"
    path.write_text(
        "# ground truth\n\n"
        "1.0 1 2 3 0 0 0 1\n"
        "  # indented comment\n"
        "2.0,4,5,6,0,0,0.7071068,0.7071068\n"
        "3.0\t7\t8\t9\t0\t0\t0\t2\n"
    )
    stamps, poses = read_tum_trajectory(path)
    np.testing.assert_array_equal(stamps, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(poses[:, :3, 3], [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    np.testing.assert_allclose(poses[1, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-7)
    np.testing.assert_allclose(poses[2, :3, :3], np.eye(3))  # un-normalised quaternion


@pytest.mark.parametrize(
    "row, message",
    [
        ("2.0 1 2 3 0 0 1", "expected 8 values"),
        ("2.0 1 2 x 0 0 0 1", "not a number"),
        ("2.0 1 nan 3 0 0 0 1", "non-finite"),
        ("2.0 1 2 3 0 0 0 0", "quaternion is zero"),
    ],
)
def test_tum_reader_names_file_and_line_of_bad_rows(tmp_path, row, message):
    path = tmp_path / "bad.txt"
    path.write_text("# header\n1.0 0 0 0 0 0 0 1\n" + row + "\n")
    with pytest.raises(UserError, match=message) as info:
        read_tum_trajectory(path)
    assert f"{path}:3" in str(info.value)


def test_tum_reader_errors_for_missing_and_empty_files(tmp_path):
    with pytest.raises(UserError, match="cannot read trajectory file .*missing.txt"):
        read_tum_trajectory(tmp_path / "missing.txt")
    (tmp_path / "empty.txt").write_text("# nothing\n")
    with pytest.raises(UserError, match="holds no poses"):
        read_tum_trajectory(tmp_path / "empty.txt")


def test_tum_writer_rejects_non_finite_poses(tmp_path):
    poses = random_poses(2)
    poses[1, 0, 3] = np.inf
    with pytest.raises(UserError, match="non-finite"):
        write_tum_trajectory(tmp_path / "t.txt", [0.0, 1.0], poses)
    assert not (tmp_path / "t.txt").exists()


def test_journal_appends_the_same_text_the_atomic_writer_writes_whole(tmp_path):
    poses, stamps = random_poses(30), 1305031102.175304 + np.arange(30) / 30.0
    path = tmp_path / "traj.txt"
    path.write_text("a previous run\n")
    journal = TumTrajectoryJournal(path)
    journal.append(np.zeros(0), np.zeros((0, 4, 4)))  # nothing yet: the old file stays
    assert path.read_text() == "a previous run\n"
    for part in (slice(0, 1), slice(1, 20), slice(20, 30)):
        journal.append(stamps[part], poses[part])
        assert journal.rows == part.stop
        read_stamps, _ = read_tum_trajectory(path)  # readable after every append, not only at the end
        assert len(read_stamps) == part.stop
    write_tum_trajectory(tmp_path / "whole.txt", stamps, poses)
    assert path.read_text() == (tmp_path / "whole.txt").read_text()
    bad = random_poses(1)
    bad[0, 1, 3] = np.nan
    with pytest.raises(UserError, match="non-finite"):
        journal.append([99.0], bad)
    assert journal.rows == 30 and path.read_text() == (tmp_path / "whole.txt").read_text()
    journal.discard()
    assert not path.exists() and journal.rows == 0
    journal.append(stamps[:2], poses[:2])  # starts anew
    assert len(read_tum_trajectory(path)[0]) == 2
    journal.close()


def test_reads_real_tum_ground_truth():
    stamps, poses = read_tum_trajectory(real_data("tum_groundtruth/freiburg1_xyz-groundtruth.txt"))
    assert len(stamps) == 3000 and poses.shape == (3000, 4, 4)
    assert stamps[0] == pytest.approx(1305031098.6659)
    np.testing.assert_allclose(poses[0, :3, 3], [1.3563, 0.6305, 1.6380])
    rotations = poses[:, :3, :3]
    np.testing.assert_allclose(rotations @ np.swapaxes(rotations, 1, 2), np.broadcast_to(np.eye(3), rotations.shape), atol=1e-12)
    assert np.all(np.diff(stamps) > 0)


# --- PLY --------------------------------------------------------------------------------


def test_mesh_ply_round_trip_with_float_colors(tmp_path):
    box = trimesh.creation.box(extents=(1, 2, 3))
    colors = np.linspace(0, 1, len(box.vertices) * 3).reshape(-1, 3)
    path = tmp_path / "mesh.ply"
    write_mesh_ply(path, box.vertices, box.faces, colors)
    assert path.read_bytes()[:60].count(b"binary_little_endian") == 1
    mesh = read_mesh(path)
    np.testing.assert_allclose(mesh.vertices, box.vertices)
    np.testing.assert_array_equal(mesh.faces, box.faces)
    np.testing.assert_array_equal(mesh.visual.vertex_colors[:, :3], np.round(colors * 255).astype(np.uint8))


def test_cloud_ply_round_trip_with_uint8_colors(tmp_path):
    rng = np.random.default_rng(1)
    points = rng.normal(size=(100, 3))
    colors = rng.integers(0, 256, (100, 3), dtype=np.uint8)
    path = tmp_path / "cloud.ply"
    write_cloud_ply(path, points, colors)
    cloud = trimesh.load(path)
    assert isinstance(cloud, trimesh.PointCloud)
    np.testing.assert_allclose(cloud.vertices, points)
    np.testing.assert_array_equal(cloud.colors[:, :3], colors)


def test_ply_writers_validate_shapes(tmp_path):
    with pytest.raises(ValueError, match="colours"):
        write_cloud_ply(tmp_path / "c.ply", np.zeros((4, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="face indices"):
        write_mesh_ply(tmp_path / "m.ply", np.zeros((3, 3)), [[0, 1, 3]])
    assert list(tmp_path.iterdir()) == []


def test_read_mesh_errors(tmp_path):
    with pytest.raises(UserError, match="mesh file not found: .*none.ply"):
        read_mesh(tmp_path / "none.ply")
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"ply\nformat nonsense\n\x00\x01")
    with pytest.raises(UserError, match="garbage.ply"):
        read_mesh(garbage)
    cloud = tmp_path / "cloud.ply"
    write_cloud_ply(cloud, np.zeros((5, 3)))
    with pytest.raises(UserError, match="no triangle mesh"):
        read_mesh(cloud)


def test_reads_real_replica_mesh():
    mesh = read_mesh(real_data("replica_office0/office0_mesh.ply"))
    assert len(mesh.vertices) > 20_000 and len(mesh.faces) > 20_000
    assert mesh.area > 1.0
