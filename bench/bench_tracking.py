"""Tracking benchmark: HERO's profiles at frame intervals 1, 5, 10 next to Open3D's RGB-D odometry.

    python bench/bench_tracking.py SEQUENCE_DIR [SEQUENCE_DIR ...] [--intervals 1 5 10]
        [--profiles hybrid feature_metric rendering] [--max-frames N] [--peer-python PYTHON]
        [--pairs] [--json FILE] [--jpeg-quality Q]

SEQUENCE_DIRs are TUM-format folders, e.g. the semireal dev presets (../shared/tools/semireal).
For each sequence and interval every profile runs through :class:`Slam` exactly as
``hero-slam run --dataset tum --interval i --profile P`` does (the ``cpu`` budget on a CPU); the
first frame takes its ground-truth pose. Reported: ATE RMSE (cm, TUM association + Horn
alignment), FAILED (the paper's rule: ATE above 30 cm), frame states, and the
median milliseconds per frame of tracking (front-end included) and of the whole ``process``
call (mapping included). Open3D's ``compute_rgbd_odometry`` (bench/peer_open3d.py) runs on the
same associated frames with the interpreter given by ``--peer-python`` (open3d need not be in
this environment). ``--pairs`` adds the relative-pose error on the real frame pairs (with ``--peer-python`` also
Open3D's, and a check of each pair's ground truth on the depth alone: Open3D's point-to-plane ICP
and the depth residual left by the ground truth and by each estimate). ``--jpeg-quality`` first
sends every colour image through JPEG (what image_transport's compressed topics deliver), for our
profiles and the pairs' peer.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from hero_slam_core.cli import build_config
from hero_slam_core.datasets import open_dataset
from hero_slam_core.evaluation import ate
from hero_slam_core.io.message_fields import compressed_colour_fields, compressed_to_rgb
from hero_slam_core.slam import Slam

HERE = Path(__file__).resolve().parent


def through_jpeg(frame, quality: int | None):
    """The frame as a compressed image stream delivers it: its colour JPEG-coded at ``quality``
    and decoded, with the transport's own functions (None: as it is)."""
    if quality is None:
        return frame
    fields = compressed_colour_fields(frame.color, "jpeg", quality)
    return replace(frame, color=compressed_to_rgb(SimpleNamespace(**fields)))


def run_profile(path: Path, interval: int, profile: str, max_frames: int | None, jpeg_quality: int | None = None
                ) -> dict:
    cfg = build_config("tum", [], None, False, profile=profile)
    sequence = open_dataset("tum", path, interval=interval, end=None if max_frames is None else max_frames * interval)
    slam = Slam(cfg, sequence.camera)
    states: dict[str, int] = {}
    process_ms = []
    for i in range(len(sequence)):
        frame = through_jpeg(sequence[i], jpeg_quality)
        start = time.perf_counter()
        result = slam.process(frame, initial_pose=frame.gt_pose if i == 0 else None)
        if i > 0:
            process_ms.append(1000 * (time.perf_counter() - start))
        states[result.state] = states.get(result.state, 0) + 1
    slam.finish()
    stamps, poses = slam.trajectory()
    gt = sequence.gt_trajectory
    result = ate(gt[0], gt[1], stamps, poses)
    return {
        "ate_cm": 100 * result.rmse, "failed": bool(result.failed), "frames": len(sequence), "states": states,
        "track_ms": float(np.median(slam.timings["track_ms"].values)), "process_ms": statistics.median(process_ms),
        "first_timestamp": float(stamps[0]),
    }


def run_peer(python: str, path: Path, interval: int, max_frames: int | None) -> dict | None:
    args = [str(path), "--interval", str(interval), "--json"]
    if max_frames is not None:
        args += ["--max-frames", str(max_frames * interval)]  # its cap counts frames before the interval
    out = run_peer_script(python, *args)
    if out is None:
        return None
    row = json.loads(out.strip().splitlines()[-1])
    return {"ate_cm": row["ate_rmse_cm"], "failed": row["ate_rmse_cm"] > 30.0, "frames": row["frames"],
            "failures": row["failures"], "track_ms": row["ms_per_call_median"]}


