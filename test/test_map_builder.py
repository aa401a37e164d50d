"""MapBuilder: the mapping half of Slam fed with keyframes at known poses (tiny synthetic room)."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from hero_slam_core.config import config_path, load_config
from hero_slam_core.datasets.synthetic import SyntheticSequence, generate_sequence
from hero_slam_core.evaluation.mesh_metrics import visible_mask
from hero_slam_core.mapping.export import (
    MeshSource,
    band_reach,
    extract_mesh,
    grid_shape,
    observed_points,
    surface_band,
)
from hero_slam_core.mapping.map_builder import MapBuilder

KEYFRAMES = (0, 5, 10)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    root = generate_sequence(tmp_path_factory.mktemp("builder") / "room", n_frames=11, width=80, height=60, seed=0)
    return SyntheticSequence(root)


@pytest.fixture(scope="module")
def surface(room):
    """Dense samples of the ground-truth mesh, for point-to-surface distances."""
    points, _ = trimesh.sample.sample_surface(trimesh.load(room.mesh_path, process=False), 300_000, seed=0)
    return cKDTree(points)


def quick_config(**mapping):
    cfg = load_config([config_path("synthetic"), config_path("cpu")], {"device": "cpu"})
    cfg.mapping.first_frame_iterations = 20
    cfg.mapping.iterations = 3
    cfg.mapping.n_rays = 512
    cfg.keyframes.pixel_fraction = 0.2
    for key, value in mapping.items():
        setattr(cfg.mapping, key, value)
    return cfg


@pytest.fixture(scope="module")
def built(room):
    """Three keyframes at their ground-truth poses, bundle adjustment (poses too: the CPU profile
    leaves them alone) after each."""
    builder = MapBuilder(quick_config(optimise_poses=True), room.camera, bounds=room.scene_bounds)
    received = {}
    for i in KEYFRAMES:
        frame = room[i]
        builder.add_keyframe(frame, frame.gt_pose)
        received[i] = frame.gt_pose
    return builder, received


def test_keyframe_poses_stay_near_ground_truth_after_bundle_adjustment(built, room):
    builder, _ = built
    poses = builder.keyframe_poses()
    assert sorted(poses) == list(KEYFRAMES) and len(builder) == 3
    for i, pose in poses.items():
        assert np.linalg.norm(pose[:3, 3] - room[i].gt_pose[:3, 3]) < 0.02, i
        rotation = pose[:3, :3].T @ room[i].gt_pose[:3, :3]
        assert np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1, 1))) < 1.0, i
    np.testing.assert_allclose(poses[0], room[0].gt_pose, atol=1e-6)  # the gauge never moves
    stamps, trajectory = builder.keyframe_trajectory()
    np.testing.assert_allclose(stamps, [room[i].timestamp for i in KEYFRAMES])
    np.testing.assert_allclose(trajectory, np.stack([poses[i] for i in KEYFRAMES]))
    assert builder.newest_stamp() == pytest.approx(room[10].timestamp)


def test_mesh_extraction_holds_the_map_lock_only_for_the_copy(built):
    """Marching cubes runs on a copy of the field: another thread (tracking or bundle
    adjustment in the slam process) gets the lock within a small part of the extraction time."""
    builder, _ = built
    waits, done = [], threading.Event()

    def contend():
        while not done.is_set():
            start = time.perf_counter()
            with builder.lock:
                waits.append(time.perf_counter() - start)
            time.sleep(0.002)

    contender = threading.Thread(target=contend)
    start = time.perf_counter()
    contender.start()
    mesh = builder.mesh(voxel=0.03)
    extraction = time.perf_counter() - start
    done.set()
    contender.join()
    assert len(mesh.faces) > 1000
    assert len(waits) > 10 and max(waits) < 0.25 * extraction, (max(waits), extraction)


def test_mesh_and_cloud_lie_on_the_generators_surfaces(built, surface):
    builder, _ = built
    mesh = builder.mesh(voxel=0.08)
    assert len(mesh.faces) > 100 and mesh.visual.vertex_colors.shape == (len(mesh.vertices), 4)
    distance, _ = surface.query(mesh.vertices)
    assert np.median(distance) < 0.04 and np.percentile(distance, 90) < 0.08, np.percentile(distance, [50, 90])
    points, colors = builder.cloud()
    assert len(points) > 1000 and colors.shape == points.shape
    distance, _ = surface.query(points)
    assert np.percentile(distance, 90) < 0.03  # measured depth at refined poses: sensor noise only


def test_the_mesh_queries_the_field_near_measured_depth_only(built, surface):
    """Marching cubes in the band within the truncation distance of the keyframes' depth points
    gives the faces the dense grid gives after culling (every cube queried, then culled), except
    zero crossings beyond the band around every depth point, and it queries part of the room only."""
    builder, _ = built
    with builder.lock:
        source = MeshSource.capture(builder.field, builder.bounds, builder.keyframes)
    voxel, tolerance, distance = 0.03, 0.1, 0.05
    band = extract_mesh(source, voxel, builder.device, cull_tolerance=tolerance, band_distance=distance)
    dense = extract_mesh(replace(source, cull_poses=None), voxel, builder.device)  # no band, no culling
    seen = visible_mask(dense.vertices, source.cull_poses, source.cull_camera, source.cull_depths, tolerance)
    kept = dense.vertices[np.unique(dense.faces[seen[dense.faces].all(axis=1)])]
    assert len(band.faces) > 1000
    assert cKDTree(kept).query(band.vertices)[0].max() < 1e-6  # nothing new, nothing moved
    reach = band_reach(voxel, distance)
    assert reach == 2 and band_reach(voxel, 0.06) == 2 and band_reach(voxel, 0.01) == 1
    points = np.concatenate(observed_points(source, voxel))
    missing = kept[cKDTree(band.vertices).query(kept)[0] > 1e-6]
    assert len(missing)  # the dense grid has zero crossings that no measurement supports
    # What the band leaves out lies beyond it (less the one cube a face spans), on some axis.
    assert cKDTree(points).query(missing, p=np.inf)[0].min() > (reach - 1) * voxel - 1e-6
    # At this toy resolution (80x60, 3 keyframes) a tenth goes, mostly floaters: the band's mesh
    # lies closer to the true surfaces than the dense one.
    assert len(missing) < 0.15 * len(kept), (len(missing), len(kept))
    assert np.percentile(surface.query(band.vertices)[0], 90) < np.percentile(surface.query(kept)[0], 90)
    shape = grid_shape(source.bounds, voxel)
    cubes = surface_band([points], source.bounds[:, 0], shape, voxel, reach)
    assert cubes.mean() < 0.9
    # Exactly the cubes within ``reach`` of a point's cube on every axis.
    one = surface_band([source.bounds[:, :1].T + voxel * np.array([[2.5, 3.5, 4.5]])], source.bounds[:, 0], shape,
                       voxel, reach)
    assert {tuple(c) for c in np.argwhere(one)} == {(x, y, z) for x in range(0, 5) for y in range(1, 6)
                                                      for z in range(2, 7)}


def test_a_map_without_measured_depth_in_its_bounds_has_an_empty_mesh_and_says_why(built, caplog):
    builder, _ = built
    with builder.lock:
        source = MeshSource.capture(builder.field, builder.bounds, builder.keyframes)
    far = replace(source, depth_points=source.depth_points + 100.0,  # all outside the bounds
                  cull_depths=[np.zeros_like(depth) for depth in source.cull_depths])
    with caplog.at_level("WARNING"):
        mesh = extract_mesh(far, 0.05, builder.device)
    assert mesh.is_empty and "no keyframe measured depth inside the bounds" in caplog.text


def test_correction_is_refined_times_inverse_received(built):
    builder, received = built
    refined = builder.keyframe_poses()[10]
    correction = builder.correction()
    # The received pose is used as the map stored it (float32).
    as_stored = received[10].astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(correction, refined @ np.linalg.inv(as_stored), atol=1e-12)
    np.testing.assert_allclose(correction @ as_stored, refined, atol=1e-9)
    assert np.abs(correction - np.eye(4)).max() > 1e-5  # bundle adjustment moved the newest keyframe


def test_correction_waits_for_a_keyframes_bundle_adjustment(room):
    """A keyframe not yet bundle-adjusted keeps the last adjusted one's correction, not the identity."""
    builder = MapBuilder(quick_config(optimise_poses=True), room.camera, bounds=room.scene_bounds, ba_every=2)
    for i in (0, 5, 10):  # bundle adjustment after 10 (the second since the first keyframe)
        builder.add_keyframe(room[i], room[i].gt_pose)
    correction = builder.correction()
    stored = room[10].gt_pose.astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(correction, builder.keyframe_poses()[10] @ np.linalg.inv(stored), atol=1e-12)
    assert np.abs(correction - np.eye(4)).max() > 1e-5
    builder.add_keyframe(room[3], room[3].gt_pose)  # waits for the next bundle adjustment
    np.testing.assert_array_equal(builder.correction(), correction)


