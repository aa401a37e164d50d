"""SE(3) maps, pose updates and the pinhole camera."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hero_slam_core.errors import UserError
from hero_slam_core.geometry import (
    PinholeCamera,
    PinholeProjection,
    backproject,
    invert_pose,
    orthonormalise,
    params_from_pose,
    pose_from_params,
    rotation_angle,
    rotation_to_quaternion,
    se3_exp,
    se3_log,
    so3_exp,
    so3_log,
    transform_points,
    update_pose,
)


@pytest.fixture(autouse=True)
def double_precision():
    """These checks need float64; restore the default so other test modules are unaffected."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def random_twists(n, scale=1.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 6, generator=g) - 0.5) * 2 * scale


def test_so3_exp_is_rotation_and_log_inverts():
    omega = random_twists(50, 1.5)[:, :3]  # norms below pi: log is unique
    rot = so3_exp(omega)
    eye = torch.eye(3).expand_as(rot)
    assert torch.allclose(rot @ rot.transpose(-1, -2), eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(rot), torch.ones(50), atol=1e-12)
    assert torch.allclose(so3_log(rot), omega, atol=1e-9)


def test_so3_exp_matches_known_rotation():
    rot = so3_exp(torch.tensor([0.0, 0.0, math.pi / 2]))
    expected = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert torch.allclose(rot, expected, atol=1e-12)


def test_se3_round_trip_including_small_angles():
    xi = torch.cat([random_twists(20, 1.5), random_twists(5, 1e-6, seed=1)])
    pose = se3_exp(xi)
    assert torch.allclose(se3_log(pose), xi, atol=1e-9)
    assert torch.allclose(se3_exp(se3_log(pose)), pose, atol=1e-12)


def test_se3_exp_translation_uses_left_jacobian():
    # A pure rotation about z by pi with v along x traces half a circle: translation (0, 2/pi, 0).
    xi = torch.tensor([0.0, 0.0, math.pi, 1.0, 0.0, 0.0])
    pose = se3_exp(xi)
    assert torch.allclose(pose[:3, 3], torch.tensor([0.0, 2 / math.pi, 0.0]), atol=1e-12)


def test_exp_gradients_match_finite_differences():
    xi = random_twists(1, 0.8, seed=3)[0].requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: se3_exp(x), (xi,), eps=1e-6, atol=1e-6)
    small = (random_twists(1, 1e-5, seed=4)[0]).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: pose_from_params(x), (small,), eps=1e-7, atol=1e-6)


def test_pose_params_round_trip_and_inverse():
    params = random_twists(10, 1.0, seed=5)
    pose = pose_from_params(params)
    assert torch.allclose(params_from_pose(pose), params, atol=1e-9)
    assert torch.allclose(pose @ invert_pose(pose), torch.eye(4).expand(10, 4, 4), atol=1e-12)


def test_update_pose_rotates_about_camera_centre():
    pose = pose_from_params(torch.tensor([0.1, -0.2, 0.3, 1.0, 2.0, 3.0]))
    moved = update_pose(pose, torch.tensor([0.0, 0.0, 0.5]), torch.zeros(3))
    assert torch.allclose(moved[:3, 3], pose[:3, 3])
    assert torch.allclose(moved[:3, :3], so3_exp(torch.tensor([0.0, 0.0, 0.5])) @ pose[:3, :3])
    zero = update_pose(pose, torch.zeros(3), torch.zeros(3))
    assert torch.allclose(zero, pose)


def test_project_inverts_backproject():
    cam = PinholeCamera(500.0, 510.0, 320.0, 240.0, 640, 480)
    u = torch.tensor([0.0, 100.5, 639.0])
    v = torch.tensor([0.0, 300.25, 479.0])
    depth = torch.tensor([0.5, 2.0, 4.0])
    points = backproject(cam, u, v, depth)
    projection = PinholeProjection(cam, torch.device("cpu"))
    normalised, inverse_z = projection.normalise(points.T)
    pu, pv = projection.pixels(normalised)
    assert torch.allclose(pu, u) and torch.allclose(pv, v) and torch.allclose(1 / inverse_z, depth)
    # grid_sample's coordinates: -1 and 1 at the corner pixels' centres, x first.
    grid = projection.grid(normalised)[0, 0]
    assert torch.allclose(grid[0], torch.tensor([-1.0, -1.0])) and torch.allclose(grid[2], torch.tensor([1.0, 1.0]))
    assert torch.allclose(grid[1], torch.stack([u[1] / 639 * 2 - 1, v[1] / 479 * 2 - 1]))
    # Optical frame: +x right, +y down.
    assert points[0, 0] < 0 and points[0, 1] < 0


