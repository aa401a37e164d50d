"""``hero-slam``: run, demo, eval and convert from the command line.

User errors (a missing folder, a typo in a YAML key, a malformed image) print one line and
exit with status 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from .binning import binning_factor
from .config import (
    TRACKING_PROFILES,
    WARPING_LOSSES,
    SlamConfig,
    config_path,
    load_config,
)
from .datasets import KINDS, open_dataset
from .datasets.base import BinnedSequence
from .errors import UserError
from .heap import keep_freed_buffers
from .interrupts import terminate_as_interrupt

log = logging.getLogger("hero_slam")

DEMO_FRAMES = 60


def build_config(
    dataset: str, files: list[Path], device: str | None, full_budget: bool,
    profile: str | None = None, losses: list[str] | None = None,
) -> SlamConfig:
    """Stack: the dataset's shipped config, the ``cpu`` budget on a CPU, the tracking profile's
    settings (``config/profiles/``), the user's files, then command-line overrides."""
    from .slam import resolve_device

    stack = [config_path(dataset)]
    overrides: dict = {"device": device} if device else {}
    if losses is not None:
        overrides["warping"] = {"losses": losses}
    base = load_config(stack + list(files), overrides)
    if resolve_device(base.device).type == "cpu" and not full_budget:
        stack.append(config_path("cpu"))
        log.info("running on the CPU: applying the reduced 'cpu' profile (--full-budget disables it)")
    if profile is not None:
        stack.append(config_path(f"profiles/{profile}"))
    return load_config(stack + list(files), overrides)


def parse_losses(text: str) -> list[str]:
    """``rgb,depth,kp,feat`` (any subset) or ``none`` -> list of warping loss names."""
    if text.strip().lower() == "none":
        return []
    names = [name.strip() for name in text.split(",") if name.strip()]
    unknown = [name for name in names if name not in WARPING_LOSSES]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown warping losses {unknown} (choose from {', '.join(WARPING_LOSSES)} or none)")
    return names


