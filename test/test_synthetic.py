"""Synthetic RGB-D generator: geometry, sensor model, poses, mesh, determinism, atomic writing."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree

from hero_slam_core.datasets import synthetic
from hero_slam_core.datasets.synthetic import (
    SyntheticSequence,
    camera_trajectory,
    ensure_sequence,
    generate_sequence,
)
from hero_slam_core.datasets.synthetic_scene import make_scene, render_view
from hero_slam_core.errors import DatasetError
from hero_slam_core.geometry import PinholeCamera

FRAMES, WIDTH, HEIGHT = 8, 160, 120


def kinect_sigma(z: np.ndarray) -> np.ndarray:
    """The noise model the generator promises, written out independently of it."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    return generate_sequence(tmp_path_factory.mktemp("syn") / "clean", FRAMES, WIDTH, HEIGHT, seed=0, noise=False)


@pytest.fixture(scope="module")
def noisy(tmp_path_factory) -> Path:
    return generate_sequence(tmp_path_factory.mktemp("syn") / "noisy", FRAMES, WIDTH, HEIGHT, seed=0, noise=True)


def backproject(camera: PinholeCamera, depth: np.ndarray, pose: np.ndarray):
    """World points of the valid pixels of a z-depth image, with their pixel coordinates."""
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    cam = np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], axis=1)
    return cam @ pose[:3, :3].T + pose[:3, 3], u, v


def test_reads_back_as_tum_with_intrinsics_and_frame_count(clean):
    seq = SyntheticSequence(clean)
    assert len(seq) == FRAMES
    cam = seq.camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height) == (131.25, 131.25, 79.5, 59.5, WIDTH, HEIGHT)
    np.testing.assert_allclose(np.diff(seq.timestamps), 1 / 30, atol=2e-6)
    np.testing.assert_allclose(seq.scene_bounds, [[-2.0, 2.0], [-1.75, 1.75], [0.0, 2.6]])
    assert seq.mesh_path == clean / "mesh_gt.ply" and seq.mesh_path.is_file()
    frame = seq[0]
    assert frame.color.shape == (HEIGHT, WIDTH, 3) and frame.depth.shape == (HEIGHT, WIDTH)
    assert frame.depth.dtype == np.float32 and frame.gt_pose.shape == (4, 4)
    raw = cv2.imread(str(next((clean / "depth").iterdir())), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    poses = seq.gt_poses
    rotations = poses[:, :3, :3]
    np.testing.assert_allclose(rotations @ rotations.transpose(0, 2, 1), np.tile(np.eye(3), (FRAMES, 1, 1)), atol=1e-8)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-8)
    meta = json.loads((clean / "synthetic.json").read_text())
    assert meta["frame_count"] == FRAMES and meta["seed"] == 0 and meta["noise"]["enabled"] is False
    subset = SyntheticSequence(clean, start=2, interval=3)
    np.testing.assert_allclose(subset.timestamps, seq.timestamps[[2, 5]])


