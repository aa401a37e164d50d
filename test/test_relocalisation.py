"""Losing and regaining track: lost frames stay out of the map, relocalisation uses keyframes."""

import copy

import cv2
import numpy as np
import pytest

from hero_slam_core.config import config_path, load_config
from hero_slam_core.datasets.synthetic import SyntheticSequence, generate_sequence
from hero_slam_core.slam import Slam


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    return SyntheticSequence(generate_sequence(tmp_path_factory.mktemp("reloc") / "room", n_frames=46, seed=0))


def feature_metric_slam(room, **tracking):
    cfg = load_config([config_path("synthetic"), config_path("cpu"), config_path("profiles/feature_metric")],
                      {"tracking": tracking})
    slam = Slam(cfg, room.camera, bounds=room.scene_bounds)
    for i in range(len(room)):
        slam.process(room[i], initial_pose=room[i].gt_pose if i == 0 else None)
    return slam


def replay(frame, index: int):
    """The same image again, later: the camera was carried back to where it started."""
    again = copy.copy(frame)
    again.index, again.timestamp = index, 100.0 + index
    return again


def translation_error_cm(pose, truth) -> float:
    return 100 * float(np.linalg.norm((np.linalg.inv(truth) @ pose)[:3, 3]))


# The room is small: the last frame still sees a little of where the camera started (about 30
# verified matches), so the kidnapped frame is only "weak" against it once 100 matches are
# required for "ok", and the keyframes near the start (200+ matches) should then take over.
STRICT = {"weak_inliers": 100}


def test_kidnapped_camera_relocalises_against_an_early_keyframe(room):
    slam = feature_metric_slam(room, **STRICT)
    result = slam.process(replay(room[2], 1000))
    assert result.state == "ok"
    assert "relocalised against keyframe" in result.message
    assert slam.relocalisations == 1
    assert translation_error_cm(result.pose, room[2].gt_pose) < 2.5  # a wrong reference gives 8 cm and more


def test_without_keyframes_to_try_the_same_jump_is_not_recovered(room):
    slam = feature_metric_slam(room, relocalisation_keyframes=0, **STRICT)
    result = slam.process(replay(room[2], 1000))
    assert "relocalised" not in result.message  # the newest frame has more inliers, but is weak too
    assert result.state != "ok"


def test_an_unrecognisable_frame_is_lost_kept_out_of_the_map_and_tracking_resumes(room, monkeypatch):
    slam = feature_metric_slam(room)
    keyframes_before = len(slam.keyframe_trajectory()[0])
    retries = []  # the denser retry runs for the first lost frame only, not for each of the streak
    real_retry = slam.association.associate_densely
    monkeypatch.setattr(slam.association, "associate_densely", lambda *a: retries.append(a) or real_retry(*a))
    garbage = replay(room[len(room) - 1], 2000)
    rng = np.random.default_rng(0)
    garbage.color = rng.random(garbage.color.shape, dtype=np.float32)
    garbage.depth = np.full_like(garbage.depth, 0.6)  # a flat board right in front of the camera
    for k in range(5):  # several lost frames in a row: none may become a keyframe
        garbage.index, garbage.timestamp = 2000 + k, 200.0 + k
        lost = slam.process(garbage)
        assert lost.state == "lost"
        assert not lost.is_keyframe
    assert len(slam.keyframe_trajectory()[0]) == keyframes_before
    assert len(retries) == 1 and slam.dense_retries == 0
    back = slam.process(replay(room[len(room) - 1], 3000))
    assert back.state in ("ok", "weak")
    assert translation_error_cm(back.pose, slam.trajectory()[1][len(room) - 1]) < 1.0


