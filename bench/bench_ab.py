"""Two checkouts' offline tracking time a frame, compared in turns (A/B on a drifting machine).

    python bench/bench_ab.py CHECKOUT_A CHECKOUT_B SEQUENCE_DIR [--frames 300] [--turn 10]
                             [--profile feature_metric] [--serial]

This VM's speed drifts by up to half within minutes, so two runs a minute apart differ by more
than most changes do (40-s live runs of the same code: up to 15 %). Here one worker process per
checkout loads the TUM-format sequence and a Slam of its own, and the two take turns on the
same ``--turn`` frames, swapping who goes first each turn: a speed swing hits both alike. The
report gives each checkout's wall and CPU time a frame, its ATE, and B's time over A's in total
and as the median (and quartiles) of the per-turn ratios; a checkout compared with itself gives
1.00 +- a few per cent. ``--serial`` runs each worker on one thread, as the live tracker's
stages do (OpenCV on the calling thread, side jobs inline): there matching and verification
cost about twice their offline time.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

_WORKER = r"""
import json, sys, time
from pathlib import Path
sys.path.insert(0, sys.argv[1])
try:  # as the CLI runs: freed buffers kept for reuse (checkouts before hero_slam_core.heap: not)
    from hero_slam_core.heap import keep_freed_buffers
    keep_freed_buffers()
except ImportError:
    pass
from hero_slam_core.cli import build_config
from hero_slam_core.datasets import open_dataset
from hero_slam_core.evaluation import ate
from hero_slam_core.slam import Slam
if sys.argv[5] == "serial":  # as the live tracker's stages work: OpenCV and side jobs on this thread
    from hero_slam_core.parallel import opencv_on_calling_threads, run_inline_on_this_thread
    opencv_on_calling_threads()
    run_inline_on_this_thread()
sequence = open_dataset("tum", Path(sys.argv[2]), interval=1, end=int(sys.argv[3]))
frames = [sequence[i] for i in range(len(sequence))]
slam = Slam(build_config("tum", [], None, False, profile=sys.argv[4]), sequence.camera)
slam.process(frames[0], initial_pose=frames[0].gt_pose)
print(json.dumps({"frames": len(frames)}), flush=True)
for line in sys.stdin:
    words = line.split()
    if words[0] == "run":
        first, end = int(words[1]), int(words[2])
        wall, cpu = time.perf_counter(), time.process_time()
        for frame in frames[first:end]:
            slam.process(frame)
        print(json.dumps([time.perf_counter() - wall, time.process_time() - cpu]), flush=True)
    else:
        slam.finish()
        stamps, poses = slam.trajectory()
        gt = sequence.gt_trajectory
        print(json.dumps(100 * ate(gt[0], gt[1], stamps, poses).rmse), flush=True)
        break
"""


def _reply(worker: subprocess.Popen, name: Path):
    line = worker.stdout.readline()
    if not line:
        worker.wait()
        sys.exit(f"bench_ab: the worker for {name} ended without an answer (exit {worker.returncode}); "
                 "its error is above")
    return json.loads(line)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("a", type=Path, help="checkout A (a folder holding hero_slam_core)")
    parser.add_argument("b", type=Path, help="checkout B")
    parser.add_argument("sequence", type=Path, help="TUM-format RGB-D sequence with ground truth")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--turn", type=int, default=10, help="frames each checkout processes per turn")
    parser.add_argument("--profile", default="feature_metric")
    parser.add_argument("--serial", action="store_true",
                        help="each worker on one thread, as a live tracker's stages run (OpenCV on the calling "
                             "thread, side jobs inline): the work a frame costs there, not the offline wall time")
    args = parser.parse_args()
    for checkout in (args.a, args.b):
        if not (checkout / "hero_slam_core" / "__init__.py").is_file():
            parser.error(f"{checkout} is not a checkout of this project (no hero_slam_core package in it)")
    if not args.sequence.is_dir():
        parser.error(f"sequence folder not found: {args.sequence}")
    if args.frames < 2 or args.turn < 1:
        parser.error(f"--frames must be at least 2 and --turn at least 1, got {args.frames} and {args.turn}")
    checkouts = {"A": args.a.resolve(), "B": args.b.resolve()}  # the same folder twice: its noise level
    workers = {label: subprocess.Popen(
        [sys.executable, "-c", _WORKER, str(checkout), str(args.sequence), str(args.frames), args.profile,
         "serial" if args.serial else "default"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) for label, checkout in checkouts.items()}
    frames = min(_reply(worker, checkouts[label])["frames"] for label, worker in workers.items())
    wall = {label: [] for label in checkouts}
    cpu = {label: [] for label in checkouts}
    for turn, first in enumerate(range(1, frames, args.turn)):
        for label in ("A", "B") if turn % 2 == 0 else ("B", "A"):
            workers[label].stdin.write(f"run {first} {min(first + args.turn, frames)}\n")
            workers[label].stdin.flush()
            seconds, cpu_seconds = _reply(workers[label], checkouts[label])
            wall[label].append(seconds)
            cpu[label].append(cpu_seconds)
    ates = {}
    for label, worker in workers.items():
        worker.stdin.write("end\n")
        worker.stdin.flush()
        ates[label] = _reply(worker, checkouts[label])
        worker.wait()
    timed = frames - 1
    print(f"{args.profile}, {args.sequence.name}, {frames} frames in turns of {args.turn}"
          + (", each worker on one thread (--serial)" if args.serial else ""))
    for label, checkout in checkouts.items():
        print(f"  {label} {checkout}: wall {1000 * sum(wall[label]) / timed:.2f} ms a frame, "
              f"CPU {1000 * sum(cpu[label]) / timed:.2f} ms a frame, ATE {ates[label]:.4f} cm")
    ratios = [b / a for a, b in zip(wall["A"], wall["B"])]
    low, median, high = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else ratios * 3
    print(f"  B/A wall: {sum(wall['B']) / sum(wall['A']):.3f} in total, per turn median {median:.3f} "
          f"(quartiles {low:.3f}-{high:.3f}); CPU {sum(cpu['B']) / sum(cpu['A']):.3f}")


if __name__ == "__main__":
    main()