def test_floor_depth_equals_hand_computed_distance():
    """Camera 1.5 m above the floor, pitched 25 degrees from straight down towards +y."""
    scene = make_scene(0)
    camera = PinholeCamera(131.25, 131.25, 79.5, 59.5, WIDTH, HEIGHT)
    s, c = math.sin(math.radians(25)), math.cos(math.radians(25))
    pose = np.eye(4)
    # Columns: optical x (right) = world x; y (down) and z (forward) tilted about world x.
    pose[:3, :3] = np.stack([[1.0, 0, 0], [0, -c, -s], [0, s, -c]], axis=1)
    eye = np.array([0.2, -1.0, 1.5])
    pose[:3, 3] = eye
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH]
    rays = np.stack([(u - 79.5) / 131.25, (v - 59.5) / 131.25, np.ones_like(u, dtype=float)], -1) @ pose[:3, :3].T
    t = eye[2] / -rays[..., 2]  # ray parameter = z-depth, since the camera-frame ray has unit z
    hit = eye + t[..., None] * rays
    # Floor points before y = 0.25 are in the furniture-free half, and so is the ray to them.
    floor = (hit[..., 1] < 0.25) & (np.abs(hit[..., 0]) < 2) & (hit[..., 1] > -1.75)
    assert floor.mean() > 0.5
    view = render_view(scene, camera, pose)
    np.testing.assert_allclose(view.depth[floor], t[floor], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(view.surface_id[floor], 4)
    np.testing.assert_allclose(view.normal[floor], np.tile([0.0, 0.0, 1.0], (floor.sum(), 1)))


def test_written_depth_is_the_analytic_render_at_the_written_pose(clean):
    seq = SyntheticSequence(clean)
    scene = make_scene(0)
    for i in (0, FRAMES - 1):
        frame = seq[i]
        ideal = render_view(scene, seq.camera, frame.gt_pose).depth
        np.testing.assert_allclose(frame.depth, ideal, atol=0.5 / 5000 + 1e-6)


def test_depth_noise_follows_kinect_model_and_drops_out_at_edges(clean, noisy):
    truth, measured = SyntheticSequence(clean), SyntheticSequence(noisy)
    residuals, depths, valid_fractions, edge_dropped = [], [], [], []
    for a, b in zip(truth, measured):
        both = (a.depth > 0) & (b.depth > 0)
        residuals.append((b.depth - a.depth)[both])
        depths.append(a.depth[both])
        valid_fractions.append((b.depth > 0).mean())
        jump = np.zeros_like(a.depth)
        jump[:, 1:] = np.abs(np.diff(a.depth, axis=1))
        edges = jump > 0.15 * a.depth
        edge_dropped.append((b.depth[edges] == 0).mean())
    residual, z = np.concatenate(residuals), np.concatenate(depths)
    assert all(0.85 <= f <= 0.99 for f in valid_fractions), valid_fractions
    assert min(edge_dropped) > 0.9
    stds = []
    cuts = np.quantile(z, [0.0, 1 / 3, 2 / 3, 1.0])
    for lo, hi in zip(cuts[:-1], cuts[1:]):  # near, middle and far thirds of the pixels
        band = (z >= lo) & (z <= hi)
        stds.append(residual[band].std())
        ratio = stds[-1] / np.sqrt(np.mean(kinect_sigma(z[band]) ** 2))
        assert 0.9 < ratio < 1.1, (lo, hi, ratio)
        assert abs(residual[band].mean()) < 0.1 * kinect_sigma(z[band]).mean()
    assert stds[2] > 1.5 * stds[0]  # the noise grows with depth


def test_poses_and_colours_agree_between_frames(clean):
    seq = SyntheticSequence(clean)
    f0, f3 = seq[0], seq[3]
    cam = seq.camera

    def reprojection(pose3: np.ndarray):
        points, u0, v0 = backproject(cam, f0.depth, f0.gt_pose)
        local = (points - pose3[:3, 3]) @ pose3[:3, :3]
        u = local[:, 0] / local[:, 2] * cam.fx + cam.cx
        v = local[:, 1] / local[:, 2] * cam.fy + cam.cy
        inside = (u >= 0) & (u < cam.width - 1) & (v >= 0) & (v < cam.height - 1)
        # Inverse depth is affine in the pixel coordinates on a plane, so bilinear
        # interpolation of it is exact on the (planar) surfaces.
        inverse = np.where(f3.depth > 0, 1.0 / np.maximum(f3.depth, 1e-6), 0.0).astype(np.float32)
        at = np.stack([v[inside], u[inside]])
        inv3 = map_coordinates(inverse, at, order=1)
        color3 = np.stack([map_coordinates(f3.color[..., k], at, order=1) for k in range(3)], axis=1)
        seen = inv3 > 0
        depth_residual = np.abs(1.0 / inv3[seen] - local[inside, 2][seen])
        colour_residual = np.abs(color3[seen] - f0.color[v0[inside], u0[inside]][seen])
        return np.median(depth_residual), np.median(colour_residual), inside.mean()

    depth_res, colour_res, overlap = reprojection(f3.gt_pose)
    assert overlap > 0.8
    assert depth_res < 0.002
    assert colour_res < 0.03  # solid Lambertian textures look the same from both views
    along_axis, sideways = f3.gt_pose.copy(), f3.gt_pose.copy()
    along_axis[:3, 3] += 0.01 * along_axis[:3, 2]
    sideways[:3, 3] += 0.02 * sideways[:3, 0]
    assert reprojection(along_axis)[0] > 0.005  # depth sees a 1 cm error along the optical axis
    assert reprojection(sideways)[1] > 1.5 * colour_res  # colour sees a 2 cm error across it


def test_depth_points_lie_on_ground_truth_mesh(clean, noisy):
    mesh = trimesh.load(SyntheticSequence(clean).mesh_path, process=False)
    triangles = mesh.triangles
    tree = cKDTree(triangles.mean(axis=1))
    rng = np.random.default_rng(0)

    def distances(points: np.ndarray, recheck_above: float = np.inf, k: int = 16) -> np.ndarray:
        """Point-to-mesh distance over the k triangles with the nearest centroids (an upper
        bound), made exact against every triangle where it exceeds ``recheck_above``."""
        _, candidates = tree.query(points, k=k)
        repeated = np.repeat(points, k, axis=0)
        closest = trimesh.triangles.closest_point(triangles[candidates.ravel()], repeated)
        dist = np.linalg.norm(closest - repeated, axis=1).reshape(-1, k).min(axis=1)
        for i in np.nonzero(dist > recheck_above)[0]:
            every = np.repeat(points[i : i + 1], len(triangles), axis=0)
            dist[i] = np.linalg.norm(trimesh.triangles.closest_point(triangles, every) - every, axis=1).min()
        return dist

    for root, limit in ((clean, 0.001), (noisy, 0.005)):
        seq = SyntheticSequence(root)
        for i in (0, FRAMES - 1):
            frame = seq[i]
            points, _, _ = backproject(seq.camera, frame.depth, frame.gt_pose)
            sample = points[rng.choice(len(points), 2000, replace=False)]
            assert np.median(distances(sample)) < limit
    # Every surface the camera sees is in the mesh: no noise-free point is off it.
    frame = SyntheticSequence(clean)[0]
    points, _, _ = backproject(frame.camera, frame.depth, frame.gt_pose)
    assert np.max(distances(points[::3], recheck_above=0.001)) < 0.001


def test_same_seed_reproduces_files_and_other_seed_changes_layout(tmp_path):
    def files(root: Path) -> dict[str, bytes]:
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    first = files(generate_sequence(tmp_path / "a", 3, 64, 48, seed=5))
    second = files(generate_sequence(tmp_path / "b", 3, 64, 48, seed=5))
    assert first.keys() == second.keys() and len(first) == 3 * 2 + 5
    assert all(first[k] == second[k] for k in first)
    other = files(generate_sequence(tmp_path / "c", 3, 64, 48, seed=6))
    layout = [json.loads(f["synthetic.json"])["objects"] for f in (first, other)]
    assert layout[0] != layout[1]
    assert first["rgb/0.000000.png"] != other["rgb/0.000000.png"]
    assert first["mesh_gt.ply"] != other["mesh_gt.ply"]


def test_existing_folder_is_refused_and_a_failed_run_leaves_nothing(tmp_path, monkeypatch):
    target = tmp_path / "seq"
    target.mkdir()
    (target / "keep.txt").write_text("user data")
    with pytest.raises(DatasetError, match="seq"):
        generate_sequence(target, 2, 32, 24)
    assert (target / "keep.txt").read_text() == "user data"

    def broken(_scene):
        raise RuntimeError("disk full")

    monkeypatch.setattr(synthetic, "scene_mesh", broken)
    with pytest.raises(RuntimeError):
        generate_sequence(target, 2, 32, 24, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq"]  # no temp folder left behind
    assert (target / "keep.txt").is_file()  # the old folder survives a failed overwrite
    monkeypatch.undo()

    generate_sequence(target, 2, 32, 24, overwrite=True)
    assert not (target / "keep.txt").exists() and len(SyntheticSequence(target)) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq"]
    empty = tmp_path / "empty"
    empty.mkdir()
    assert len(SyntheticSequence(generate_sequence(empty, 2, 32, 24))) == 2  # an empty folder is fine


def test_ensure_sequence_reuses_matching_and_regenerates_stale(tmp_path):
    target = tmp_path / "demo"
    ensure_sequence(target, n_frames=2, width=32, height=24, seed=1)
    meta = target / "synthetic.json"
    stamp, inode = meta.stat().st_mtime_ns, meta.stat().st_ino
    assert ensure_sequence(target, n_frames=2, width=32, height=24, seed=1) == target
    assert meta.stat().st_mtime_ns == stamp and meta.stat().st_ino == inode  # reused, not rewritten
    ensure_sequence(target, n_frames=3, width=32, height=24, seed=1)
    assert meta.stat().st_ino != inode and len(SyntheticSequence(target)) == 3
    with pytest.raises(TypeError):
        ensure_sequence(target, n_frame=3)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("x")
    with pytest.raises(DatasetError, match="foreign"):
        ensure_sequence(foreign, n_frames=2, width=32, height=24)


def test_missing_or_invalid_metadata_is_a_dataset_error(tmp_path):
    root = generate_sequence(tmp_path / "seq", 2, 32, 24)
    meta = root / "synthetic.json"
    good = json.loads(meta.read_text())
    meta.write_text("{ not json")
    with pytest.raises(DatasetError, match="synthetic.json"):
        SyntheticSequence(root)
    meta.write_text(json.dumps({k: v for k, v in good.items() if k != "fx"}))
    with pytest.raises(DatasetError, match="synthetic.json.*fx"):
        SyntheticSequence(root)
    meta.write_text(json.dumps({**good, "width": -3}))
    with pytest.raises(DatasetError, match="width"):
        SyntheticSequence(root)
    meta.unlink()
    with pytest.raises(DatasetError, match="synthetic.json"):
        SyntheticSequence(root)


def test_trajectory_is_smooth_hand_held_and_keeps_clear_of_surfaces():
    stamps = np.arange(900) / 30.0
    for seed in range(4):
        scene = make_scene(seed)
        poses = camera_trajectory(scene, stamps, seed)
        eye = poses[:, :3, 3]
        step = np.linalg.norm(np.diff(eye, axis=0), axis=1)
        relative = np.einsum("nji,njk->nik", poses[:-1, :3, :3], poses[1:, :3, :3])
        angle = np.degrees(np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1) / 2, -1, 1)))
        assert 0.010 < np.median(step) < 0.015 and step.max() < 0.02
        assert 0.4 < np.median(angle) < 1.0 and angle.max() < 2.5
        # Clearance computed here from the layout itself: walls, boxes (outside distance), sphere.
        gap = np.minimum(eye - scene.room_lo, scene.room_hi - eye).min(axis=1)
        for box in scene.boxes:
            gap = np.minimum(gap, np.linalg.norm(np.maximum(np.maximum(box.lo - eye, eye - box.hi), 0), axis=1))
        gap = np.minimum(gap, np.linalg.norm(eye - scene.sphere.center, axis=1) - scene.sphere.radius)
        assert gap.min() >= 0.6
        # The camera looks at the furniture: its centre is in front, within the field of view.
        to_center = (scene.furniture_center - eye)[:, None, :] @ poses[:, :3, :3]
        to_center = to_center[:, 0]
        assert np.all(to_center[:, 2] > 0)
        assert np.all(np.abs(to_center[:, 0] / to_center[:, 2]) < 0.5)


def test_textures_have_gradients_everywhere():
    scene = make_scene(0)
    camera = PinholeCamera(262.5, 262.5, 159.5, 119.5, 320, 240)
    poses = camera_trajectory(scene, np.array([0.0, 2.0, 4.0]), 0)
    for pose in poses:
        view = render_view(scene, camera, pose)
        gray = view.color.mean(axis=2)
        tiles = gray.reshape(15, 16, 20, 16).transpose(0, 2, 1, 3).reshape(300, -1)
        assert np.mean(tiles.std(axis=1) > 0.03) > 0.95  # texture contrast in 16 px (~10 cm) tiles
        assert len(np.unique(view.surface_id)) >= 5
