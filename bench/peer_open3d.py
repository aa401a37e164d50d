"""Peer baseline: Open3D frame-to-frame RGB-D odometry on a TUM-format sequence.

    python bench/peer_open3d.py SEQUENCE_DIR [--interval 5] [--max-frames N] [--traj-out FILE]
    python bench/peer_open3d.py PAIR_DIR --icp [--judge POSES.json]

Why this exists: when someone wants camera tracking from an RGB-D stream and does not want a
neural SLAM system, the tool they would otherwise pick is Open3D's
``o3d.pipelines.odometry.compute_rgbd_odometry``.  This script runs exactly that peer -- hybrid
(photometric + geometric) Jacobian, default ``OdometryOption``, identity initial guess, frame to
frame -- on every ``interval``-th associated RGB-D frame of a TUM-format sequence (a real TUM
sequence or one made by ``shared/tools/semireal``), and reports the same accuracy figure the
project's benchmarks use: ATE RMSE after TUM association (0.02 s) and a rigid Horn/Umeyama
alignment without scale.  It is standalone on purpose (numpy + open3d only, no import of the
project, no torch) so the peer figure can be reproduced by anyone in a bare virtual environment.

Conventions:
  * ``rgb.txt`` and ``depth.txt`` are associated by nearest timestamp within 0.02 s (greedy,
    one-to-one, as TUM's ``associate.py``); a frame's timestamp is its RGB timestamp.
  * depth PNG is uint16 metres x 5000 (the scale is read from ``semireal_meta.json`` when present),
    truncated at ``depth_trunc`` (4.5 m, the Kinect-like sensor's valid range).
  * intrinsics come from ``semireal_meta.json`` when present, else from ``freiburgN`` in the folder
    name (TUM's official calibrations), else the ROS default.
  * ``compute_rgbd_odometry(source, target, ...)`` returns T with ``p_target = T @ p_source``.  We
    call it with source = current frame k and target = previous processed frame k-1, so T is the
    pose of camera k in camera k-1 and the camera-to-world chain is ``P_k = P_{k-1} @ T``.
    (Checked empirically on the semireal dev sequences: the opposite composition gives a far larger ATE.)
  * the chain starts at the ground-truth pose interpolated at the first frame's timestamp (identity
    if the sequence has no ground truth); a call that returns ``success=False`` contributes an
    identity relative motion and is counted as a failure.

``--icp`` is a ground-truth check for two-frame folders (the real pairs): Open3D's point-to-plane
ICP aligns the second frame's depth to the first's -- geometry alone, so neither colour nor
the timing between the colour and depth cameras enters -- and reports the point-to-plane residual of
the depth at its own pose and at each pose in ``--judge`` (name -> pose of camera 2 in camera 1,
e.g. the ground truth and the trackers' estimates): the pose that leaves the larger residual
explains the depth worse.

Needs open3d (``pip install open3d``); its Linux wheel links libusb-1.0 (Debian: ``libusb-1.0-0``).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import sys
import time

import numpy as np

ASSOC_MAX_DT = 0.02
DEFAULT_DEPTH_TRUNC = 4.5
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
    "default": (525.0, 525.0, 319.5, 239.5),
}


# --------------------------------------------------------------------------- TUM I/O

def _rows(path: str) -> list[list[str]]:
    out = []
    with open(path) as f:
        for line in f:
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.replace(",", " ").split()
            try:
                float(parts[0])
            except ValueError:
                continue
            out.append(parts)
    return out


def read_file_list(path: str) -> tuple[np.ndarray, list[str]]:
    """rgb.txt / depth.txt -> (timestamps, relative filenames)."""
    rows = _rows(path)
    return np.array([float(r[0]) for r in rows]), [r[1] for r in rows]


def read_trajectory(path: str) -> tuple[np.ndarray, np.ndarray]:
    """TUM trajectory 'ts tx ty tz qx qy qz qw' -> (timestamps[N], camera-to-world poses[N,4,4]), sorted."""
    a = np.array([[float(x) for x in r[:8]] for r in _rows(path)], dtype=np.float64).reshape(-1, 8)
    a = a[np.argsort(a[:, 0], kind="stable")]
    poses = np.tile(np.eye(4), (len(a), 1, 1))
    poses[:, :3, :3] = quat_to_rot(a[:, 4:8])
    poses[:, :3, 3] = a[:, 1:4]
    return a[:, 0], poses


def write_trajectory(path: str, timestamps: np.ndarray, poses: np.ndarray) -> None:
    with open(path, "w") as f:
        f.write("# open3d compute_rgbd_odometry (hybrid), camera-to-world\n# timestamp tx ty tz qx qy qz qw\n")
        for t, T in zip(timestamps, poses):
            q = rot_to_quat(T[:3, :3])
            f.write("%.6f %.6f %.6f %.6f %.6f %.6f %.6f %.6f\n" % (t, *T[:3, 3], *q))


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) in x y z w order -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion x y z w (w >= 0)."""
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def associate(ta: np.ndarray, tb: np.ndarray, max_dt: float = ASSOC_MAX_DT) -> list[tuple[int, int]]:
    """Greedy one-to-one matching of two timestamp lists by smallest |dt| < max_dt (TUM associate.py).

    Returns (index in ta, index in tb) pairs sorted by ta."""
    ta, tb = np.asarray(ta, dtype=np.float64), np.asarray(tb, dtype=np.float64)
    if len(ta) == 0 or len(tb) == 0:
        return []
    order = np.argsort(tb)
    tbs = tb[order]
    cand = []
    for i, t in enumerate(ta):  # only neighbours within max_dt can match: a window in the sorted list
        lo = int(np.searchsorted(tbs, t - max_dt, side="left"))
        hi = int(np.searchsorted(tbs, t + max_dt, side="right"))
        for j in range(lo, hi):
            cand.append((abs(t - tbs[j]), i, int(order[j])))
    cand.sort()
    used_a, used_b, pairs = set(), set(), []
    for dt, i, j in cand:
        if dt < max_dt and i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    pairs.sort()
    return pairs


