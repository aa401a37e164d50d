"""Keyframe database: stored pixels, uniform ray sampling, and the memory bound."""

import torch

from hero_slam_core.config import KeyframeConfig
from hero_slam_core.frames import DeviceFrame
from hero_slam_core.geometry import PinholeCamera, pixel_directions
from hero_slam_core.keyframes import KeyframeDatabase

CAM = PinholeCamera(50.0, 50.0, 20.0, 15.0, 40, 30)


def frame(index, depth_value=2.0, hole=False):
    depth = torch.full((30, 40), depth_value)
    if hole:
        depth[:, :20] = 0.0
    color = torch.zeros(30, 40, 3)
    color[..., 0] = index / 100.0  # colour tags the frame
    v, u = torch.meshgrid(torch.arange(30.0), torch.arange(40.0), indexing="ij")
    color[..., 1], color[..., 2] = u / 40.0, v / 30.0  # and the pixel
    return DeviceFrame(index=index, timestamp=index / 30.0, color=color, depth=depth, camera=CAM)


def pose_at_x(x):
    pose = torch.eye(4)
    pose[0, 3] = x
    return pose


def make_db(max_keyframes=100, fraction=0.1):
    return KeyframeDatabase(KeyframeConfig(every=5, pixel_fraction=fraction, max_keyframes=max_keyframes), CAM,
                            torch.device("cpu"))


def test_stores_fraction_of_valid_pixels_with_consistent_rays():
    db = make_db()
    db.add(frame(3, hole=True), pose_at_x(0.0))
    assert db.pixels_per_keyframe == 120  # 10 % of 40 x 30
    rays = db.all_rays()
    assert rays.depth.shape == (120,) and torch.all(rays.depth == 2.0)  # only valid-depth pixels
    u = rays.rgb[:, 1] * 40
    v = rays.rgb[:, 2] * 30
    assert torch.all(u >= 20)  # the hole half was never sampled
    assert torch.allclose(rays.dirs_cam, pixel_directions(CAM, u, v), atol=1e-5)


def test_sampling_is_uniform_over_keyframes():
    db = make_db()
    for i in range(4):
        db.add(frame(i), pose_at_x(0.1 * i))
    sample = db.sample(8000)
    counts = torch.bincount(sample.keyframe, minlength=4).float()
    assert torch.all((counts / 8000 - 0.25).abs() < 0.03)
    # Each ray's colour tag matches the keyframe slot it claims.
    assert torch.allclose(sample.rgb[:, 0] * 100, sample.keyframe.float(), atol=1e-4)


def test_memory_bound_drops_most_redundant_keeping_first_and_newest():
    db = make_db(max_keyframes=5)
    xs = [0.0, 0.5, 1.0, 1.01, 1.5, 2.0, 2.5, 3.0]
    for i, x in enumerate(xs):
        db.add(frame(i), pose_at_x(x))
        assert len(db) <= 5
    assert db.frame_ids[0] == 0 and db.frame_ids[-1] == 7
    assert 3 not in db.frame_ids  # 1 cm after its predecessor: the most redundant
    assert db.dropped == 3
    # Storage stays bounded and rows stay aligned with their poses.
    assert db.stored_bytes <= 6 * db.pixels_per_keyframe * 7 * 4
    for slot, fid in enumerate(db.frame_ids):
        assert db.poses[slot, 0, 3].item() == xs[fid]
        assert torch.allclose(db.all_rays().rgb.reshape(len(db), -1, 3)[slot, :, 0] * 100, torch.tensor(float(fid)))


def test_set_poses_replaces_poses():
    db = make_db()
    db.add(frame(0), pose_at_x(0.0))
    db.add(frame(1), pose_at_x(1.0))
    new = db.poses.clone()
    new[1, 1, 3] = 0.5
    db.set_poses(new)
    assert db.poses[1, 1, 3] == 0.5
    assert db.cull_depths[0].shape == (4, 5) and db.cull_camera().fx == 50.0 / 8