def test_camera_validation_and_parse():
    with pytest.raises(UserError, match="focal"):
        PinholeCamera(0.0, 1.0, 0, 0, 10, 10)
    cam = PinholeCamera.parse("517.3,516.5,318.6,255.3,0.2624,-0.9531,-0.0054,0.0026,1.1633", 640, 480)
    assert cam.fx == 517.3 and cam.distortion[4] == 1.1633 and cam.has_distortion
    with pytest.raises(UserError, match="--camera"):
        PinholeCamera.parse("1,2,3", 640, 480)
    with pytest.raises(UserError, match="numbers"):
        PinholeCamera.parse("a,b,c,d", 640, 480)


def test_with_size_keeps_pixel_geometry():
    cam = PinholeCamera(600.0, 600.0, 599.5, 339.5, 1200, 680)
    half = cam.with_size(600, 340)
    assert half.fx == 300 and half.cx == pytest.approx(299.5) and half.cy == pytest.approx(169.5)


def test_undistort_moves_pixels_where_opencv_says():
    import cv2

    cam = PinholeCamera(517.3, 516.5, 318.6, 255.3, 640, 480, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633))
    color = np.zeros((480, 640, 3), np.float32)
    depth = np.zeros((480, 640), np.float32)
    # A bright dot at a distorted location should land at its undistorted location.
    distorted = np.array([[[80.0, 60.0]]])
    undist = cv2.undistortPoints(distorted, cam.K, np.array(cam.distortion), P=cam.K)[0, 0]
    color[60, 80] = 1.0
    depth[60, 80] = 2.0
    out_color, out_depth = cam.undistort(color, depth)
    ys, xs = np.nonzero(out_depth)
    assert len(xs) >= 1
    assert abs(xs.mean() - undist[0]) < 1.5 and abs(ys.mean() - undist[1]) < 1.5
    assert set(np.unique(out_depth)) <= {0.0, 2.0}  # nearest-neighbour: depth never blends


def test_orthonormalise_repairs_drifted_rotation():
    pose = pose_from_params(torch.tensor([0.3, -0.2, 0.1, 1.0, 2.0, 3.0]))
    drifted = pose.clone()
    drifted[:3, :3] = drifted[:3, :3] * 1.01 + 0.005
    fixed = orthonormalise(drifted)
    assert torch.allclose(fixed[:3, :3] @ fixed[:3, :3].T, torch.eye(3), atol=1e-12)
    assert torch.linalg.det(fixed[:3, :3]) > 0
    assert torch.allclose(fixed[:3, 3], pose[:3, 3])
    assert torch.allclose(fixed[:3, :3], pose[:3, :3], atol=0.01)


def test_the_pose_algebra_on_host_arrays_matches_torch():
    """The tracker's single poses go through numpy (float64 on the host); both paths must agree."""
    xi = torch.cat([random_twists(20, 1.5), random_twists(5, 1e-6, seed=1)])
    poses = se3_exp(xi)
    host = se3_exp(xi.numpy())
    assert isinstance(host, np.ndarray) and host.shape == (25, 4, 4)
    np.testing.assert_allclose(host, poses.numpy(), atol=1e-12)
    np.testing.assert_allclose(se3_log(host), xi.numpy(), atol=1e-9)
    np.testing.assert_allclose(invert_pose(host[3]) @ host[3], np.eye(4), atol=1e-12)
    single = se3_exp(xi[0].numpy())  # one twist: Python floats inside, a (4, 4) array out
    assert isinstance(single, np.ndarray) and single.shape == (4, 4)
    for twist, batched in zip(xi.numpy(), host):  # large angles and ones under the Taylor threshold
        np.testing.assert_allclose(se3_exp(twist), batched, rtol=0, atol=1e-15)
    logs = se3_log(host)  # batched; one pose at a time takes Python floats (same formulas)
    for pose, batched in zip(host, logs):
        single = se3_log(pose)
        assert single.shape == (6,)
        np.testing.assert_allclose(single, batched, rtol=0, atol=1e-14)
    drifted = poses.clone()
    drifted[:, :3, :3] = drifted[:, :3, :3] * 1.01 + 0.005
    np.testing.assert_allclose(orthonormalise(drifted.numpy()), orthonormalise(drifted).numpy(), atol=1e-12)
    for pose, batched in zip(drifted.numpy(), orthonormalise(drifted.numpy())):  # one pose: no batch overhead
        assert np.array_equal(orthonormalise(pose), batched)


