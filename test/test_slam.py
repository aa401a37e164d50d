"""The Slam system and the offline runner on a tiny synthetic room: skipping, threading, Ctrl-C."""

import json
import logging
import threading

import numpy as np
import pytest
import torch

from hero_slam_core import runner
from hero_slam_core.config import config_path, load_config
from hero_slam_core.datasets import open_dataset
from hero_slam_core.datasets.base import Frame
from hero_slam_core.datasets.synthetic import generate_sequence
from hero_slam_core.evaluation import ate
from hero_slam_core.io import read_tum_trajectory
from hero_slam_core.keyframes import KeyframeDatabase
from hero_slam_core.mapping.mapper import Mapper
from hero_slam_core.runner import run_sequence
from hero_slam_core.slam import Slam


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = generate_sequence(tmp_path_factory.mktemp("tiny") / "room", n_frames=12, width=80, height=60, seed=3)
    return open_dataset("synthetic", root)


def quick_config(**mapping):
    cfg = load_config([config_path("synthetic"), config_path("cpu")], {"device": "cpu"})
    cfg.mapping.first_frame_iterations = 20
    cfg.mapping.iterations = 2
    cfg.tracking.iterations = 2
    for key, value in mapping.items():
        setattr(cfg.mapping, key, value)
    return cfg


def test_empty_depth_frame_is_skipped_with_warning_and_next_frame_processed(tiny, caplog):
    slam = Slam(quick_config(), tiny.camera, bounds=tiny.scene_bounds)
    first = tiny[0]
    assert slam.process(first, initial_pose=first.gt_pose).state == "init"
    good = tiny[1]
    empty = Frame(good.index, good.timestamp, good.color, np.zeros_like(good.depth), good.camera)
    with caplog.at_level(logging.WARNING):
        result = slam.process(empty)
    assert result.state == "skipped" and "valid depth" in caplog.text and str(good.index) in caplog.text
    nan_depth = good.depth.copy()
    nan_depth[0, 0] = np.nan
    assert slam.process(Frame(good.index, good.timestamp, good.color, nan_depth, good.camera)).state == "skipped"
    assert slam.process(good).state in ("ok", "weak")
    stamps, _ = slam.trajectory()
    assert len(stamps) == 2  # skipped frames leave no trajectory line


def test_background_mapping_matches_frame_count_and_keyframes(tiny):
    slam = Slam(quick_config(background=True), tiny.camera, bounds=tiny.scene_bounds)
    for i in range(len(tiny)):
        frame = tiny[i]
        slam.process(frame, initial_pose=frame.gt_pose if i == 0 else None)
    slam.finish()
    stamps, poses = slam.trajectory()
    assert np.allclose(stamps, tiny.timestamps)
    assert len(slam.keyframes) == 3  # frames 0, 5, 10
    assert np.all(np.isfinite(poses))
    assert slam.mapper.iterations_run == 20 + 2 * 2  # first-frame fit + two bundle adjustments


def test_the_threads_setting_holds_on_every_thread_the_slam_works_on(tiny, monkeypatch):
    """torch's intra-op thread count is per thread: a node builds, tracks and maps on different ones."""
    before = torch.get_num_threads()
    threads = 3 if before != 3 else 2
    cfg = quick_config(background=True)
    cfg.threads = threads
    seen = {"track": [], "map": []}
    adjust = Mapper.bundle_adjust
    monkeypatch.setattr(Mapper, "bundle_adjust",
                        lambda self, *a: (seen["map"].append(torch.get_num_threads()), adjust(self, *a))[1])
    try:
        slam = Slam(cfg, tiny.camera, bounds=tiny.scene_bounds)
        torch.set_num_threads(before)  # the builder's thread, back as it was

        def track():
            for i in range(len(tiny)):
                slam.process(tiny[i], initial_pose=tiny[i].gt_pose if i == 0 else None)
                seen["track"].append(torch.get_num_threads())

        worker = threading.Thread(target=track)
        worker.start()
        worker.join()
        slam.finish()
    finally:
        torch.set_num_threads(before)
    assert seen["track"] == [threads] * len(tiny) and seen["map"] == [threads] * 2
    assert torch.get_num_threads() == before


class OwnedLock:
    """A lock that knows which thread holds it (threading.Lock only knows whether one does)."""

    def __init__(self):
        self._lock, self.owner = threading.Lock(), None

    def __enter__(self):
        self._lock.acquire()
        self.owner = threading.get_ident()

    def __exit__(self, *exc):
        self.owner = None
        self._lock.release()


def test_background_mapping_adds_keyframes_under_the_map_lock(tiny, monkeypatch):
    """A viewer (the mapper node's cloud and mesh) reads the keyframes under Slam.lock while the
    mapping thread adds them: an add outside the lock once exported a cloud from half-added rays."""
    slam = Slam(quick_config(background=True), tiny.camera, bounds=tiny.scene_bounds)
    slam.lock = OwnedLock()  # before the first frame hands it to the tracker and the mapper
    locked_at_add = []
    add = KeyframeDatabase.add

    def spied_add(database, frame, pose):
        locked_at_add.append(slam.lock.owner == threading.get_ident())
        add(database, frame, pose)

    monkeypatch.setattr(KeyframeDatabase, "add", spied_add)
    for i in range(len(tiny)):
        frame = tiny[i]
        slam.process(frame, initial_pose=frame.gt_pose if i == 0 else None)
        points, colors = slam.cloud()
        assert len(points) == len(colors)
    slam.finish()
    assert locked_at_add == [True] * 3  # frames 0, 5, 10


