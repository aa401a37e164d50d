"""TUM, Replica and ScanNet readers on real benchmark data (../shared/data/real).

Besides formats, the pose convention is checked with the data itself: frame A's depth,
moved by the ground-truth poses into frame B, must land on B's depth.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from realdata import TUM_FRAMES, make_scannet_folder, make_tum_folder, real_data

from hero_slam_core.datasets.base import Frame
from hero_slam_core.datasets.replica import ReplicaSequence
from hero_slam_core.datasets.scannet import ScanNetSequence
from hero_slam_core.datasets.tum import FREIBURG_CAMERAS, TumSequence
from hero_slam_core.errors import DatasetError, UserError
from hero_slam_core.geometry import PinholeCamera

FR1 = FREIBURG_CAMERAS[1]

# Frame (fixture case, role) -> (rgb timestamp from the fixture README, depth timestamp).
# case_1/dep_curr.png and case_2/dep_curr.png are the same file: the one fr1/xyz depth image
# within 0.02 s of both rgb .275326 and .311267 is .295279 (official depth.txt); the
# previous frames' depths are the nearest official depth stamps.


@pytest.fixture(scope="module")
def real() -> Path:
    return real_data()


# ---------------------------------------------------------------- independent maths for checks


def quat_matrix(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    x, y, z, w = np.array([qx, qy, qz, qw]) / np.linalg.norm([qx, qy, qz, qw])
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def tum_pose(row: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = quat_matrix(*row[3:7])
    pose[:3, 3] = row[:3]
    return pose


def reprojection_residual(a: Frame, b: Frame, pose_a: np.ndarray, pose_b: np.ndarray) -> tuple[float, float]:
    """Median |depth_B - z| of A's pixels moved into B (nearest pixel), and the share compared."""
    cam = a.camera
    v, u = np.nonzero(a.depth > 0)
    z = a.depth[v, u]
    points = np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z, np.ones_like(z)])
    q = (np.linalg.inv(pose_b) @ pose_a @ points)[:3]
    front = q[2] > 1e-3
    ub = np.round(cam.fx * q[0, front] / q[2, front] + cam.cx).astype(int)
    vb = np.round(cam.fy * q[1, front] / q[2, front] + cam.cy).astype(int)
    inside = (ub >= 0) & (ub < cam.width) & (vb >= 0) & (vb < cam.height)
    depth_b = b.depth[vb[inside], ub[inside]]
    valid = depth_b > 0
    residual = np.abs(depth_b[valid] - q[2, front][inside][valid])
    return float(np.median(residual)), valid.sum() / a.depth.size


def assert_pose_convention(a: Frame, b: Frame, pose_a: np.ndarray, pose_b: np.ndarray, limit: float) -> float:
    """Camera-to-world poses reproject well; read as world-to-camera they must do far worse."""
    median, share = reprojection_residual(a, b, pose_a, pose_b)
    inverted, _ = reprojection_residual(a, b, np.linalg.inv(pose_a), np.linalg.inv(pose_b))
    assert share > 0.3
    assert median < limit
    assert inverted > 2.5 * median
    return median


# ---------------------------------------------------------------- TUM


@pytest.fixture
def tum_folder(real: Path, tmp_path: Path) -> Path:
    """All four fixture frames in one folder; their three distinct depth images."""
    return make_tum_folder(real, tmp_path / "rgbd_dataset_freiburg1_xyz", list(TUM_FRAMES))


def test_tum_association_drops_the_frame_without_a_free_depth(tum_folder: Path, caplog):
    with caplog.at_level(logging.INFO):
        seq = TumSequence(tum_folder)
    # .311267 and .275326 both want depth .295279; the closer (.311267, 0.016 s) wins it.
    np.testing.assert_array_equal(seq.timestamps, [1305031102.175304, 1305031102.211214, 1305031102.311267])
    assert "1 of 4 colour frames" in caplog.text
    frame = seq[2]
    assert frame.timestamp == 1305031102.311267
    raw_depth = cv2.imread(str(tum_folder / "depth" / "1305031102.295279.png"), cv2.IMREAD_UNCHANGED)
    assert frame.depth[255, 318] == raw_depth[255, 318] / 5000.0
    # Each frame knows when its depth image was taken (tracking compares it at that pose).
    assert [f.depth_offset for f in seq] == pytest.approx([0.160407 - 0.175304, 0.226738 - 0.211214,
                                                           0.295279 - 0.311267], abs=1e-6)


