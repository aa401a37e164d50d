"""rosbag2 benchmark: conversion throughput and size per frame (sqlite3, mcap; 16UC1, 32FC1),
reading throughput (hero-slam run --dataset bag's reader) and replay timing accuracy at 1x.

    python bench/bench_bags.py SEQUENCE_DIR [--kind tum] [--frames 300] [--scratch DIR]

Replay timing: the replay node plays the converted bag at 1x into a recorder in another
process (best-effort camera topics, as a camera driver offers them); the error of a message is
its arrival time minus the bag's timing (first message aligned), and the player's own lateness
(publish time minus schedule) is reported beside it.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hero_slam_core.bags.convert import convert_sequence
from hero_slam_core.bags.sequence import BagSequence
from hero_slam_core.datasets import open_dataset

RECORDER = r'''
import sys, time, json, rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image
rclpy.init()
node = Node("bench_recorder")
got = []
qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT if sys.argv[2] == "recorded"
                 else ReliabilityPolicy.RELIABLE)
node.create_subscription(Image, "/camera/color/image_raw", lambda m: got.append(
    (time.monotonic(), m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)), qos)
# The other two topics as a tracker takes them (the player waits for a subscriber on each).
node.create_subscription(Image, "/camera/depth/image_raw", lambda m: None, qos)
node.create_subscription(CameraInfo, "/camera/color/camera_info", lambda m: None, qos)
print("ready", flush=True)
end = time.monotonic() + float(sys.argv[1])
while time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.01)
print(json.dumps(got), flush=True)
'''


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sequence", type=Path)
    parser.add_argument("--kind", default="tum")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--scratch", type=Path, default=None, help="where the bags go (default: a temp folder)")
    args = parser.parse_args()
    scratch = Path(tempfile.mkdtemp(prefix="bench_bags_", dir=args.scratch))
    sequence = open_dataset(args.kind, args.sequence, end=args.frames)
    width, height = sequence.camera.width, sequence.camera.height
    print(f"{args.sequence.name}: {len(sequence)} frames, {width}x{height}")
    print(f"{'storage':<8} {'depth':<6} {'convert fps':>11} {'MB/frame':>9} {'read fps':>9}")
    try:
        for storage in ("sqlite3", "mcap"):
            for encoding in ("16UC1", "32FC1"):
                out = scratch / f"{storage}_{encoding}"
                summary = convert_sequence(sequence, out, storage=storage, depth_encoding=encoding, progress=False,
                                           source={"dataset": args.kind})
                start = time.perf_counter()
                count = sum(1 for _ in BagSequence(out))
                read_fps = count / (time.perf_counter() - start)
                print(f"{storage:<8} {encoding:<6} {summary.frames / summary.seconds:>11.1f} "
                      f"{summary.size_bytes / summary.frames / 1e6:>9.2f} {read_fps:>9.1f}", flush=True)
        for qos in ("recorded", "reliable"):
            replay_timing(scratch / "sqlite3_16UC1", sequence, qos)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def replay_timing(bag: Path, sequence, qos: str) -> None:
    import json

    duration = float(sequence.timestamps[-1] - sequence.timestamps[0])
    env = dict(os.environ, ROS_DOMAIN_ID=str(40 + os.getpid() % 50), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    recorder = subprocess.Popen([sys.executable, "-c", RECORDER, str(duration + 8), qos], env=env,
                                stdout=subprocess.PIPE, text=True)
    assert recorder.stdout.readline().strip() == "ready"
    player = subprocess.run([sys.executable, "-m", "hero_slam_ros.replay", "--ros-args", "-p", f"bag:={bag}",
                             "-p", "wait_for_subscribers:=true", "-p", "delay:=0.5",
                             "-p", "topics:=[/camera/color/image_raw,/camera/depth/image_raw,"
                             "/camera/color/camera_info]", "-p", f"qos:={qos}"], env=env, capture_output=True,
                            text=True)
    got = json.loads(recorder.communicate()[0].strip().splitlines()[-1])
    arrival = np.array([t for t, _ in got])
    stamps = np.array([s for _, s in got]) / 1e9
    offset = arrival - stamps
    jitter_ms = 1000 * np.abs(offset - np.median(offset))  # the bag's relative timing, transport delay removed
    first = int(np.searchsorted(sequence.timestamps, stamps[0] - 1e-6))
    done = [line for line in player.stderr.splitlines() if "done:" in line]
    kind = "best-effort" if qos == "recorded" else "reliable"
    print(f"replay at 1x, qos {qos} (sqlite3, 640x480 colour + depth + camera_info): {len(got)} of {len(sequence)} "
          f"colour frames received by a {kind} subscriber (first: frame {first}), player exit {player.returncode}")
    print(f"  arrival vs bag timing (median transport delay removed): median {np.median(jitter_ms):.2f} ms, "
          f"p90 {np.percentile(jitter_ms, 90):.2f} ms, max {jitter_ms.max():.2f} ms; "
          f"drift first -> last: {1000 * (offset[-1] - offset[0]):+.2f} ms over {duration:.1f} s")
    print("  player: " + (done[0].split("]: ", 1)[-1] if done else "(no summary)"))


if __name__ == "__main__":
    main()