def test_keyframe_poses_reach_the_trajectory(tiny):
    slam = Slam(quick_config(), tiny.camera, bounds=tiny.scene_bounds)
    for i in range(6):
        frame = tiny[i]
        slam.process(frame, initial_pose=frame.gt_pose if i == 0 else None)
    stamps, before = slam.trajectory()
    moved = slam.keyframes.poses.clone()
    moved[1, 0, 3] += 0.1  # as if bundle adjustment moved keyframe 1 (frame 5) by 10 cm
    slam.keyframes.set_poses(moved)
    slam._snapshot_keyframes()
    _, after = slam.trajectory()
    assert np.allclose(after[:5], before[:5]) and after[5, 0, 3] == pytest.approx(before[5, 0, 3] + 0.1, abs=1e-5)


class InterruptingSequence:
    """A real sequence whose 5th frame read is interrupted, as Ctrl-C would."""

    def __init__(self, seq):
        self.seq = seq

    def __getattr__(self, name):
        return getattr(self.seq, name)

    def __len__(self):
        return len(self.seq)

    def __getitem__(self, i):
        if i == 5:
            raise KeyboardInterrupt
        return self.seq[i]


class Killed(BaseException):
    """Stands for SIGKILL: nothing after it runs (run_sequence catches only Ctrl-C)."""


class KilledSequence(InterruptingSequence):
    """A real sequence whose process dies at the 8th frame read; records trajectory.txt's rows at each read."""

    def __init__(self, seq, trajectory):
        super().__init__(seq)
        self.trajectory, self.rows = trajectory, []

    def __getitem__(self, i):
        self.rows.append(self.trajectory.read_text().count("\n") - 1 if self.trajectory.exists() else 0)
        if i == 8:
            raise Killed
        return self.seq[i]


def test_a_killed_run_leaves_the_trajectory_up_to_then(tiny, tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "_JOURNAL_PERIOD_S", 0.0)  # append after every frame
    sequence = KilledSequence(tiny, tmp_path / "trajectory.txt")
    with pytest.raises(Killed):
        run_sequence(sequence, quick_config(), tmp_path, bounds=tiny.scene_bounds, progress=False)
    assert sequence.rows == list(range(9))  # it grew frame by frame
    stamps, poses = read_tum_trajectory(tmp_path / "trajectory.txt")
    np.testing.assert_allclose(stamps, tiny.timestamps[:8], atol=1e-6)
    assert ate(*tiny.gt_trajectory, stamps, poses).rmse < 0.02
    assert not (tmp_path / "metrics.json").exists()  # the run never ended


def test_interrupted_run_still_writes_outputs(tiny, tmp_path):
    summary = run_sequence(InterruptingSequence(tiny), quick_config(), tmp_path, bounds=tiny.scene_bounds,
                           progress=False)
    assert summary.interrupted and summary.frames == 5
    stamps, _ = read_tum_trajectory(tmp_path / "trajectory.txt")
    assert np.allclose(stamps, tiny.timestamps[:5])
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["interrupted"] is True and metrics["frames"] == 5
    assert metrics["ate_rmse_cm"] is not None


def test_a_pose_that_moved_impossibly_fast_is_lost_and_keeps_the_previous_pose(tmp_path):
    """feature_metric on the synthetic room: frames 0-4 at 30 Hz, then frame 10 (6 cm further)
    stamped 1 ms after frame 4. It verifies and tracks; at a 1 m/s limit that is impossibly fast
    (6 cm over the 1/30-s floor): lost, at frame 4's pose. Frame 5, 33 ms after frame 4, tracks
    again. With the default limit (10 m/s) frame 10 is tracked."""
    from hero_slam_core.cli import build_config

    root = generate_sequence(tmp_path / "room", n_frames=11, width=320, height=240, seed=0)
    sequence = open_dataset("synthetic", root)
    frames = [sequence[i] for i in range(11)]
    stamp4 = frames[4].timestamp
    jumped = Frame(frames[10].index, stamp4 + 0.001, frames[10].color, frames[10].depth, frames[10].camera)
    after = Frame(frames[5].index, stamp4 + 1 / 30, frames[5].color, frames[5].depth, frames[5].camera)
    for limit, expected in ((1.0, "lost"), (10.0, "ok")):
        cfg = build_config("synthetic", [], "cpu", False, profile="feature_metric")
        cfg.tracking.max_speed_m_s = limit
        slam = Slam(cfg, sequence.camera)
        slam.process(frames[0], initial_pose=frames[0].gt_pose)
        results = [slam.process(frame) for frame in frames[1:5]]
        assert [r.state for r in results] == ["ok"] * 4
        result = slam.process(jumped)
        assert result.state == expected, result
        if expected == "lost":
            assert result.message.startswith("the pose jumped 0.0") and "tracking.max_speed_m_s = 1" in result.message
            np.testing.assert_allclose(result.pose, results[-1].pose, atol=1e-6)
        else:
            assert np.linalg.norm(result.pose[:3, 3] - frames[10].gt_pose[:3, 3]) < 0.02
        assert slam.process(after).state == "ok"