def test_tum_fr1_camera_and_undistortion(tum_folder: Path):
    seq = TumSequence(tum_folder)
    assert (seq.camera.fx, seq.camera.fy, seq.camera.cx, seq.camera.cy) == (517.3, 516.5, 318.6, 255.3)
    assert (seq.camera.width, seq.camera.height) == (640, 480) and not seq.camera.has_distortion
    frame = seq[0]
    assert frame.camera == seq.camera
    raw = cv2.cvtColor(cv2.imread(str(tum_folder / "rgb" / "1305031102.175304.png")), cv2.COLOR_BGR2RGB) / 255.0
    assert frame.color.dtype == np.float32 and np.abs(frame.color - raw).mean() > 0.02

    # Around the principal point undistortion moves pixels by far less than 0.5 px, so
    # nearest-neighbour depth there is exactly the raw value / 5000.
    raw_depth = cv2.imread(str(tum_folder / "depth" / "1305031102.160407.png"), cv2.IMREAD_UNCHANGED)
    window = np.s_[250:261, 313:324]
    valid = raw_depth[window] > 0
    assert valid.sum() > 60
    np.testing.assert_array_equal(frame.depth[window][valid], raw_depth[window][valid] / np.float32(5000.0))
    # Towards the corners it moves them by several pixels.
    assert np.mean(frame.depth[:60, :80] != raw_depth[:60, :80] / np.float32(5000.0)) > 0.2


def test_tum_undistortion_agrees_with_cv2_undistort_points(real: Path, tmp_path: Path):
    """A colour image encoding its own pixel coordinates reveals where each output pixel was sampled."""
    folder = make_tum_folder(real, tmp_path / "fr1_coords", [("case_1", "prev")])
    u, v = np.meshgrid(np.arange(640), np.arange(480))
    coords = np.zeros((480, 640, 3), np.uint16)
    coords[..., 2], coords[..., 1] = u * 100, v * 100  # BGR on disk: red = u, green = v
    cv2.imwrite(str(folder / "rgb" / "1305031102.211214.png"), coords)
    frame = TumSequence(folder)[0]
    targets = np.array([[40, 30], [100, 80], [320, 240], [600, 450], [500, 100], [620, 20]], np.float64)
    sampled = np.stack([frame.color[y, x, :2] * 65535.0 / 100.0 for x, y in targets.astype(int)])
    assert np.abs(sampled - targets).max() > 8  # strong fr1 distortion towards the corners
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9)
    undistorted = cv2.undistortPoints(sampled[:, None], FR1.K, np.array(FR1.distortion), P=FR1.K, criteria=criteria)
    np.testing.assert_allclose(undistorted[:, 0], targets, atol=0.05)  # remap samples on a 1/32 px grid


def test_tum_gt_poses_are_the_fixture_poses(real: Path, tum_folder: Path):
    seq = TumSequence(tum_folder)
    keys = [("case_2", "prev"), ("case_1", "prev"), ("case_2", "curr")]
    expected = [tum_pose(np.loadtxt(real / "tum_fr1_xyz_pairs" / c / f"pose_{r}.txt")) for c, r in keys]
    np.testing.assert_allclose(seq.gt_poses, expected, atol=1e-9)
    for i in range(len(seq)):
        np.testing.assert_allclose(seq[i].gt_pose, expected[i], atol=1e-9)
    stamps, poses = seq.gt_trajectory  # every groundtruth.txt row, also the unused case_1 curr one
    np.testing.assert_allclose(stamps, [1305031102.1658, 1305031102.2159, 1305031102.2758, 1305031102.3058])
    np.testing.assert_allclose(poses[2][:3, 3], [1.3160, 0.6254, 1.6302])