def test_correction_is_identity_without_pose_optimisation(room):
    builder = MapBuilder(quick_config(optimise_poses=False, first_frame_iterations=2, iterations=1), room.camera,
                         bounds=room.scene_bounds)
    np.testing.assert_array_equal(builder.correction(), np.eye(4))  # before any keyframe
    for i in (0, 5):
        builder.add_keyframe(room[i], room[i].gt_pose)
    np.testing.assert_allclose(builder.correction(), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(builder.keyframe_poses()[5], room[5].gt_pose, atol=1e-6)


def test_bounds_estimated_from_the_first_keyframe_and_reset_empties(room):
    cfg = quick_config(first_frame_iterations=2, iterations=1)
    builder = MapBuilder(cfg, room.camera)
    assert builder.mesh().is_empty and len(builder.cloud()[0]) == 0 and builder.keyframe_poses() == {}
    builder.add_keyframe(room[0], room[0].gt_pose)
    assert builder.bounds.shape == (3, 2) and builder.initialised
    version = builder.version
    builder.add_keyframe(room[5], room[5].gt_pose)
    assert builder.version > version and len(builder.cloud()[0]) > 0
    builder.reset()
    assert not builder.initialised and builder.bounds is None and len(builder) == 0
    assert builder.mesh().is_empty and len(builder.cloud()[0]) == 0 and builder.keyframe_poses() == {}
    np.testing.assert_array_equal(builder.correction(), np.eye(4))
    assert builder.keyframe_trajectory()[1].shape == (0, 4, 4) and builder.newest_stamp() is None
    builder.add_keyframe(room[5], room[5].gt_pose)  # a new map starts from the next keyframe
    assert sorted(builder.keyframe_poses()) == [5]


def test_bad_keyframes_are_refused_without_changing_the_map(room):
    builder = MapBuilder(quick_config(first_frame_iterations=1), room.camera, bounds=room.scene_bounds)
    frame = room[0]
    with pytest.raises(ValueError, match="depth"):
        builder.add_keyframe(type(frame)(0, 0.0, frame.color, np.zeros_like(frame.depth), frame.camera), np.eye(4))
    with pytest.raises(ValueError, match="pose"):
        builder.add_keyframe(frame, np.full((4, 4), np.nan))
    assert not builder.initialised and len(builder) == 0


def test_readers_run_while_a_keyframe_is_added(room):
    builder = MapBuilder(quick_config(first_frame_iterations=10, iterations=2), room.camera, bounds=room.scene_bounds)
    builder.add_keyframe(room[0], room[0].gt_pose)
    errors = []

    def add():
        try:
            builder.add_keyframe(room[5], room[5].gt_pose)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    worker = threading.Thread(target=add)
    worker.start()
    reads = 0
    while worker.is_alive() or reads == 0:
        points, _ = builder.cloud()
        assert len(points) > 0 and len(builder.keyframe_poses()) in (1, 2)
        builder.correction()
        reads += 1
    worker.join()
    assert not errors and sorted(builder.keyframe_poses()) == [0, 5]