def pose_difference(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Translation (cm) and rotation angle (degrees) of a^-1 b."""
    error = np.linalg.inv(a) @ b
    angle = np.degrees(np.arccos(np.clip((np.trace(error[:3, :3]) - 1) / 2, -1, 1)))
    return 100 * float(np.linalg.norm(error[:3, 3])), float(angle)


def write_pair_folder(root: Path, ref, cur) -> None:
    """The two (undistorted) frames as a two-frame TUM-format folder for bench/peer_open3d.py."""
    (root / "rgb").mkdir()
    (root / "depth").mkdir()
    for index, frame in enumerate((ref, cur)):
        colour = np.clip(frame.color * 255 + 0.5, 0, 255).astype(np.uint8)
        cv2.imwrite(str(root / "rgb" / f"{index}.png"), cv2.cvtColor(colour, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / "depth" / f"{index}.png"), np.clip(frame.depth * 5000 + 0.5, 0, 65535).astype(np.uint16))
    for kind in ("rgb", "depth"):
        (root / f"{kind}.txt").write_text("".join(f"{i}.0 {kind}/{i}.png\n" for i in range(2)))
    camera = ref.camera
    (root / "semireal_meta.json").write_text(json.dumps({"intrinsics": {
        "fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy, "w": camera.width,
        "h": camera.height, "depth_scale": 5000.0}}))


def run_peer_script(python: str, *args: str) -> str | None:
    """bench/peer_open3d.py's standard output, or None (its last error line printed)."""
    done = subprocess.run([python, str(HERE / "peer_open3d.py"), *args], capture_output=True, text=True)
    if done.returncode != 0:
        print(f"  open3d peer failed: {done.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
        return None
    return done.stdout


def peer_relative_pose(python: str, folder: Path) -> np.ndarray | None:
    """Open3D's odometry pose of the pair folder's second camera in its first (the chain starts at
    the identity there: no ground truth in the folder)."""
    if run_peer_script(python, str(folder), "--json", "--traj-out", str(folder / "peer.txt")) is None:
        return None
    row = np.loadtxt(folder / "peer.txt")[1]
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat(row[4:8]).as_matrix()
    pose[:3, 3] = row[1:4]
    return pose


def peer_depth_check(python: str, folder: Path, judge: dict[str, np.ndarray]) -> dict | None:
    """Open3D's depth-only ICP of the pair and the depth residual left by each pose in ``judge``."""
    (folder / "judge.json").write_text(json.dumps({name: pose.tolist() for name, pose in judge.items()}))
    out = run_peer_script(python, str(folder), "--icp", "--judge", str(folder / "judge.json"))
    return None if out is None else json.loads(out)


def image_shifts(ref, cur) -> tuple[float, float]:
    """How far (pixels) the second frame's grey level and its depth image moved from the first's, by
    phase correlation (depth holes filled with the median depth): in one RGB-D frame pair both move
    alike, unless colour and depth were not captured at the same instants."""
    def grey(frame):
        return cv2.cvtColor(frame.color.astype(np.float32), cv2.COLOR_RGB2GRAY)

    def depth(frame):
        filled = frame.depth.astype(np.float32).copy()
        filled[filled <= 0] = np.median(filled[filled > 0])
        return filled

    shifts = [cv2.phaseCorrelate(image(ref), image(cur))[0] for image in (grey, depth)]
    return tuple(float(np.hypot(*shift)) for shift in shifts)


def relative_pose_errors(profiles: list[str], peer_python: str | None = None, jpeg_quality: int | None = None) -> dict:
    """Relative-pose error (cm, degrees) of each profile on the real pairs (first frame at ground
    truth); with a peer interpreter also Open3D's odometry, how far each profile's pose is from
    Open3D's (two independent estimates that agree, and both miss the ground truth, question the
    ground truth), and a check of the ground truth on the depth alone: Open3D's point-to-plane
    ICP, and the depth residual each pose leaves (ground truth, ICP, odometry, profiles). Always:
    how far the colour and the depth images moved between the two frames."""
    sys.path.insert(0, str(HERE.parent / "test"))
    from realpairs import PAIR_IDS, load_pair

    out = {}
    for pair_id in PAIR_IDS:
        ref, cur = (through_jpeg(frame, jpeg_quality) for frame in load_pair(pair_id))
        truth = np.linalg.inv(ref.gt_pose) @ cur.gt_pose
        out[f"image-shift/{pair_id}"] = shifts = image_shifts(ref, cur)
        print(f"  pair {pair_id:12s} image shift: colour {shifts[0]:.2f} px, depth {shifts[1]:.2f} px", flush=True)
        with tempfile.TemporaryDirectory() as name:
            folder = Path(name)
            write_pair_folder(folder, ref, cur)
            peer = peer_relative_pose(peer_python, folder) if peer_python else None
            if peer is not None:
                out[f"open3d/{pair_id}"] = pose_difference(truth, peer)
                print(f"  pair {pair_id:12s} {'open3d':15s} {out[f'open3d/{pair_id}'][0]:6.2f} cm "
                      f"{out[f'open3d/{pair_id}'][1]:5.2f} deg", flush=True)
            judge = {"ground truth": truth, **({"open3d": peer} if peer is not None else {})}
            for profile in profiles:
                cfg = build_config("tum", [], None, False, profile=profile)
                slam = Slam(cfg, ref.camera)
                slam.process(ref, initial_pose=ref.gt_pose)
                pose = judge[profile] = np.linalg.inv(ref.gt_pose) @ slam.process(cur).pose
                out[f"{profile}/{pair_id}"] = pose_difference(truth, pose)
                line = f"  pair {pair_id:12s} {profile:15s} {out[f'{profile}/{pair_id}'][0]:6.2f} cm " \
                       f"{out[f'{profile}/{pair_id}'][1]:5.2f} deg"
                if peer is not None:
                    out[f"{profile}-vs-open3d/{pair_id}"] = pose_difference(peer, pose)
                    line += " (%.2f cm, %.2f deg from open3d's)" % out[f"{profile}-vs-open3d/{pair_id}"]
                print(line, flush=True)
            check = peer_depth_check(peer_python, folder, judge) if peer_python else None
        if check is not None:
            icp = np.asarray(check["icp"])
            out[f"depth-icp/{pair_id}"] = pose_difference(truth, icp)
            out[f"depth-residual/{pair_id}"] = check["residuals"]
            print(f"  pair {pair_id:12s} {'depth ICP':15s} {out[f'depth-icp/{pair_id}'][0]:6.2f} cm "
                  f"{out[f'depth-icp/{pair_id}'][1]:5.2f} deg (open3d point-to-plane, depth only)", flush=True)
            print(f"  pair {pair_id:12s} depth residual, median mm (share within 2 cm): " + ", ".join(
                f"{name} {r['median_mm']:.2f} ({r['fitting']:.3f})" for name, r in check["residuals"].items()), flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sequences", type=Path, nargs="*")
    parser.add_argument("--intervals", type=int, nargs="+", default=[1, 5, 10])
    parser.add_argument("--profiles", nargs="+", default=["hybrid", "feature_metric", "rendering"])
    parser.add_argument("--max-frames", type=int, default=None, help="frames per run (after the interval)")
    parser.add_argument("--peer-python", default=None, help="interpreter with open3d for the peer (omit to skip)")
    parser.add_argument("--pairs", action="store_true", help="also the relative pose on the real frame pairs")
    parser.add_argument("--json", type=Path, default=None, help="write all results here")
    parser.add_argument("--jpeg-quality", type=int, default=None, metavar="Q",
                        help="colour through JPEG at quality Q first, as image_transport's compressed topics carry it")
    args = parser.parse_args()

    results: dict = {"runs": {}}
    for path in args.sequences:
        for interval in args.intervals:
            systems = list(args.profiles) + (["open3d"] if args.peer_python else [])
            for system in systems:
                if system == "open3d":
                    row = run_peer(args.peer_python, path, interval, args.max_frames)
                else:
                    row = run_profile(path, interval, system, args.max_frames, args.jpeg_quality)
                if row is None:
                    continue
                results["runs"][f"{path.name}/i{interval}/{system}"] = row
                print(f"{path.name:45s} i={interval:<3d} {system:15s} ATE {row['ate_cm']:7.3f} cm  "
                      f"FAILED {'yes' if row['failed'] else 'no ':3s}  frames {row['frames']:4d}  "
                      f"track {row['track_ms']:7.1f} ms/frame  {row.get('states', '')}", flush=True)
    if args.pairs:
        results["pairs"] = relative_pose_errors(args.profiles, args.peer_python, args.jpeg_quality)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
