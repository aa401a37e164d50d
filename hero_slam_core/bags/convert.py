"""Dataset sequence -> rosbag2 (``hero-slam convert``), with ``rosbags`` and the Jazzy typestore.

Each frame becomes a colour image (rgb8), a depth image (16UC1 millimetres or 32FC1 metres) and
a camera_info, with the frame's own timestamps (the depth image's own: TUM's are up to 20 ms
from the colour image's); with ground truth also a PoseStamped on the
ground-truth topic and a ``/tf`` transform world -> camera_ground_truth; ``/tf_static`` carries
camera_link -> camera_color_optical_frame (REP 103). The images are the dataset reader's
frames: undistorted, so camera_info's D is zero, or with ``raw_images`` the images as recorded
and camera_info carrying the dataset's distortion (as a camera driver publishes them, for
consumers that undistort: the tracker node, ``run --dataset bag``); the depth registered to the
colour image either way (one frame id for both). With ``compressed`` the images are written as
image_transport's compressed publishers send them (``<colour topic>/compressed``: JPEG or PNG;
``<depth topic>/compressedDepth``: PNG or RVL), the form drivers' bags often carry. The bag is
written under a temporary name and renamed when complete, so an interrupted conversion leaves
nothing behind.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass, field
from importlib import metadata as package_metadata
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer

from ..datasets.base import RGBDSequence
from ..errors import DatasetError, UserError
from ..io.message_fields import (
    COLOUR_CODECS,
    DEPTH_CODECS,
    compressed_colour_fields,
    compressed_depth_fields,
)
from ..timestamps import seconds_to_ns
from . import messages
from .layout import (
    CAMERA_INFO,
    CAMERA_LINK,
    COLOR_FRAME,
    COMPRESSED_IMAGE,
    GROUND_TRUTH_FRAME,
    IMAGE,
    METADATA_PREFIX,
    POSE_STAMPED,
    RELIABLE_QOS,
    SENSOR_QOS,
    STATIC_QOS,
    TF_MESSAGE,
    TYPESTORE,
    WORLD_FRAME,
    BagTopics,
)

STORAGES = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}
DEPTH_ENCODINGS = ("16UC1", "32FC1")
# camera_link (x forward, y left, z up) -> optical frame (z forward, x right, y down), REP 103.
OPTICAL_IN_LINK = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class CompressedImages:
    """Images as image_transport's compressed publishers write them (their parameters' defaults)."""

    colour: str = "jpeg"  # jpeg | png
    jpeg_quality: int = 95
    depth: str = "png"  # png | rvl

    def check(self) -> None:
        """A UserError naming a codec or quality the publishers do not offer."""
        if self.colour not in COLOUR_CODECS:
            raise UserError(f"unknown colour codec '{self.colour}' (choose from {', '.join(COLOUR_CODECS)})")
        if self.depth not in DEPTH_CODECS:
            raise UserError(f"unknown depth codec '{self.depth}' (choose from {', '.join(DEPTH_CODECS)})")
        if not 1 <= self.jpeg_quality <= 100:
            raise UserError(f"JPEG quality must lie in [1, 100], got {self.jpeg_quality}")


@dataclass
class ConversionSummary:
    path: Path
    frames: int
    duration_s: float  # last stamp - first stamp
    size_bytes: int
    seconds: float  # wall time of the conversion
    messages: dict[str, int] = field(default_factory=dict)  # per topic

    def __str__(self) -> str:
        rate = self.frames / self.seconds if self.seconds > 0 else float("inf")
        return (f"wrote {self.path}: {self.frames} frames, {self.duration_s:.2f} s of data, "
                f"{self.size_bytes / 1e6:.1f} MB ({self.size_bytes / max(self.frames, 1) / 1e6:.2f} MB per frame), "
                f"{rate:.1f} frames/s")


def converter_version() -> str:
    try:
        return package_metadata.version("hero_slam_ros")
    except package_metadata.PackageNotFoundError:
        return "unknown"


def _selected(sequence: RGBDSequence, start_s: float, end_s: float | None) -> list[int]:
    stamps = sequence.timestamps
    if not len(stamps):
        raise DatasetError(f"{sequence.root}: the sequence has no frames")
    offsets = stamps - stamps[0]
    keep = offsets >= start_s - 1e-9
    if end_s is not None:
        keep &= offsets <= end_s + 1e-9
    picked = np.flatnonzero(keep).tolist()
    if not picked:
        raise DatasetError(f"{sequence.root}: no frame between {start_s} s and {end_s} s after the first "
                           f"(the sequence lasts {offsets[-1]:.2f} s)")
    return picked


def _size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def convert_sequence(
    sequence: RGBDSequence,
    out: Path,
    *,
    storage: str = "sqlite3",
    depth_encoding: str = "16UC1",
    start_s: float = 0.0,
    end_s: float | None = None,
    topics: BagTopics = BagTopics(),
    source: dict[str, str] | None = None,
    overwrite: bool = False,
    progress: bool = True,
    raw_images: bool = False,
    compressed: CompressedImages | None = None,
) -> ConversionSummary:
    """Write ``sequence`` (frames ``start_s`` to ``end_s`` seconds after its first) as a rosbag2 at ``out``.

    ``source`` goes into the bag's custom metadata (prefixed ``hero_slam.``) next to the
    converter version; ``raw_images``: the images as recorded, the distortion in camera_info;
    ``compressed``: the images on image_transport's compressed topics instead of raw ones.
    Raises UserError for an existing ``out`` (unless ``overwrite``), an unknown storage, depth
    encoding or codec, or an empty selection.
    """
    from tqdm import tqdm

    if storage not in STORAGES:
        raise UserError(f"unknown storage '{storage}' (choose from {', '.join(STORAGES)})")
    if depth_encoding not in DEPTH_ENCODINGS:
        raise UserError(f"unknown depth encoding '{depth_encoding}' (choose from {', '.join(DEPTH_ENCODINGS)})")
    if compressed is not None:
        compressed.check()
    out = Path(out)
    if out.exists() and not overwrite:
        raise UserError(f"{out} exists: choose another --out or pass --overwrite")
    if not out.parent.is_dir():
        why = "is not a folder" if out.parent.exists() else "does not exist"
        raise UserError(f"the folder for {out} {why}: {out.parent}")
    picked = _selected(sequence, start_s, end_s)
    # Written as <out's folder>/.<name>.partial-<pid>/<name> (rosbag2 names its files after the
    # bag folder), then moved to ``out``.
    scratch = out.with_name(f".{out.name}.partial-{os.getpid()}")
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir()
    partial = scratch / out.name
    begin = time.perf_counter()
    counts: dict[str, int] = {}
    try:
        with Writer(partial, version=9, storage_plugin=STORAGES[storage]) as writer:
            meta = {"converter_version": converter_version(), "depth_encoding": depth_encoding,
                    "images": "raw" if raw_images else "undistorted", "start_s": repr(start_s),
                    "image_transport": "raw" if compressed is None else
                    f"compressed ({compressed.colour}, compressedDepth {compressed.depth})",
                    **({"end_s": repr(end_s)} if end_s is not None else {}), **(source or {})}
            for key, value in meta.items():
                writer.set_custom_data(METADATA_PREFIX + key, str(value))
            has_truth = sequence.gt_poses is not None

            def connection(topic: str, msgtype: str, qos):
                counts[topic] = 0
                return writer.add_connection(topic, msgtype, typestore=TYPESTORE, offered_qos_profiles=[qos])

            if compressed is None:
                image_topics = {"color": (topics.color, IMAGE), "depth": (topics.depth, IMAGE)}
            else:  # image_transport's topic names
                image_topics = {"color": (f"{topics.color}/compressed", COMPRESSED_IMAGE),
                                "depth": (f"{topics.depth}/compressedDepth", COMPRESSED_IMAGE)}
            conns = {
                "color": connection(*image_topics["color"], SENSOR_QOS),
                "depth": connection(*image_topics["depth"], SENSOR_QOS),
                "camera_info": connection(topics.camera_info, CAMERA_INFO, SENSOR_QOS),
                "tf_static": connection(topics.tf_static, TF_MESSAGE, STATIC_QOS),
            }
            if has_truth:
                conns["ground_truth"] = connection(topics.ground_truth, POSE_STAMPED, RELIABLE_QOS)
                conns["tf"] = connection(topics.tf, TF_MESSAGE, RELIABLE_QOS)

            def write(stream: str, msg, msgtype: str, ns: int) -> None:
                conn = conns[stream]
                writer.write(conn, ns, bytes(TYPESTORE.serialize_cdr(msg, msgtype)))
                counts[conn.topic] += 1

            first_ns = seconds_to_ns(float(sequence.timestamps[picked[0]]))
            write("tf_static", messages.tf_message(OPTICAL_IN_LINK, first_ns, CAMERA_LINK, COLOR_FRAME), TF_MESSAGE,
                  first_ns)
            camera = sequence.raw_camera if raw_images else sequence.camera
            for i in tqdm(picked, unit="frame", disable=not progress, dynamic_ncols=True, desc="converting"):
                frame = sequence.load_raw(i) if raw_images else sequence[i]
                ns = seconds_to_ns(float(frame.timestamp))
                write("camera_info", messages.camera_info(camera, ns, COLOR_FRAME), CAMERA_INFO, ns)
                depth_ns = seconds_to_ns(float(frame.timestamp) + frame.depth_offset)  # its own stamp
                if compressed is None:
                    write("color", messages.rgb_image(frame.color, ns, COLOR_FRAME), IMAGE, ns)
                    write("depth", messages.depth_image(frame.depth, depth_ns, COLOR_FRAME, depth_encoding), IMAGE,
                          depth_ns)
                else:
                    colour = compressed_colour_fields(frame.color, compressed.colour, compressed.jpeg_quality)
                    depth = compressed_depth_fields(frame.depth, depth_encoding, compressed.depth)
                    write("color", messages.compressed_image(colour, ns, COLOR_FRAME), COMPRESSED_IMAGE, ns)
                    write("depth", messages.compressed_image(depth, depth_ns, COLOR_FRAME), COMPRESSED_IMAGE,
                          depth_ns)
                if has_truth:
                    write("ground_truth", messages.pose_stamped(frame.gt_pose, ns, WORLD_FRAME), POSE_STAMPED, ns)
                    write("tf", messages.tf_message(frame.gt_pose, ns, WORLD_FRAME, GROUND_TRUTH_FRAME), TF_MESSAGE,
                          ns)
        if out.exists():  # --overwrite: replace only once the new bag is complete
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            out.rename(old)
            partial.rename(out)
            shutil.rmtree(old)
        else:
            partial.rename(out)
    except BaseException:
        shutil.rmtree(scratch, ignore_errors=True)
        raise
    scratch.rmdir()
    stamps = sequence.timestamps[picked]
    return ConversionSummary(out, len(picked), float(stamps[-1] - stamps[0]), _size(out),
                             time.perf_counter() - begin, counts)