def test_one_rotation_s_quaternion_is_the_batched_one():
    """A single matrix skips scipy (its per-call cost is most of a published pose's): rotations,
    ones near each axis flip (every branch of the conversion), and drifted ones (projected
    onto SO(3) first) give the batched path's quaternion, w >= 0."""
    rng = np.random.default_rng(5)
    rotations = Rotation.random(200, random_state=3).as_matrix()
    flips = np.stack([Rotation.from_rotvec(np.pi * 0.999 * axis).as_matrix() for axis in np.eye(3)])
    drifted = rotations[:50] + rng.normal(0, 1e-3, (50, 3, 3))
    matrices = np.concatenate([rotations, flips, drifted, np.eye(3)[None]])
    batched = rotation_to_quaternion(matrices)
    for matrix, expected in zip(matrices, batched):
        single = rotation_to_quaternion(matrix)
        assert single.shape == (4,) and single[3] >= 0
        np.testing.assert_allclose(single, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("as_array", [torch.as_tensor, np.asarray])
def test_orthonormalise_turns_a_reflection_into_the_nearest_rotation(as_array):
    pose = pose_from_params(torch.tensor([0.3, -0.2, 0.1, 1.0, 2.0, 3.0]))
    mirrored = pose.clone()
    mirrored[:3, :3] = torch.diag(torch.tensor([1.0, 1.0, -1.0])) @ pose[:3, :3] @ torch.diag(torch.tensor([1.2, 1.1, 1.0]))
    fixed = torch.as_tensor(orthonormalise(as_array(mirrored.numpy())))
    assert torch.allclose(torch.linalg.det(fixed[:3, :3]), torch.tensor(1.0), atol=1e-12)
    assert torch.allclose(fixed[:3, :3] @ fixed[:3, :3].T, torch.eye(3), atol=1e-12)
    u, _, vh = torch.linalg.svd(mirrored[:3, :3])  # nearest rotation: the smallest singular direction flips
    assert torch.allclose(fixed[:3, :3], u @ torch.diag(torch.tensor([1.0, 1.0, -1.0])) @ vh, atol=1e-12)


def test_transform_points_is_r_x_plus_t_of_channel_first_points():
    generator = torch.Generator().manual_seed(3)
    points = torch.randn(5, 7, 3, generator=generator)
    pose = se3_exp(torch.tensor([0.3, -0.2, 0.1, 0.5, 0.1, -0.4]))
    moved = transform_points(pose[:3, :3], pose[:3, 3], points.permute(2, 0, 1).contiguous())
    assert moved.shape == (3, 5, 7)
    assert torch.allclose(moved.permute(1, 2, 0), points @ pose[:3, :3].T + pose[:3, 3], atol=1e-12)


def test_rotation_angle_of_one_or_many_rotations():
    angles = np.array([0.0, 0.3, 1.0, np.pi - 1e-3])
    axes = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0.6, 0.8, 0]])
    rotations = so3_exp(axes * angles[:, None])
    np.testing.assert_allclose(rotation_angle(rotations), angles, atol=1e-6)
    assert rotation_angle(rotations[1]) == pytest.approx(0.3)
    assert rotation_angle(np.eye(3) * (1 + 1e-12)) == 0.0  # rounding past cos = 1 clipped, not NaN
