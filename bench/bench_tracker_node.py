"""Live tracker benchmark: latency, sustained rate, drops and memory of the ``tracker`` node
(or of the ``slam`` executable, whose tracker runs the hybrid profile and maps in-process).

    python bench/bench_tracker_node.py SEQUENCE_DIR [--seconds 60] [--rate 30] [--jitter-ms 0]
                                       [--node tracker|slam] [--warmup 5]
                                       [--with-mapper [--mapper-nice N] [--mapper-session]]
                                       [--gauge-frames 150]

A feeder publishes a TUM-format sequence's 640x480 frames (``--upscale``: larger) at ``--rate`` Hz (played forwards,
then backwards, and so on: the camera never teleports, so long runs stay trackable), stamped
with the wall clock at publish time, into ``python -m hero_slam_ros.tracker`` (or ``.slam``) running as its
own process (as a user runs it, default profile, live mode: newest frame while busy). The
bench records every odometry message: latency = receive wall time - image stamp (publish time
to odometry delivery, synchronisation and transport included), the achieved odometry rate, the
frames the tracker dropped (input frames without odometry), and the tracker process's resident
memory every 5 s (flat = no unbounded queue), and what the node said on /diagnostics meanwhile
(statuses per level, the commonest problems). ``--jitter-ms`` offsets depth stamps from colour
stamps (unsynchronised cameras; the synchroniser then waits for the next colour frame).
``--watch-map`` subscribes the ``mesh`` and ``cloud`` topics from a process of its own, as RViz
does (the slam executable or the mapper then extracts and publishes them, which costs it CPU),
and reports how often each arrived.
``--with-mapper`` runs the mapper node beside the tracker as a third process, mapping the
tracker's keyframes (the tracker_mapper launch file's pair on one machine), at niceness
``--mapper-nice``; the report adds how many keyframes its saved map holds. ``--mapper-session``
starts it in a session of its own, as from a second terminal (Linux's autogroup scheduling then
weighs the two sessions alike, whatever the niceness of the processes inside).
The report also gives each of the node's threads (named: prepare, tracker, ...) its time on a
CPU and waiting for one per frame sent (/proc schedstat). Before and after the run, the offline
feature_metric pipeline is timed on the sequence's first ``--gauge-frames`` frames with nothing
else running (the tracking benchmark's figure): this VM's speed drifts by half within minutes,
so the report gives the latency as a ratio to that gauge too.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import rclpy
from bench_tracking import run_profile
from diagnostics_tally import DiagnosticsTally
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_msgs.msg import Header
from visualization_msgs.msg import MarkerArray

from hero_slam_core.datasets import open_dataset
from hero_slam_core.io import read_tum_trajectory
from hero_slam_core.io.message_fields import (
    compressed_colour_fields,
    compressed_depth_fields,
)
from hero_slam_ros.conversions import (
    camera_info,
    depth_image,
    ns_to_stamp,
    rgb_image,
    stamp_to_ns,
)
from hero_slam_ros.transport import use_large_image_transport


def thread_times(pid: int) -> dict[str, tuple[int, int]]:
    """Nanoseconds on a CPU and waiting for one (/proc/<pid>/task/*/schedstat), summed per thread
    name (the nodes name their threads: prepare, tracker, ...); empty where /proc has none."""
    totals: dict[str, tuple[int, int]] = {}
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            name = (task / "comm").read_text().strip()
            on_cpu, waiting = map(int, (task / "schedstat").read_text().split()[:2])
        except (OSError, ValueError):  # the thread ended meanwhile
            continue
        before = totals.get(name, (0, 0))
        totals[name] = (before[0] + on_cpu, before[1] + waiting)
    return totals


def thread_report(before: dict[str, tuple[int, int]], after: dict[str, tuple[int, int]], frames: int) -> str:
    """Per thread name, ms on a CPU and ms waiting for one per input frame, the busiest first
    (threads that started meanwhile count from zero, those that ended are left out)."""
    spent = {}
    for name, (on, wait) in after.items():
        on_before, wait_before = before.get(name, (0, 0))
        spent[name] = (on - on_before, wait - wait_before)
    busiest = sorted(spent.items(), key=lambda item: -item[1][0])[:5]
    return ", ".join(f"{name} {on / 1e6 / frames:.1f} (+{wait / 1e6 / frames:.1f} waiting)"
                     for name, (on, wait) in busiest)


def resident_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def watch_map(out: Path, seconds: float) -> None:
    """(a process of its own, as RViz is) Record when ``mesh`` and ``cloud`` arrive (monotonic
    clock, shared by the processes of one machine) for ``seconds``; write them to ``out`` as JSON.
    In the feeder's process, deserialising a 100k-face MarkerArray held its executor for about
    1.5 s: no frames were sent meanwhile and the odometry waited, which the bench measured as
    the tracker's latency; here the messages stay raw, so the watcher costs the CPU little."""
    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(True))  # the bench's Ctrl-C: its run is over
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)  # (rclpy's own would end a take midway)
    node = Node("bench_map_watcher")
    arrivals: dict[str, list[float]] = {"mesh": [], "cloud": []}
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    for name, kind in (("mesh", MarkerArray), ("cloud", PointCloud2)):
        # Raw bytes: Python takes seconds to decode a 100k-face MarkerArray, RViz (C++) does not.
        node.create_subscription(kind, name, lambda msg, name=name: arrivals[name].append(time.monotonic()), latched,
                                 raw=True)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    end = time.monotonic() + seconds
    while not stop and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.1)
    out.write_text(json.dumps(arrivals))
    node.destroy_node()
    rclpy.shutdown()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sequence", type=Path)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--rate", type=float, default=30.0)
    parser.add_argument("--frames", type=int, default=200, help="frames loaded and played back and forth")
    parser.add_argument("--jitter-ms", type=float, default=0.0)
    parser.add_argument("--upscale", type=float, default=1.0, help="publish the frames this many times larger "
                        "(colour bilinear, depth nearest, intrinsics with them): a high-resolution camera's cost")
    parser.add_argument("--image-transport", choices=("raw", "compressed"), default="raw",
                        help="compressed: JPEG colour (quality 95) and compressedDepth (--depth-codec) as "
                        "image_transport's publishers send them (encoded before the run, as a bag holds them); "
                        "the tracker subscribes those")
    parser.add_argument("--depth-codec", choices=("png", "rvl"), default="png")
    parser.add_argument("--node", choices=("tracker", "slam"), default="tracker")
    parser.add_argument("--default-transport", action="store_true",
                        help="Fast DDS defaults (0.5 MB shared memory) instead of config/fastdds_large_images.xml")
    parser.add_argument("--qos", choices=("reliable", "sensor_data"), default="sensor_data",
                        help="camera topics' QoS (sensor_data = best effort, as camera drivers publish)")
    parser.add_argument("--warmup", type=float, default=5.0, help="seconds streamed before measuring")
    parser.add_argument("--watch-map", action="store_true", help="subscribe mesh and cloud (latched), as RViz does")
    parser.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="a node parameter (repeatable), e.g. --param 'config_files:=[threads1.yaml]'")
    parser.add_argument("--node-env", action="append", default=[], metavar="NAME=VALUE",
                        help="an environment variable of the node's process only (repeatable), e.g. a glibc tunable")
    parser.add_argument("--with-mapper", action="store_true",
                        help="also run the mapper node as its own process on the tracker's keyframes (the "
                        "tracker_mapper launch file's pair); --watch-map then watches its outputs")
    parser.add_argument("--gauge-frames", type=int, default=150, help="before and after the run, time the offline "
                        "feature_metric pipeline on this many frames of the sequence (0: not): this VM's speed drifts "
                        "by half within minutes, and the latency reads against it")
    parser.add_argument("--watch-only", type=Path, default=None, help=argparse.SUPPRESS)  # the map watcher's process
    parser.add_argument("--mapper-nice", type=int, default=10, help="with --with-mapper: the mapper's niceness "
                        "parameter (0: as started)")
    parser.add_argument("--mapper-session", action="store_true", help="with --with-mapper: start the mapper in a "
                        "session of its own, as from another terminal")
    args = parser.parse_args()
    if args.gauge_frames < 0 or args.gauge_frames == 1:
        parser.error(f"--gauge-frames must be 0 (no gauge) or at least 2, got {args.gauge_frames}")
    if args.watch_only is not None:
        watch_map(args.watch_only, args.seconds)
        return

    gauge_ms = [machine_gauge(args.sequence, args.gauge_frames)] if args.gauge_frames else []
    sequence = open_dataset("tum", args.sequence, end=args.frames)
    frames = [sequence[i] for i in range(len(sequence))]
    zero = ns_to_stamp(0)
    camera = sequence.camera
    if args.upscale != 1.0:
        camera = camera.with_size(round(camera.width * args.upscale), round(camera.height * args.upscale))
        size = (camera.width, camera.height)
        frames = [replace(f, color=cv2.resize(f.color, size, interpolation=cv2.INTER_LINEAR),
                          depth=cv2.resize(f.depth, size, interpolation=cv2.INTER_NEAREST), camera=camera)
                  for f in frames]
    if args.image_transport == "compressed":
        messages = [(CompressedImage(header=Header(frame_id="camera"), **compressed_colour_fields(f.color)),
                     CompressedImage(header=Header(frame_id="camera"),
                                     **compressed_depth_fields(f.depth, codec=args.depth_codec)),
                     camera_info(camera, zero, "camera")) for f in frames]
        image_kind, suffixes = CompressedImage, ("/compressed", "/compressedDepth")
    else:
        messages = [(rgb_image(f.color, zero, "camera"), depth_image(f.depth, zero, "camera"),
                     camera_info(camera, zero, "camera")) for f in frames]
        image_kind, suffixes = Image, ("", "")

    if args.default_transport:  # both processes on Fast DDS's built-in transports
        defaults = Path(tempfile.mkdtemp()) / "fastdds_defaults.xml"
        defaults.write_text('<?xml version="1.0" encoding="UTF-8" ?><profiles xmlns="http://www.eprosima.com/'
                            'XMLSchemas/fastRTPS_Profiles"><participant profile_name="defaults" '
                            'is_default_profile="true"><rtps/></participant></profiles>')
        os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(defaults)
    else:  # the feeder is the camera driver: it gets the profile, as the README tells users
        use_large_image_transport()
    env = dict(os.environ, ROS_DOMAIN_ID=str(40 + os.getpid() % 50), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    os.environ.update(env)
    tracker = subprocess.Popen(
        [sys.executable, "-m", f"hero_slam_ros.{args.node}", "--ros-args", "-p", "device:=cpu", "-p", f"qos:={args.qos}",
         "-p", "stats_period_s:=10.0", "-p", f"image_transport:={args.image_transport}",
         *[arg for param in args.param for arg in ("-p", param)]],
        env=dict(env, **dict(item.split("=", 1) for item in args.node_env)))
    mapper, map_folder = None, Path(tempfile.mkdtemp(prefix="bench_tracker_map_"))
    if args.with_mapper:
        mapper = subprocess.Popen(
            [sys.executable, "-m", "hero_slam_ros.mapper", "--ros-args", "-p", "device:=cpu", "-p", "stats_period_s:=10.0",
             "-p", f"save_dir:={map_folder}", "-p", f"niceness:={args.mapper_nice}"], env=env,
            start_new_session=args.mapper_session)
    rclpy.init()
    node = Node("bench_feeder")
    camera_qos = qos_profile_sensor_data if args.qos == "sensor_data" else 10
    pubs = {name: node.create_publisher(kind, topic, camera_qos) for name, kind, topic in (
        ("color", image_kind, "color/image" + suffixes[0]), ("depth", image_kind, "depth/image" + suffixes[1]),
        ("info", CameraInfo, "color/camera_info"))}
    latencies: list[float] = []
    received: list[float] = []
    node.create_subscription(Odometry, "odometry", lambda msg: (
        latencies.append(time.time_ns() - stamp_to_ns(msg.header.stamp)), received.append(time.monotonic())), 50)
    watcher, watched = None, map_folder / "arrivals.json"
    if args.watch_map:
        watcher = subprocess.Popen([sys.executable, __file__, str(args.sequence), "--watch-only", str(watched),
                                    "--seconds", str(args.warmup + args.seconds + 60)], env=env)
    measuring = [False]
    diagnostics = DiagnosticsTally(node, lambda: measuring[0])
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    deadline = time.monotonic() + 60
    while (pubs["color"].get_subscription_count() == 0 or node.count_publishers("odometry") == 0) and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.1)
    # Warm-up: the first frames pay one-off costs (imports, first optimiser step); not measured.
    sent, memory, k = 0, [], 0
    start = time.monotonic()
    next_send, next_memory = start, start
    warmup_end = start + args.warmup
    end = warmup_end + args.seconds
    measured_sent, measured_from = 0, None
    threads_before: dict[str, tuple[int, int]] = {}
    while time.monotonic() < end:
        now = time.monotonic()
        if now >= next_send:
            lap, step = divmod(k, len(messages) - 1)
            color, depth, info = messages[step if lap % 2 == 0 else len(messages) - 1 - step]
            k += 1
            stamp_ns = time.time_ns()
            color.header.stamp = info.header.stamp = ns_to_stamp(stamp_ns)
            depth.header.stamp = ns_to_stamp(stamp_ns + int(args.jitter_ms * 1e6))
            pubs["info"].publish(info)
            pubs["depth"].publish(depth)
            pubs["color"].publish(color)
            sent += 1
            if now >= warmup_end:
                if measured_from is None:
                    measured_from = (len(latencies), now)
                    measuring[0] = True
                    threads_before = thread_times(tracker.pid)
                measured_sent += 1
            next_send += 1.0 / args.rate
        if now >= next_memory and now >= warmup_end:
            memory.append(resident_mb(tracker.pid))
            next_memory += 5.0
        executor.spin_once(timeout_sec=max(0.0, min(next_send, next_memory) - time.monotonic()))
    first, _ = measured_from
    lat = np.array(latencies[first:]) / 1e6
    out_rate = len(lat) / args.seconds
    transport = os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE") or "Fast DDS defaults"
    images = "raw" if args.image_transport == "raw" else f"compressed (JPEG, compressedDepth {args.depth_codec})"
    print(f"{args.node}: {args.qos} QoS, {images} images, transport {transport}, input {args.rate:.0f} Hz for {args.seconds:.0f} s (after {args.warmup:g} s warm-up), "
          f"{camera.width}x{camera.height}, depth jitter {args.jitter_ms} ms")
    print(f"  frames sent {measured_sent}, odometry received {len(lat)} ({out_rate:.1f} Hz), "
          f"dropped {measured_sent - len(lat)} ({100 * (1 - len(lat) / max(measured_sent, 1)):.1f} %)")
    if len(lat):
        print(f"  latency stamp -> odometry: median {np.median(lat):.1f} ms, p90 {np.percentile(lat, 90):.1f} ms, "
              f"max {lat.max():.1f} ms")
    if watcher is not None:
        watcher.send_signal(2)
        watcher.wait(timeout=30)
        for name, times in json.loads(watched.read_text()).items():
            times = [t for t in times if t >= warmup_end]
            every = f", every {np.median(np.diff(times)):.1f} s (median)" if len(times) > 1 else ""
            print(f"  {name}: {len(times)} received{every}")
    threads_after = thread_times(tracker.pid)
    if threads_after and measured_sent:
        print(f"  {args.node} threads, ms a frame sent on a CPU (+ waiting for one): "
              f"{thread_report(threads_before, threads_after, measured_sent)}")
    print(f"  tracker RSS every 5 s (MB): {' '.join(f'{m:.0f}' for m in memory)}")
    print(f"  RSS growth first -> last: {memory[-1] - memory[0]:+.0f} MB" if len(memory) > 1 else "")
    for line in diagnostics.report():
        print(f"  {line}")
    tracker.send_signal(2)
    tracker.wait(timeout=30)
    if mapper is not None:
        mapper.send_signal(2)
        mapper.wait(timeout=120)
        saved = map_folder / "keyframe_trajectory.txt"
        mapped = len(read_tum_trajectory(saved)[0]) if saved.exists() else 0  # (its header line is no keyframe)
        session = ", a session of its own" if args.mapper_session else ""
        print(f"  mapper (niceness {args.mapper_nice}{session}): {mapped} keyframes in its saved map")
    node.destroy_node()
    rclpy.shutdown()
    if gauge_ms:
        gauge_ms.append(machine_gauge(args.sequence, args.gauge_frames))
        ratio = f"; latency median {np.median(lat) / np.mean(gauge_ms):.2f}x their mean" if len(lat) else ""
        print(f"  machine gauge (offline feature_metric on the first {args.gauge_frames} frames, one thread): "
              f"{gauge_ms[0]:.1f} ms a frame before the run, {gauge_ms[1]:.1f} after{ratio}")


def machine_gauge(sequence: Path, frames: int) -> float:
    """Median milliseconds a frame of the offline feature_metric pipeline (prepare and track, the
    tracking benchmark's figure) on the sequence's first ``frames``: the same work as the
    tracker's, measured with nothing else running, to read a live run against."""
    return run_profile(sequence, 1, "feature_metric", frames)["track_ms"]


if __name__ == "__main__":
    main()