def _add_run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, action="append", default=[], metavar="FILE",
                        help="YAML overrides on top of the dataset's configuration (repeatable)")
    parser.add_argument("--device", help="cpu, cuda or cuda:N (default: the config's, auto = CUDA when present)")
    parser.add_argument("--out", type=Path, default=None, metavar="DIR", help="output folder")
    parser.add_argument("--full-budget", action="store_true",
                        help="on a CPU, keep the dataset's full ray/iteration budget instead of the 'cpu' profile")
    parser.add_argument("--profile", choices=TRACKING_PROFILES, default=None,
                        help="tracking losses: hybrid (rendering + warping, default), feature_metric (warping only, "
                             "no field, no mesh), rendering (Co-SLAM baseline)")
    parser.add_argument("--losses", type=parse_losses, default=None, metavar="rgb,depth,kp,feat",
                        help="which warping losses are on (any subset, or none), for ablations")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hero-slam", description="HERO-SLAM neural RGB-D SLAM")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run SLAM on a dataset sequence")
    run.add_argument("--dataset", required=True, choices=(*KINDS, "bag"),
                     help="dataset format; bag = a rosbag2 folder (as hero-slam convert writes)")
    run.add_argument("path", type=Path, help="sequence folder (or bag folder)")
    run.add_argument("--interval", type=int, default=1, metavar="N", help="use every N-th frame")
    run.add_argument("--start", type=int, default=0, help="first frame index")
    run.add_argument("--end", type=int, default=None, help="stop before this frame index")
    run.add_argument("--camera", default=None, metavar="fx,fy,cx,cy[,k1,k2,p1,p2,k3]",
                     help="intrinsics of a TUM-format folder recorded with another camera")
    run.add_argument("--bag-topics", default=None, metavar="color=/a,depth=/b,camera_info=/c",
                     help="--dataset bag: topics of the streams when they differ from the converter's")
    run.add_argument("--target-width", type=int, default=0, metavar="PIXELS",
                     help="bin the frames by the whole factor that brings their width nearest this, as the "
                          "tracker node's target_width does live (default 0: as recorded)")
    _add_run_arguments(run)

    demo = sub.add_parser("demo", help="generate the synthetic demo sequence and run it with the CPU profile")
    demo.add_argument("--frames", type=int, default=DEMO_FRAMES, help="frames in the generated sequence")
    _add_run_arguments(demo)

    conv = sub.add_parser("convert", help="convert a dataset sequence to a rosbag2 (sqlite3 or mcap)")
    conv.add_argument("kind", choices=KINDS, help="dataset format of PATH")
    conv.add_argument("path", type=Path, help="sequence folder")
    conv.add_argument("--out", type=Path, required=True, metavar="BAG", help="bag folder to write (must not exist)")
    conv.add_argument("--storage", choices=("sqlite3", "mcap"), default="sqlite3")
    conv.add_argument("--interval", type=int, default=1, metavar="N", help="every N-th frame")
    conv.add_argument("--start", type=float, default=0.0, metavar="S", help="seconds after the first frame")
    conv.add_argument("--end", type=float, default=None, metavar="E", help="seconds after the first frame")
    conv.add_argument("--depth-encoding", choices=("16UC1", "32FC1"), default="16UC1",
                      help="16UC1 millimetres (what RGB-D drivers publish) or 32FC1 metres (lossless)")
    conv.add_argument("--camera", default=None, metavar="fx,fy,cx,cy[,k1,k2,p1,p2,k3]",
                      help="intrinsics of a TUM-format folder recorded with another camera")
    conv.add_argument("--topics", default=None, metavar="color=/a,depth=/b,...",
                      help="topic names other than the defaults (color, depth, camera_info, ground_truth, tf, tf_static)")
    conv.add_argument("--raw-images", action="store_true",
                      help="the images as recorded, with the distortion in camera_info's D (default: undistorted, D = 0)")
    conv.add_argument("--image-transport", choices=("raw", "compressed"), default="raw",
                      help="compressed: images on image_transport's <colour>/compressed and <depth>/compressedDepth "
                           "topics, as a driver's bag often carries them")
    conv.add_argument("--colour-codec", choices=("jpeg", "png"), default="jpeg",
                      help="--image-transport compressed: the colour images' codec")
    conv.add_argument("--jpeg-quality", type=int, default=95, metavar="Q", help="--colour-codec jpeg: quality, 1-100")
    conv.add_argument("--depth-codec", choices=("png", "rvl"), default="png",
                      help="--image-transport compressed: compressedDepth's codec")
    conv.add_argument("--overwrite", action="store_true", help="replace an existing BAG (once the new one is complete)")
    conv.add_argument("--quiet", action="store_true", help="no progress bar")

    play = sub.add_parser("replay", help="play a rosbag2 into ROS 2 (as ros2 bag play; needs hero_slam_ros)")
    play.add_argument("bag", type=Path)
    play.add_argument("--rate", type=float, default=1.0, help="speed factor")
    play.add_argument("--loop", action="store_true", help="start over at the end")
    play.add_argument("--clock", action="store_true", help="publish /clock for use_sim_time")
    play.add_argument("--start-offset", type=float, default=0.0, metavar="S", help="skip S seconds at the start")
    play.add_argument("--topics", nargs="+", default=[], help="play only these topics")
    play.add_argument("--delay", type=float, default=0.0, metavar="S", help="wait S seconds before playing")
    play.add_argument("--wait-for-subscribers", action="store_true",
                      help="start once every played topic has a subscriber (then --delay)")
    play.add_argument("--reliable", action="store_true",
                      help="publish every topic reliable (recorded camera topics are best effort)")
    play.add_argument("--late-warning-ms", type=float, default=100.0, metavar="MS",
                      help="warn when a message is published this much behind the bag's timing")

    status = sub.add_parser("status", help="the running nodes' health on /diagnostics (needs hero_slam_ros)")
    status.add_argument("--once", action="store_true",
                        help="print every node's newest status after --wait seconds and exit with the worst level "
                             "(0 OK, 1 WARN, 2 ERROR, 3 nothing received)")
    status.add_argument("--wait", type=float, default=3.0, metavar="S",
                        help="how long --once listens once a node is found (s)")
    status.add_argument("--values", action="store_true", help="also the figures of each status")

    info = sub.add_parser("info", help="summary of a rosbag2: files, duration, topics, QoS (as ros2 bag info)")
    info.add_argument("bag", type=Path)

    ev = sub.add_parser("eval", help="ATE and RPE of an estimate against ground truth (TUM format)")
    ev.add_argument("gt", type=Path)
    ev.add_argument("est", type=Path)
    ev.add_argument("--max-difference", type=float, default=0.02, help="association window in seconds")
    return parser


def _config(args: argparse.Namespace, config_name: str) -> SlamConfig:
    return build_config(config_name, args.config, args.device, args.full_budget, args.profile, args.losses)


