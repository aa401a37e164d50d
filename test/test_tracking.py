"""Tracker: the rendering term pulls a perturbed pose back to the truth on an analytic room."""

import threading

import numpy as np
import pytest
import torch
from analytic_room import TRUNC, AnalyticRoom, render_room

from hero_slam_core.config import LossWeights, RenderConfig, TrackingConfig
from hero_slam_core.frames import DeviceFrame
from hero_slam_core.geometry import (
    PinholeCamera,
    invert_pose,
    pose_from_params,
    se3_exp,
    update_pose,
)
from hero_slam_core.tracking.quality import TrackingQuality, implausible_motion
from hero_slam_core.tracking.terms import RenderingTerm, TrackingContext
from hero_slam_core.tracking.tracker import (
    MAX_MOTION_EXTRAPOLATION,
    Tracker,
    constant_velocity_guess,
    motion_ratio,
    offset_motion,
)

CAM = PinholeCamera(120.0, 120.0, 40.0, 30.0, 80, 60)
TRUE_POSE = pose_from_params(torch.tensor([0.05, 0.3, -0.02, 0.2, -0.1, 0.3]))


def make_tracker(iterations=100):
    cfg = TrackingConfig(iterations=iterations, n_pixels=1500, border=2, lr_rotation=0.01, lr_translation=0.01)
    render = RenderConfig(near=0.1, far=6.0, n_uniform=32, n_near_surface=21, near_surface_range=0.25,
                          truncation=TRUNC, perturb=False)
    field = AnalyticRoom()
    term = RenderingTerm(lambda: field, render, LossWeights(), cfg.n_pixels, cfg.border, torch.Generator().manual_seed(0))
    return Tracker(cfg, [term], threading.Lock())


def frame_at(pose):
    color, depth = render_room(CAM, pose)
    return DeviceFrame(index=1, timestamp=0.0, color=color, depth=depth, camera=CAM)


def pose_error(a, b):
    trans = (a[:3, 3] - b[:3, 3]).norm().item()
    rel = a[:3, :3].T @ b[:3, :3]
    angle = torch.rad2deg(torch.acos(((rel.trace() - 1) / 2).clamp(-1, 1))).item()
    return trans, angle


def test_rendering_term_reduces_pose_error():
    start = update_pose(TRUE_POSE, torch.tensor([0.01, -0.015, 0.01]), torch.tensor([0.03, -0.02, 0.025]))
    before = pose_error(start, TRUE_POSE)
    result = make_tracker().track(frame_at(TRUE_POSE), [start], TrackingContext())
    after = pose_error(result.pose, TRUE_POSE)
    assert before[0] > 0.04
    assert after[0] < 0.3 * before[0], (before, after)
    assert after[1] < before[1]
    assert result.state == "ok" and np.isfinite(result.loss)
    assert set(result.terms) == {"rgb", "depth", "sdf", "free_space"}


def test_best_loss_pose_is_kept():
    tracker = make_tracker(iterations=1)
    result = tracker.track(frame_at(TRUE_POSE), [TRUE_POSE.clone()], TrackingContext())
    # One iteration: the only evaluated pose is the initial one, which is the truth.
    assert torch.allclose(result.pose, TRUE_POSE)


def test_lowest_loss_candidate_is_the_starting_point():
    far = update_pose(TRUE_POSE, torch.zeros(3), torch.tensor([0.3, 0.0, 0.0]))
    result = make_tracker(iterations=1).track(frame_at(TRUE_POSE), [far, TRUE_POSE.clone()], TrackingContext())
    assert torch.allclose(result.pose, TRUE_POSE)


