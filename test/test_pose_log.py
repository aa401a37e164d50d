import tracemalloc

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hero_slam_core.pose_log import GrowingArray, PoseLog


def _rigid(rotvec, translation) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    pose[:3, 3] = translation
    return pose


def test_growing_array_keeps_every_row_across_growth_and_old_views():
    rows = GrowingArray((2,), dtype=np.int64)
    rows.append([0, 0])
    early = rows.values
    for i in range(1, 5000):  # several doublings past the first buffer
        rows.append([i, -i])
    assert len(rows) == 5000
    np.testing.assert_array_equal(rows.values[:, 0], np.arange(5000))
    np.testing.assert_array_equal(rows.values[:, 1], -np.arange(5000))
    np.testing.assert_array_equal(early, [[0, 0]])  # a view taken earlier is unchanged


def test_pose_log_composes_each_frame_with_its_keyframe_as_corrected_later():
    rng = np.random.default_rng(0)
    keyframes = {0: _rigid([0.1, 0.0, 0.0], [0.0, 0.0, 0.0]), 7: _rigid([0.0, 0.2, 0.1], [0.5, -0.2, 0.1])}
    log, expected = PoseLog(), []
    for i in range(2500):
        reference = 0 if i < 1200 else 7
        pose = _rigid(rng.normal(0, 0.3, 3), rng.normal(0, 1, 3))
        log.append(i / 30, reference, np.linalg.inv(keyframes[reference]) @ pose)
        expected.append(pose)
    stamps, poses = log.trajectory(keyframes)
    np.testing.assert_allclose(stamps, np.arange(2500) / 30)
    np.testing.assert_allclose(poses, np.stack(expected), atol=1e-12)
    np.testing.assert_array_equal(poses[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (2500, 1)))
    # Bundle adjustment moves keyframe 7: the frames tracked against it move with it, rigidly.
    correction = _rigid([0.0, 0.0, 0.05], [0.02, 0.0, 0.0])
    _, moved = log.trajectory({0: keyframes[0], 7: correction @ keyframes[7]})
    np.testing.assert_allclose(moved[:1200], poses[:1200], atol=1e-12)
    np.testing.assert_allclose(moved[1200:], correction @ poses[1200:], atol=1e-12)
    # From a row on (what a live node appends to its file): the same rows, keyframe 0 not needed.
    later_stamps, later = log.trajectory({7: keyframes[7]}, start=1500)
    np.testing.assert_array_equal(later_stamps, stamps[1500:])
    np.testing.assert_allclose(later, poses[1500:], atol=1e-12)
    assert log.trajectory(keyframes, start=2500)[1].shape == (0, 4, 4)


def test_pose_log_is_empty_before_the_first_frame_and_needs_each_keyframe():
    stamps, poses = PoseLog().trajectory({})
    assert stamps.shape == (0,) and poses.shape == (0, 4, 4)
    log = PoseLog()
    log.append(0.0, 3, np.eye(4))
    with pytest.raises(KeyError):
        log.trajectory({0: np.eye(4)})


def test_pose_log_costs_at_most_200_bytes_a_frame():
    """A Python object per frame (the design this replaced) cost about 500 bytes."""
    frames, relative = 3000, _rigid([0.1, 0.2, 0.3], [1.0, 2.0, 3.0])
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        log = PoseLog()
        for i in range(frames):
            log.append(i / 30, i // 10, relative)
        per_frame = (tracemalloc.get_traced_memory()[0] - before) / frames
    finally:
        tracemalloc.stop()
    assert len(log) == frames
    assert per_frame <= 200