def test_tum_start_end_interval(tum_folder: Path):
    all_stamps = TumSequence(tum_folder).timestamps
    np.testing.assert_array_equal(TumSequence(tum_folder, start=1).timestamps, all_stamps[1:])
    np.testing.assert_array_equal(TumSequence(tum_folder, interval=2).timestamps, all_stamps[::2])
    seq = TumSequence(tum_folder, end=2)
    np.testing.assert_array_equal(seq.timestamps, all_stamps[:2])
    assert len(seq) == 2 and seq.gt_poses.shape == (2, 4, 4)
    second = TumSequence(tum_folder, start=1, interval=2)
    assert len(second) == 1 and second[0].timestamp == all_stamps[1] and second[0].index == 0
    with pytest.raises(IndexError):
        second[1]
    with pytest.raises(DatasetError, match="no frames left"):
        TumSequence(tum_folder, start=3)


def test_tum_camera_override(real: Path, tum_folder: Path, tmp_path: Path):
    plain = make_tum_folder(real, tmp_path / "my_recording", list(TUM_FRAMES))
    with pytest.raises(DatasetError, match="--camera"):
        TumSequence(plain)
    fr1_text = "517.3,516.5,318.6,255.3,0.2624,-0.9531,-0.0054,0.0026,1.1633"
    overridden = TumSequence(plain, camera=PinholeCamera.parse(fr1_text, 640, 480))
    np.testing.assert_array_equal(overridden[1].color, TumSequence(tum_folder)[1].color)

    # The argument also wins over the folder name: an undistorted camera leaves images untouched.
    pinhole = PinholeCamera(535.4, 539.2, 320.1, 247.6, 640, 480)
    seq = TumSequence(tum_folder, camera=pinhole)
    assert seq.camera == pinhole
    raw = cv2.cvtColor(cv2.imread(str(tum_folder / "rgb" / "1305031102.211214.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(seq[1].color, raw.astype(np.float32) / 255.0)


def test_tum_official_groundtruth_nearest_row_and_interpolation(real: Path, tmp_path: Path):
    official_path = real / "tum_groundtruth" / "freiburg1_xyz-groundtruth.txt"
    official = np.loadtxt(official_path)
    folder = make_tum_folder(real, tmp_path / "a" / "fr1_xyz", [("case_2", "prev")], official_path.read_text())
    seq = TumSequence(folder)
    assert len(seq.gt_trajectory[0]) == 3000
    near = official[np.argmin(np.abs(official[:, 0] - 1305031102.175304))]
    assert near[0] == pytest.approx(1305031102.1758)  # 0.5 ms away: used as is
    np.testing.assert_allclose(seq[0].gt_pose, tum_pose(near[1:]), atol=1e-9)

    # Rows 0.03 s either side only: linear translation, slerp rotation.
    t0, t1, t = 1305031102.1458, 1305031102.2058, 1305031102.175304
    rows = official[np.isin(np.round(official[:, 0], 4), [t0, t1])]
    text = "".join(" ".join(f"{x:.4f}" for x in r) + "\n" for r in rows)
    seq = TumSequence(make_tum_folder(real, tmp_path / "b" / "fr1_xyz", [("case_2", "prev")], text))
    alpha = (t - t0) / (t1 - t0)
    q0, q1 = rows[0, 4:] / np.linalg.norm(rows[0, 4:]), rows[1, 4:] / np.linalg.norm(rows[1, 4:])
    q1 = q1 if q0 @ q1 >= 0 else -q1
    theta = np.arccos(np.clip(q0 @ q1, -1, 1))
    q = (np.sin((1 - alpha) * theta) * q0 + np.sin(alpha * theta) * q1) / np.sin(theta)
    pose = seq[0].gt_pose
    np.testing.assert_allclose(pose[:3, 3], (1 - alpha) * rows[0, 1:4] + alpha * rows[1, 1:4], atol=1e-9)
    np.testing.assert_allclose(pose[:3, :3], quat_matrix(*q), atol=1e-9)
    assert np.linalg.norm(pose[:3, 3] - near[1:4]) < 0.002  # the real motion is smooth

    # A frame without usable rows has no ground truth, so the sequence offers no gt_poses.
    rows = official[(official[:, 0] > 1305031102.15) & (official[:, 0] < 1305031102.25)]
    text = "".join(" ".join(f"{x:.4f}" for x in r) + "\n" for r in rows)
    seq = TumSequence(make_tum_folder(real, tmp_path / "c" / "fr1_xyz", [("case_2", "prev"), ("case_2", "curr")], text))
    assert seq[0].gt_pose is not None and seq[1].gt_pose is None
    assert seq.gt_poses is None and len(seq.gt_trajectory[0]) == len(rows)


@pytest.mark.parametrize("case", ["case_1", "case_2"])
def test_tum_pose_convention_by_reprojection(real: Path, tmp_path: Path, case: str):
    seq = TumSequence(make_tum_folder(real, tmp_path / "rgbd_dataset_freiburg1_xyz", [(case, "prev"), (case, "curr")]))
    assert len(seq) == 2
    a, b = seq[0], seq[1]
    median = assert_pose_convention(a, b, a.gt_pose, b.gt_pose, limit=0.015)
    print(f"TUM fr1/xyz {case}: median reprojection residual {median * 1000:.1f} mm")


# ---------------------------------------------------------------- Replica


def test_replica_office0(real: Path):
    root = real / "replica_office0" / "office0"
    seq = ReplicaSequence(root)
    cam = seq.camera
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == (1200, 680, 600.0, 600.0, 599.5, 339.5)
    assert seq.depth_scale == 6553.5 and len(seq) == 4
    np.testing.assert_allclose(seq.timestamps, np.arange(4) / 30.0)
    traj = np.loadtxt(root / "traj.txt")
    np.testing.assert_array_equal(seq.gt_poses, traj[:4].reshape(4, 4, 4))
    a, b = seq[0], seq[3]
    raw = cv2.imread(str(root / "results" / "depth000003.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(b.depth, raw / np.float32(6553.5))
    assert a.color.shape == (680, 1200, 3)
    median = assert_pose_convention(a, b, a.gt_pose, b.gt_pose, limit=0.002)
    print(f"Replica office0 0->3: median reprojection residual {median * 1000:.2f} mm")


def linked_replica(real: Path, folder: Path) -> Path:
    """office0 with its images linked, so its text files can be changed."""
    source = real / "replica_office0" / "office0"
    (folder / "results").mkdir(parents=True)
    for image in (source / "results").iterdir():
        (folder / "results" / image.name).symlink_to(image)
    shutil.copy(source / "traj.txt", folder / "traj.txt")
    return folder


def test_replica_cam_params_in_folder_take_precedence(real: Path, tmp_path: Path):
    folder = linked_replica(real, tmp_path / "scene" / "office0")
    params = {"camera": {"w": 1200, "h": 680, "fx": 610.0, "fy": 605.0, "cx": 600.0, "cy": 340.0, "scale": 1000.0}}
    (folder.parent / "cam_params.json").write_text(json.dumps({"camera": {**params["camera"], "fx": 1.0}}))
    (folder / "cam_params.json").write_text(json.dumps(params))
    seq = ReplicaSequence(folder, start=1, interval=2)
    assert (seq.camera.fx, seq.camera.fy, seq.camera.cx, seq.camera.cy) == (610.0, 605.0, 600.0, 340.0)
    np.testing.assert_allclose(seq.timestamps, [1 / 30.0, 3 / 30.0])
    raw = cv2.imread(str(folder / "results" / "depth000003.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(seq[1].depth, raw / np.float32(1000.0))

    (folder / "cam_params.json").write_text(json.dumps({"camera": {"w": 1200}}))
    with pytest.raises(DatasetError, match="cam_params.json"):
        ReplicaSequence(folder)


def test_replica_short_trajectory(real: Path, tmp_path: Path):
    folder = linked_replica(real, tmp_path / "office0")
    lines = (folder / "traj.txt").read_text().splitlines()
    (folder / "traj.txt").write_text("\n".join(lines[:3]) + "\n")
    with pytest.raises(DatasetError, match=r"traj\.txt has 3 poses"):
        ReplicaSequence(folder)


# ---------------------------------------------------------------- ScanNet (3DMatch frames in its layout)


@pytest.fixture
def scannet_folder(real: Path, tmp_path: Path) -> Path:
    return make_scannet_folder(real, tmp_path / "scene0000_00")


def test_scannet_layout(real: Path, scannet_folder: Path, caplog):
    with caplog.at_level(logging.WARNING):
        seq = ScanNetSequence(scannet_folder)
    assert "skipping 1 frames" in caplog.text
    np.testing.assert_allclose(seq.timestamps, [0.0, 1 / 30.0, 116 / 30.0])  # numeric, not string, order
    cam = seq.camera
    assert (cam.width, cam.height) == (640, 480)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx((570.342205, 570.342205, 320.0, 240.0))
    source = real / "3dmatch_seq01" / "seq-01"
    np.testing.assert_array_equal(seq.gt_poses[2], np.loadtxt(source / "frame-000116.pose.txt"))

    frame = seq[1]
    assert frame.color.shape == (480, 640, 3)
    original = cv2.cvtColor(cv2.imread(str(source / "frame-000001.color.png")), cv2.COLOR_BGR2RGB) / 255.0
    assert np.abs(frame.color - original).mean() < 0.02
    raw = cv2.imread(str(source / "frame-000001.depth.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(frame.depth, raw / np.float32(1000.0))

    # Frames 0 and 1 barely move (the identity pose reprojects as well), so 0 -> 1 only bounds
    # the residual; the convention shows on 0 -> 116, 0.48 m apart.
    a = seq[0]
    near, share = reprojection_residual(a, frame, a.gt_pose, frame.gt_pose)
    assert near < 0.02 and share > 0.5
    far = assert_pose_convention(a, seq[2], a.gt_pose, seq[2].gt_pose, limit=0.15)
    print(f"3DMatch seq-01 (ScanNet layout): median reprojection residual 0->1 {near * 1000:.1f} mm, "
          f"0->116 {far * 1000:.1f} mm")


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize("reader", [TumSequence, ReplicaSequence, ScanNetSequence])
def test_missing_folder(reader, tmp_path: Path):
    with pytest.raises(DatasetError, match="nowhere_fr1"):
        reader(tmp_path / "nowhere_fr1")


def test_tum_missing_list_and_missing_image(tum_folder: Path):
    (tum_folder / "rgb" / "1305031102.211214.png").unlink()
    with pytest.raises(DatasetError, match=r"rgb/1305031102\.211214\.png"):
        TumSequence(tum_folder)
    assert len(TumSequence(tum_folder, end=1)) == 1  # only selected frames must exist
    (tum_folder / "depth.txt").unlink()
    with pytest.raises(DatasetError, match=r"depth\.txt"):
        TumSequence(tum_folder)


def test_tum_malformed_groundtruth_line(tum_folder: Path):
    with (tum_folder / "groundtruth.txt").open("a") as f:
        f.write("1305031103.0 1.0 2.0 3.0\n")
    with pytest.raises(UserError, match=r"groundtruth\.txt:6"):
        TumSequence(tum_folder)


def test_bad_depth_images_are_named(tum_folder: Path):
    path = tum_folder / "depth" / "1305031102.160407.png"
    cv2.imwrite(str(path), np.zeros((240, 320), np.uint16))
    seq = TumSequence(tum_folder)
    with pytest.raises(DatasetError, match=r"1305031102\.160407\.png is 320x240, expected 640x480"):
        seq[0]
    cv2.imwrite(str(path), np.zeros((480, 640), np.uint8))
    with pytest.raises(DatasetError, match=r"1305031102\.160407\.png must be single-channel 16-bit"):
        seq[0]
    assert seq[1].depth.shape == (480, 640)


def test_bad_colour_size_is_named(real: Path, tmp_path: Path):
    folder = linked_replica(real, tmp_path / "office0")
    image = folder / "results" / "frame000002.jpg"
    image.unlink()
    cv2.imwrite(str(image), np.zeros((480, 640, 3), np.uint8))
    with pytest.raises(DatasetError, match=r"frame000002\.jpg is 640x480, expected 1200x680"):
        ReplicaSequence(folder)[2]


def test_scannet_missing_pose_file_is_named(scannet_folder: Path):
    (scannet_folder / "pose" / "116.txt").unlink()
    with pytest.raises(DatasetError, match=r"pose/116\.txt"):
        ScanNetSequence(scannet_folder)