def _run(args: argparse.Namespace, dataset: str, path: Path, out: Path, cfg: SlamConfig | None = None,
         target_width: int = 0, **selection) -> int:
    from .runner import run_sequence
    from .slam import resolve_device

    if cfg is None:
        if dataset == "bag":  # the configuration of the dataset it was converted from
            from .bags.sequence import bag_config_name

            cfg = _config(args, bag_config_name(path))
        else:
            cfg = _config(args, dataset)
    if target_width < 0:
        raise UserError(f"--target-width must be 0 (as recorded) or a width in pixels, got {target_width}")
    sequence = open_dataset(dataset, path, **selection)
    factor = binning_factor(sequence.camera.width, target_width)
    if factor > 1:
        log.info("%s: binned %dx%d (--target-width %d)", path, factor, factor, target_width)
        sequence = BinnedSequence(sequence, factor)
    bounds = getattr(sequence, "scene_bounds", None) if not cfg.scene.bounds else None
    log.info("%s: %d frames, camera %dx%d, device %s", path, len(sequence), sequence.camera.width,
             sequence.camera.height, resolve_device(cfg.device))
    summary = run_sequence(sequence, cfg, out, bounds=bounds, progress=not args.quiet)
    ate_text = f"ATE RMSE: {summary.ate_rmse_cm:.3f} cm" if summary.ate_rmse_cm is not None else "no ground truth"
    print(f"{summary.frames} frames at {summary.fps:.2f} fps; {ate_text}; outputs in {summary.out_dir}")
    return 130 if summary.interrupted else 0


def _convert(args: argparse.Namespace) -> int:
    from .bags.convert import CompressedImages, convert_sequence
    from .bags.layout import BagTopics

    compressed = None
    if args.image_transport == "compressed":
        compressed = CompressedImages(args.colour_codec, args.jpeg_quality, args.depth_codec)
        compressed.check()  # before the dataset is opened and scanned
    sequence = open_dataset(args.kind, args.path, interval=args.interval, camera=args.camera)
    source = {"dataset": args.kind, "source_path": str(args.path.resolve()), "interval": str(args.interval)}
    summary = convert_sequence(sequence, args.out, storage=args.storage, depth_encoding=args.depth_encoding,
                               start_s=args.start, end_s=args.end, topics=BagTopics.parse(args.topics),
                               source=source, overwrite=args.overwrite, progress=not args.quiet,
                               raw_images=args.raw_images, compressed=compressed)
    print(summary)
    return 0


def _replay(args: argparse.Namespace) -> int:
    """The ROS wrapper's replay node with these options as its parameters."""
    try:
        from hero_slam_ros.replay import main as replay_main
    except ImportError as exc:
        raise UserError(f"replay needs the ROS 2 side (hero_slam_ros, rclpy): {exc}") from None
    params = {"bag": str(args.bag), "rate": repr(float(args.rate)), "loop": str(args.loop).lower(),
              "clock": str(args.clock).lower(), "start_offset": repr(float(args.start_offset)),
              "delay": repr(float(args.delay)), "wait_for_subscribers": str(args.wait_for_subscribers).lower(),
              "qos": "reliable" if args.reliable else "recorded", "late_warning_ms": repr(float(args.late_warning_ms))}
    if args.topics:
        params["topics"] = "[" + ",".join(args.topics) + "]"
    return replay_main(["hero-slam-replay", "--ros-args", *[a for k, v in params.items() for a in ("-p", f"{k}:={v}")]])


def _status(args: argparse.Namespace) -> int:
    try:
        from hero_slam_ros.status import run_status
    except ImportError as exc:
        raise UserError(f"status needs the ROS 2 side (hero_slam_ros, rclpy): {exc}") from None
    if args.wait <= 0:
        raise UserError(f"--wait must be positive, got {args.wait:g}")
    return run_status(args.once, args.wait, args.values)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    keep_freed_buffers()  # each frame's image buffers reuse the last one's pages
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.command == "eval":
            from .evaluation import evaluate_files

            print(evaluate_files(args.gt, args.est, max_difference=args.max_difference))
            return 0
        if args.command == "run":
            out = args.out or Path("hero_slam_output") / args.path.resolve().name
            return _run(args, args.dataset, args.path, out, target_width=args.target_width, start=args.start,
                        end=args.end, interval=args.interval, camera=args.camera, bag_topics=args.bag_topics)
        if args.command == "convert":
            with terminate_as_interrupt():
                return _convert(args)
        if args.command == "replay":
            return _replay(args)
        if args.command == "status":
            return _status(args)
        if args.command == "info":
            from .bags.info import bag_info

            print(bag_info(args.bag))
            return 0
        if args.command == "demo":
            from .datasets.synthetic import ensure_sequence

            out = args.out or Path("hero_slam_demo")
            cfg = _config(args, "synthetic")  # before seconds of generation: a config mistake shows first
            with terminate_as_interrupt():
                data = ensure_sequence(out / "sequence", n_frames=args.frames)
            log.info("demo sequence: %s", data)
            return _run(args, "synthetic", data, out / "result", cfg=cfg)
    except UserError as exc:
        print(f"hero-slam: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # a conversion or the demo's generation: what was half-written is removed
        print(f"hero-slam: {args.command} interrupted: nothing written", file=sys.stderr)
        return 130
    return 1


if __name__ == "__main__":
    sys.exit(main())
