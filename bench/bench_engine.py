"""Engine benchmark: per-iteration tracking/mapping cost, end-to-end fps, accuracy, peak memory.

    python bench/bench_engine.py [--frames 60] [--device cpu] [--repeats 10] [--out DIR]

Generates the demo sequence (or reuses it in --out), times one tracking and one mapping
iteration at the configured ray/sample budgets of the ``cpu`` profile and of the full TUM
configuration, then runs the whole ``cpu`` profile on the sequence as ``hero-slam demo`` does.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from hero_slam_core.config import config_path, load_config
from hero_slam_core.datasets import open_dataset
from hero_slam_core.datasets.synthetic import ensure_sequence
from hero_slam_core.evaluation import mesh_metrics, visible_mask
from hero_slam_core.frames import DeviceFrame
from hero_slam_core.io import read_mesh
from hero_slam_core.runner import run_sequence
from hero_slam_core.slam import Slam
from hero_slam_core.tracking.terms import TrackingContext


def time_iterations(config_files: list[Path], seq, device: str, repeats: int) -> tuple[float, float, int, int]:
    """Median ms of one tracking iteration and one bundle-adjustment iteration."""
    cfg = load_config(config_files, {"device": device})
    cfg.mapping.first_frame_iterations = 2
    slam = Slam(cfg, seq.camera, bounds=seq.scene_bounds)
    first = seq[0]
    slam.process(first, initial_pose=first.gt_pose)
    frame = DeviceFrame.from_frame(seq[1], slam.device)
    pose = torch.as_tensor(seq[1].gt_pose, dtype=torch.float32, device=slam.device)
    cfg.tracking.iterations = 1
    cfg.mapping.iterations = 1
    track, mapping = [], []
    for i in range(repeats + 2):
        start = time.perf_counter()
        slam.tracker.track(frame, [pose], TrackingContext())
        track.append(time.perf_counter() - start)
        start = time.perf_counter()
        slam.mapper.bundle_adjust(frame, pose)
        mapping.append(time.perf_counter() - start)
    rays = cfg.mapping.n_rays + cfg.mapping.current_frame_rays
    samples = cfg.render.n_uniform + cfg.render.n_near_surface
    return 1000 * statistics.median(track[2:]), 1000 * statistics.median(mapping[2:]), rays, samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="hero_bench_"))
    data = ensure_sequence(out / "sequence", n_frames=args.frames)
    seq = open_dataset("synthetic", data)
    print(f"device {args.device}, torch {torch.__version__}, {torch.get_num_threads()} threads; "
          f"sequence {seq.camera.width}x{seq.camera.height}, {len(seq)} frames")

    cfg = load_config([config_path("synthetic"), config_path("cpu")], {"device": args.device})
    start = time.perf_counter()
    summary = run_sequence(seq, cfg, out / "result", bounds=seq.scene_bounds, progress=False)
    wall = time.perf_counter() - start
    timings = summary.metrics["timings"]
    steady = (timings["total_s"] - timings["initialisation_s"]) / max(1, len(seq) - 1)
    frames = [seq[i] for i in range(0, len(seq), 5)]
    poses = np.stack([f.gt_pose for f in frames])
    depths = [f.depth for f in frames]
    mesh = mesh_metrics(read_mesh(out / "result" / "mesh.ply"), read_mesh(seq.mesh_path), n_points=100_000,
                        visibility=lambda p: visible_mask(p, poses, seq.camera, depths, tolerance=0.05))
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print("\nend to end, cpu profile (as `hero-slam demo`):")
    print(f"  fps of the run (metrics.json, first-frame fit included): {summary.fps:.2f}")
    print(f"  fps of the wall time, writing the mesh and outputs too:  {len(seq) / wall:.2f}  ({wall:.1f} s)")
    print(f"  fps after initialisation (track + map):    {1 / steady:.2f}")
    print(f"  tracking per frame: median {timings['tracking']['median_ms']:.0f} ms; "
          f"mapping per call: median {timings['mapping']['median_ms']:.0f} ms")
    print(f"  ATE RMSE: {summary.ate_rmse_cm:.3f} cm; states {summary.metrics['states']}")
    print(f"  mesh: accuracy {100 * mesh.accuracy:.2f} cm, completion {100 * mesh.completion:.2f} cm, "
          f"completion ratio (<5 cm) {100 * mesh.completion_ratio:.1f} %")
    print(f"  first-frame initialisation: {timings['initialisation_s']:.1f} s")
    print(f"  peak resident memory of the run: {peak_mb:.0f} MB")

    profiles = {
        "cpu profile": [config_path("synthetic"), config_path("cpu")],
        "full (TUM budget)": [config_path("tum")],
    }
    print(f"\n{'budget':<20} {'track px x samples':>19} {'ms/track iter':>14} {'BA rays x samples':>18} {'ms/BA iter':>11}")
    for name, files in profiles.items():
        cfg = load_config(files)
        track_ms, map_ms, rays, samples = time_iterations(files, seq, args.device, args.repeats)
        print(f"{name:<20} {cfg.tracking.n_pixels:>10} x {samples:<6} {track_ms:>14.1f} {rays:>10} x {samples:<5} {map_ms:>11.1f}")


if __name__ == "__main__":
    main()