def test_frames_that_outgrow_their_reference_are_tracked_against_the_newest_frame(room):
    """The reference kept almost forever and no keyframes to try: frames that see less and less
    of it (fewer than 100 verified matches = weak here) are re-tracked against the newest frame
    (well over 100 matches), which then takes over as the reference. Without that fallback
    frames 17-45 all end weak, with 23-98 inliers."""
    cfg = load_config([config_path("synthetic"), config_path("cpu"), config_path("profiles/feature_metric")],
                      {"tracking": {"reference_keep_inliers": 0.05, "relocalisation_keyframes": 0, **STRICT}})
    slam = Slam(cfg, room.camera, bounds=room.scene_bounds)
    results, references = [], []
    for i in range(len(room)):
        results.append(slam.process(room[i], initial_pose=room[i].gt_pose if i == 0 else None))
        references.append(slam._reference.frame_id)  # white box: which frame the next one is tracked against
    assert [r.state for r in results[1:]] == ["ok"] * (len(room) - 1)
    rescued = [r for r in results if r.message.startswith("relocalised against frame")]
    assert 1 <= len(rescued) == slam.relocalisations <= 4  # once per reference outgrown
    for r in rescued:
        assert r.message == f"relocalised against frame {r.index - 1} ({r.inliers} inliers)" and r.inliers > 150
        assert references[r.index] == r.index - 1  # that frame, tracked from the old reference, takes over
    for r, i in zip(results, range(len(room))):
        assert translation_error_cm(r.pose, room[i].gt_pose) < 1.0


def motion_blurred(frame, length: int):
    """The frame as a camera swept sideways during its exposure saw it: a horizontal box blur."""
    blurred = copy.copy(frame)
    kernel = np.zeros((length, length), np.float32)
    kernel[length // 2, :] = 1.0 / length
    blurred.color = cv2.filter2D(frame.color, -1, kernel)
    return blurred


@pytest.mark.parametrize("retry_max_keypoints", [2000, 0])
def test_a_motion_blurred_frame_is_kept_tracked_by_the_denser_retry_detector(room, retry_max_keypoints):
    """A 17-pixel blur leaves about 25 FAST corners above the usual threshold, too few to verify
    against the last frame (and the keyframes); the retry's denser detections in both images
    verify about 90. Without the retry the frame is lost."""
    cfg = load_config([config_path("synthetic"), config_path("cpu"), config_path("profiles/feature_metric")],
                      {"features": {"retry_max_keypoints": retry_max_keypoints}})
    slam = Slam(cfg, room.camera, bounds=room.scene_bounds)
    for i in range(21):
        slam.process(room[i], initial_pose=room[i].gt_pose if i == 0 else None)
    result = slam.process(motion_blurred(room[21], 17))
    after = slam.process(room[22])
    assert after.state == "ok"
    if retry_max_keypoints:
        assert result.state != "lost" and slam.dense_retries == 1
        assert result.message == f"tracked with denser keypoints against frame 20 ({result.inliers} inliers)"
        assert translation_error_cm(result.pose, room[21].gt_pose) < 1.5
    else:
        assert result.state == "lost" and slam.dense_retries == 0


def test_the_frame_after_a_blurred_relocalised_one_also_tries_the_keyframe_that_placed_it(room):
    """The kidnapped camera's frame, blurred by 9 pixels, relocalises against keyframe 0 (152
    inliers) and becomes the reference; the sharp frame after it verifies more matches against
    that keyframe (238) than against the blurred frame (140), so it is tracked against the
    keyframe, which leaves the reference as it was. Tracked against the blurred frame it was
    0.44 cm off."""
    slam = feature_metric_slam(room, **STRICT)
    placed = slam.process(motion_blurred(replay(room[2], 1000), 9))
    assert placed.message.startswith("relocalised against keyframe 0")
    after = replay(room[3], 1001)
    after.timestamp = 1100.1
    result = slam.process(after)
    assert result.state == "ok" and result.inliers > 200
    assert slam.reference_frame_id == 1000  # a frame placed from the anchor does not take over
    assert translation_error_cm(result.pose, room[3].gt_pose) < 0.25