def interpolate_pose(t_gt: np.ndarray, poses_gt: np.ndarray, t: float, max_dt: float = ASSOC_MAX_DT) -> np.ndarray | None:
    """Ground-truth pose at time t: linear translation + slerp between bracketing rows.

    Falls back to the nearest row within max_dt when t lies outside the ground truth."""
    k = int(np.searchsorted(t_gt, t))
    if 0 < k < len(t_gt):
        t0, t1 = t_gt[k - 1], t_gt[k]
        if t1 - t0 < 0.5:  # do not bridge a long gap in the mocap
            a = (t - t0) / (t1 - t0)
            T0, T1 = poses_gt[k - 1], poses_gt[k]
            q0, q1 = rot_to_quat(T0[:3, :3]), rot_to_quat(T1[:3, :3])
            d = float(np.dot(q0, q1))
            if d < 0:
                q1, d = -q1, -d
            if d > 0.9995:
                q = q0 + a * (q1 - q0)
            else:
                th = np.arccos(d)
                q = (np.sin((1 - a) * th) * q0 + np.sin(a * th) * q1) / np.sin(th)
            T = np.eye(4)
            T[:3, :3] = quat_to_rot(q)
            T[:3, 3] = (1 - a) * T0[:3, 3] + a * T1[:3, 3]
            return T
    j = int(np.argmin(np.abs(t_gt - t)))
    return poses_gt[j].copy() if abs(t_gt[j] - t) <= max_dt else None


def sequence_camera(sequence_dir: str) -> tuple[tuple[float, float, float, float], int, int, float]:
    """(fx, fy, cx, cy), width, height, depth scale for a sequence."""
    meta_path = os.path.join(sequence_dir, "semireal_meta.json")
    if os.path.exists(meta_path):
        with open(meta_path) as f:
            intr = json.load(f).get("intrinsics")
        if intr:
            return ((float(intr["fx"]), float(intr["fy"]), float(intr["cx"]), float(intr["cy"])),
                    int(intr.get("w", 640)), int(intr.get("h", 480)), float(intr.get("depth_scale", 5000.0)))
    m = re.search(r"freiburg([123])", os.path.abspath(sequence_dir))
    return TUM_INTRINSICS["freiburg%s" % m.group(1)] if m else TUM_INTRINSICS["default"], 640, 480, 5000.0


def associated_frames(sequence_dir: str) -> list[tuple[float, str, str]]:
    """[(rgb timestamp, rgb path, depth path)] for the RGB/depth pairs within 0.02 s, in time order."""
    t_rgb, f_rgb = read_file_list(os.path.join(sequence_dir, "rgb.txt"))
    t_dep, f_dep = read_file_list(os.path.join(sequence_dir, "depth.txt"))
    return [(float(t_rgb[i]), os.path.join(sequence_dir, f_rgb[i]), os.path.join(sequence_dir, f_dep[j]))
            for i, j in associate(t_rgb, t_dep)]


# --------------------------------------------------------------------------- accuracy