def test_constant_velocity_repeats_last_motion():
    a = pose_from_params(torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    b = pose_from_params(torch.tensor([0.0, 0.1, 0.0, 0.1, 0.0, 0.0]))
    c = constant_velocity_guess(b, a)
    expected = b @ torch.linalg.inv(a) @ b
    assert torch.allclose(c, expected)
    assert torch.allclose(constant_velocity_guess(b, None), b)


def test_constant_velocity_scales_the_last_motion_to_the_time_elapsed():
    """A live tracker that dropped frames: poses at t = 0 and 1 on a constant-twist path, the
    next frame at t = 6 (four dropped). The guess lands on the path at t = 6, where repeating
    the last motion once would stop at t = 2."""
    start = pose_from_params(torch.tensor([0.1, -0.2, 0.05, 0.3, 0.1, -0.2]))
    twist = torch.tensor([0.02, -0.03, 0.01, 0.05, 0.02, -0.01])
    at = lambda t: start @ se3_exp(t * twist)  # noqa: E731
    ratio = motion_ratio(6.0, 1.0, 0.0)
    assert ratio == 5.0
    assert torch.allclose(constant_velocity_guess(at(1.0), at(0.0), ratio), at(6.0), atol=1e-5)
    assert not torch.allclose(constant_velocity_guess(at(1.0), at(0.0)), at(6.0), atol=1e-2)
    assert torch.allclose(constant_velocity_guess(at(1.0), at(0.0), 1.0), at(2.0), atol=1e-5)
    # Unusable stamps fall back to one step; a long pause is capped.
    assert motion_ratio(6.0, None, 0.0) == motion_ratio(6.0, 1.0, 1.0) == motion_ratio(1.0, 1.0, 0.0) == 1.0
    assert motion_ratio(0.5, 1.0, 0.0) == 1.0  # out of order
    assert motion_ratio(1000.0, 1.0, 0.0) == MAX_MOTION_EXTRAPOLATION


def test_offset_motion_is_where_the_camera_is_a_moment_later():
    """A depth image 8 ms after its colour image on a constant-twist path sampled 0.1 s apart:
    T(t)^-1 T(t + 0.008); None without a motion, an offset or a usable time step."""
    start = pose_from_params(torch.tensor([0.1, -0.2, 0.05, 0.3, 0.1, -0.2]))
    twist = torch.tensor([0.2, -0.3, 0.1, 0.5, 0.2, -0.1])  # per second
    at = lambda t: start @ se3_exp(t * twist)  # noqa: E731
    motion = offset_motion(at(0.2), at(0.1), 0.1, 0.008)
    assert torch.allclose(motion, invert_pose(at(0.2)) @ at(0.208), atol=1e-6)
    assert torch.linalg.vector_norm(motion[:3, 3]) > 3e-3  # 4.4 mm: not the identity
    assert torch.allclose(offset_motion(at(0.2), at(0.1), 0.1, -0.008), invert_pose(at(0.2)) @ at(0.192), atol=1e-6)
    assert offset_motion(at(0.2), None, 0.1, 0.008) is None
    assert offset_motion(at(0.2), at(0.1), 0.1, 0.0) is None
    assert offset_motion(at(0.2), at(0.1), 0.0, 0.008) is None
    assert offset_motion(at(0.2), at(0.1), 0.1, float("nan")) is None


def test_quality_states_from_loss_ratio():
    quality = TrackingQuality(TrackingConfig(weak_loss_ratio=3.0, lost_loss_ratio=10.0, min_valid_fraction=0.2))
    for _ in range(5):
        assert quality.assess(1.0, 0.9)[0] == "ok"
    assert quality.assess(5.0, 0.9)[0] == "weak"
    assert quality.assess(50.0, 0.9)[0] == "lost"
    assert quality.assess(1.0, 0.1)[0] == "weak"
    assert quality.assess(float("nan"), 0.9) == ("lost", 0.0)
    assert quality.assess(1.0, 0.9)[1] == pytest.approx(1.0)
    assert quality.assess(1.0, 0.9, inliers=200, clustered=True)[0] == "weak"  # crowded inliers: at best weak
    assert quality.assess(1.0, 0.9, inliers=200)[0] == "ok"


def test_a_motion_faster_than_the_limits_is_implausible():
    """10 m/s and 720 deg/s, over at least a 30-Hz frame's time (a driver's bunched stamps are
    not a camera thrown across the room)."""
    start = se3_exp(np.array([0.1, -0.2, 0.3, 1.0, 2.0, 0.5]))

    def moved(turn_deg=0.0, metres=0.0):
        step = np.eye(4)
        step[:3, :3] = se3_exp(np.array([0.0, np.radians(turn_deg), 0.0, 0.0, 0.0, 0.0]))[:3, :3]
        step[:3, 3] = [metres, 0.0, 0.0]
        return start @ step

    limits = (10.0, 720.0)
    assert implausible_motion(start, moved(metres=0.30), 1 / 30, *limits) is None  # 9 m/s
    text = implausible_motion(start, moved(metres=0.40), 1 / 30, *limits)  # 12 m/s
    assert text.startswith("the pose jumped 0.40 m and 0 deg in 0.033 s since the last tracked frame")
    assert implausible_motion(start, moved(turn_deg=30.0), 1 / 30, *limits) is not None  # 900 deg/s
    assert implausible_motion(start, moved(turn_deg=20.0), 1 / 30, *limits) is None
    assert implausible_motion(start, moved(metres=0.30), 0.001, *limits) is None  # judged over 1/30 s
    assert implausible_motion(start, moved(metres=3.0), 1.0, *limits) is None  # 3 m/s
    assert implausible_motion(start, moved(metres=5.0), 0.0, *limits) is None  # no usable time step
    assert implausible_motion(start, moved(metres=5.0), 1 / 30, 0.0, 0.0) is None  # no limits
    assert implausible_motion(start, moved(turn_deg=179.0), 1 / 30, 0.0, 720.0) is not None