def align_rigid(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horn/Umeyama rotation R and translation t (no scale) minimising |R est + t - gt|; points (N, 3)."""
    mu_e, mu_g = est.mean(0), gt.mean(0)
    H = (gt - mu_g).T @ (est - mu_e)
    U, _, Vt = np.linalg.svd(H)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    return R, mu_g - R @ mu_e


def ate_rmse(t_est: np.ndarray, poses_est: np.ndarray, t_gt: np.ndarray, poses_gt: np.ndarray,
             max_dt: float = ASSOC_MAX_DT) -> tuple[float, int]:
    """ATE RMSE in metres (TUM association, rigid alignment without scale) and the number of matched poses."""
    pairs = associate(t_est, t_gt, max_dt)
    if len(pairs) < 3:
        raise ValueError("only %d estimated poses match the ground truth within %.3f s" % (len(pairs), max_dt))
    e = np.array([poses_est[i][:3, 3] for i, _ in pairs])
    g = np.array([poses_gt[j][:3, 3] for _, j in pairs])
    R, t = align_rigid(e, g)
    err = (e @ R.T + t) - g
    return float(np.sqrt(np.mean(np.sum(err * err, axis=1)))), len(pairs)


# --------------------------------------------------------------------------- the peer

def open3d_odometry(sequence_dir: str, interval: int = 1, max_frames: int | None = None,
                    depth_trunc: float = DEFAULT_DEPTH_TRUNC, return_failures: bool = False, verbose: bool = False):
    """Open3D frame-to-frame RGB-D odometry on every ``interval``-th associated frame.

    ``max_frames`` caps the associated frames considered *before* subsampling (so the same time span
    is covered at every interval).  Returns ``(timestamps[N], poses[N,4,4] camera-to-world,
    ms_per_call)``; with ``return_failures=True`` also the number of calls that returned success=False.
    """
    import open3d as o3d

    odo = o3d.pipelines.odometry
    (fx, fy, cx, cy), w, h, depth_scale = sequence_camera(sequence_dir)
    intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, fx, fy, cx, cy)
    frames = associated_frames(sequence_dir)
    if max_frames is not None:
        frames = frames[:max_frames]
    frames = frames[::max(1, int(interval))]
    if not frames:
        raise ValueError("no associated RGB-D frames in %s" % sequence_dir)

    def load(rgb_path: str, depth_path: str):
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.io.read_image(rgb_path), o3d.io.read_image(depth_path),
            depth_scale=depth_scale, depth_trunc=depth_trunc, convert_rgb_to_intensity=True)

    gt_path = os.path.join(sequence_dir, "groundtruth.txt")
    start = None
    if os.path.exists(gt_path):
        t_gt, poses_gt = read_trajectory(gt_path)
        start = interpolate_pose(t_gt, poses_gt, frames[0][0])
    pose = np.eye(4) if start is None else start

    jacobian = odo.RGBDOdometryJacobianFromHybridTerm()
    option = odo.OdometryOption()
    timestamps, poses, ms, failures = [frames[0][0]], [pose.copy()], [], 0
    prev = load(frames[0][1], frames[0][2])
    for k, (t, rgb_path, depth_path) in enumerate(frames[1:], 1):
        cur = load(rgb_path, depth_path)
        t0 = time.perf_counter()
        # source = current, target = previous: T maps camera-k points into camera k-1 (T_{k-1 <- k}).
        success, T, _ = odo.compute_rgbd_odometry(cur, prev, intrinsic, np.identity(4), jacobian, option)
        ms.append(1000.0 * (time.perf_counter() - t0))
        if not success:
            failures += 1
            T = np.identity(4)
        pose = pose @ np.asarray(T)
        timestamps.append(t)
        poses.append(pose.copy())
        prev = cur
        if verbose and k % 50 == 0:
            print("  frame %d/%d  %.0f ms/call (median)  %d failures" % (
                k, len(frames) - 1, statistics.median(ms), failures), file=sys.stderr, flush=True)
    out = (np.array(timestamps), np.stack(poses), ms)
    return out + (failures,) if return_failures else out


ICP_VOXEL = 0.005  # m: both clouds thinned to one point per 5-mm voxel
ICP_STAGES = (0.05, 0.02)  # m: correspondence distances, coarse then fine
JUDGE_DISTANCE = 0.05  # m: correspondences the residual is taken over
INLIER_DISTANCE = 0.02  # m: a point this close to the other surface fits it


def open3d_depth_icp(sequence_dir: str, depth_trunc: float = DEFAULT_DEPTH_TRUNC,
                     judge: dict[str, np.ndarray] | None = None) -> dict:
    """Point-to-plane ICP of the second associated frame's depth onto the first's, from the
    identity: the pose of camera 2 in camera 1 (``icp``), and for it and each pose in ``judge``
    the median point-to-plane distance (mm) of the points with a neighbour within JUDGE_DISTANCE
    and the share of all points within INLIER_DISTANCE of the other surface."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    (fx, fy, cx, cy), w, h, depth_scale = sequence_camera(sequence_dir)
    intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, fx, fy, cx, cy)
    frames = associated_frames(sequence_dir)[:2]
    if len(frames) < 2:
        raise ValueError("--icp needs two associated RGB-D frames in %s" % sequence_dir)
    clouds = []
    for _, _, depth_path in frames:
        cloud = o3d.geometry.PointCloud.create_from_depth_image(
            o3d.io.read_image(depth_path), intrinsic, depth_scale=depth_scale, depth_trunc=depth_trunc)
        cloud = cloud.voxel_down_sample(ICP_VOXEL)
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.03, max_nn=30))
        clouds.append(cloud)
    target, source = clouds  # camera 2's points into camera 1: T is camera 2's pose in camera 1
    pose = np.identity(4)
    for distance in ICP_STAGES:
        pose = reg.registration_icp(source, target, distance, pose,
                                    reg.TransformationEstimationPointToPlane()).transformation
    normals = np.asarray(target.normals)
    target_points, source_points = np.asarray(target.points), np.asarray(source.points)

    def residual(candidate: np.ndarray) -> dict:
        # The median over (nearly) every point: a mean over the points that fit would favour a pose
        # that fits fewer of them.
        pairs = np.asarray(reg.evaluate_registration(source, target, JUDGE_DISTANCE, candidate).correspondence_set)
        moved = source_points[pairs[:, 0]] @ candidate[:3, :3].T + candidate[:3, 3]
        along = np.abs(((moved - target_points[pairs[:, 1]]) * normals[pairs[:, 1]]).sum(axis=1))
        return {"median_mm": round(1000.0 * float(np.median(along)), 3),
                "fitting": round(float(np.mean(along <= INLIER_DISTANCE) * len(pairs) / len(source_points)), 4)}

    poses = {"icp": np.asarray(pose), **(judge or {})}
    return {"icp": np.asarray(pose).tolist(), "residuals": {name: residual(np.asarray(p)) for name, p in poses.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sequence", help="TUM-format sequence folder (rgb.txt, depth.txt, groundtruth.txt)")
    parser.add_argument("--interval", type=int, default=1, help="use every N-th associated frame (default 1)")
    parser.add_argument("--max-frames", type=int, default=None, help="cap on associated frames before subsampling")
    parser.add_argument("--depth-trunc", type=float, default=DEFAULT_DEPTH_TRUNC, help="metres (default 4.5)")
    parser.add_argument("--traj-out", default=None, help="write the estimated trajectory in TUM format")
    parser.add_argument("--json", action="store_true", help="print one JSON line instead of text")
    parser.add_argument("-v", "--verbose", action="store_true", help="progress every 50 frames on stderr")
    parser.add_argument("--icp", action="store_true", help="depth-only point-to-plane ICP of the first two frames "
                        "instead of odometry (prints JSON)")
    parser.add_argument("--judge", default=None, help="with --icp: JSON file {name: 4x4 pose of camera 2 in "
                        "camera 1} whose depth residuals are reported too")
    a = parser.parse_args()
    if a.icp:
        judge = None
        if a.judge:
            with open(a.judge) as f:
                judge = {}
                for name, pose in json.load(f).items():
                    try:
                        judge[name] = np.asarray(pose, dtype=float).reshape(4, 4)
                    except ValueError:
                        parser.error(f"--judge {a.judge}: {name!r} is not a 4x4 pose")
        print(json.dumps(open3d_depth_icp(a.sequence, a.depth_trunc, judge)))
        return

    t, poses, ms, failures = open3d_odometry(a.sequence, a.interval, a.max_frames, depth_trunc=a.depth_trunc,
                                             return_failures=True, verbose=a.verbose)
    if a.traj_out:
        write_trajectory(a.traj_out, t, poses)
    result = dict(sequence=os.path.basename(os.path.normpath(a.sequence)), interval=a.interval, frames=len(t),
                  calls=len(ms), failures=failures,
                  ms_per_call_median=round(statistics.median(ms), 1) if ms else None)
    gt_path = os.path.join(a.sequence, "groundtruth.txt")
    if os.path.exists(gt_path):
        t_gt, poses_gt = read_trajectory(gt_path)
        rmse, matched = ate_rmse(t, poses, t_gt, poses_gt)
        result.update(ate_rmse_cm=round(100.0 * rmse, 2), matched=matched)
    if a.json:
        print(json.dumps(result))
        return
    print("%s  interval %d: %d frames, %d odometry calls" % (result["sequence"], a.interval, len(t), len(ms)))
    if "ate_rmse_cm" in result:
        print("ATE RMSE: %.2f cm (%d poses matched)" % (result["ate_rmse_cm"], result["matched"]))
    print("failures (success=False): %d" % failures)
    if ms:
        print("median ms per call: %.1f" % result["ms_per_call_median"])


if __name__ == "__main__":
    main()
