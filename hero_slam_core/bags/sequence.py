"""A rosbag2 as a dataset sequence: ``hero-slam run --dataset bag BAG`` (every frame, no ROS timing).

Colour and depth are paired by header stamp (nearest within ``slop``, as the TUM tools pair
their files), the camera is the first camera_info (its distortion undistorts the frames, as the
TUM reader does), and ground truth, when the bag has the ground-truth topic, is looked up at
each colour stamp. Frames are read by streaming through the bag once, so a run over the whole
bag reads it twice (stamps first, then images) and keeps no image in memory it does not need.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import yaml
from rosbags.rosbag2 import Reader, ReaderError

from ..datasets.base import Frame, UndistortingSequence
from ..datasets.tum import pose_at
from ..errors import DatasetError
from ..evaluation.trajectory import associate
from ..io.message_fields import (
    MessageError,
    camera_from_info,
    compressed_depth_to_metres,
    compressed_to_rgb,
    depth_to_metres,
    image_to_rgb,
    pose_matrix,
)
from ..timestamps import NS_PER_S
from .layout import (
    CAMERA_INFO,
    COMPRESSED_IMAGE,
    IMAGE,
    METADATA_PREFIX,
    POSE_STAMPED,
    TYPESTORE,
    BagTopics,
)
from .messages import stamp_ns

log = logging.getLogger(__name__)

SHIPPED_CONFIGS = ("tum", "replica", "scannet", "synthetic")
_TRANSPORT_SUFFIXES = {"color": "compressed", "depth": "compressedDepth"}  # image_transport's topic names


def open_bag(path: Path) -> Reader:
    """An opened Reader, or a DatasetError saying what is wrong with ``path``."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"bag not found: {path}")
    if not (path / "metadata.yaml").is_file():
        raise DatasetError(f"{path} is not a rosbag2 folder (no metadata.yaml)")
    reader = Reader(path)
    try:
        reader.open()
    except (ReaderError, OSError, ValueError, KeyError) as exc:
        raise DatasetError(f"cannot open bag {path}: {exc}") from None
    return reader


def bag_metadata(path: Path) -> dict:
    """metadata.yaml's ``rosbag2_bagfile_information`` mapping ({} when it cannot be read)."""
    try:
        info = yaml.safe_load((Path(path) / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        return {}
    return info if isinstance(info, dict) else {}


def bag_custom_data(path: Path) -> dict[str, str]:
    """The converter's custom metadata (``hero_slam.*`` keys, prefix removed); {} for other bags."""
    custom = bag_metadata(path).get("custom_data") or {}
    return {k[len(METADATA_PREFIX):]: str(v) for k, v in custom.items() if str(k).startswith(METADATA_PREFIX)}


def bag_config_name(path: Path) -> str:
    """The shipped configuration of the dataset a bag was converted from (tum for other bags)."""
    source = bag_custom_data(path).get("dataset", "")
    return source if source in SHIPPED_CONFIGS else "tum"


class BagSequence(UndistortingSequence):
    """The frames of a rosbag2 (see the module docstring); ``topics`` names its streams."""

    def __init__(self, root: Path, start: int = 0, end: int | None = None, interval: int = 1,
                 topics: BagTopics = BagTopics(), slop: float = 0.02):
        self._stream: _Stream | None = None  # the sequential read in progress
        super().__init__(root, start, end, interval)
        self.topics = topics
        self.custom_data = bag_custom_data(self.root)
        reader = open_bag(self.root)
        try:
            self._connections = self._find_connections(reader)
            stamps, truth, raw = self._scan(reader, slop)
        finally:
            reader.close()
        self._set_raw_camera(raw)
        self._truth = truth
        self._entries = self.select(stamps)

    @property
    def config_name(self) -> str:
        """The shipped configuration of the dataset the bag was converted from (tum for other bags)."""
        return bag_config_name(self.root)

    # ------------------------------------------------------------------ scanning
    def _find_connections(self, reader: Reader) -> dict:
        found = {c.topic: c for c in reader.connections}
        wanted = {"color": (self.topics.color, IMAGE), "depth": (self.topics.depth, IMAGE),
                  "camera_info": (self.topics.camera_info, CAMERA_INFO)}
        for stream, suffix in _TRANSPORT_SUFFIXES.items():
            # Drivers' bags often carry only image_transport's compressed form of an image topic.
            topic = wanted[stream][0]
            packed = found.get(f"{topic}/{suffix}")
            if topic not in found and packed is not None and packed.msgtype == COMPRESSED_IMAGE:
                log.info("%s: no %s; reading its image_transport form %s", self.root, topic, packed.topic)
                wanted[stream] = (packed.topic, IMAGE)
        missing = [f"{stream} ({topic})" for stream, (topic, _) in wanted.items() if topic not in found]
        if missing:
            listing = ", ".join(f"{c.topic} [{c.msgtype}]" for c in reader.connections) or "none"
            raise DatasetError(
                f"{self.root}: no {', '.join(missing)} in the bag; it has: {listing}. Map the streams with "
                "--bag-topics color=/your/color,depth=/your/depth,camera_info=/your/camera_info"
            )
        connections = {}
        for stream, (topic, msgtype) in wanted.items():
            allowed = (IMAGE, COMPRESSED_IMAGE) if msgtype == IMAGE else (msgtype,)
            if found[topic].msgtype not in allowed:
                raise DatasetError(f"{self.root}: {topic} carries {found[topic].msgtype}, expected "
                                   f"{' or '.join(allowed)} for the {stream} stream")
            connections[stream] = found[topic]
        truth = found.get(self.topics.ground_truth)
        if truth is not None and truth.msgtype == POSE_STAMPED:
            connections["ground_truth"] = truth
        return connections

    def _messages(self, reader: Reader, streams: tuple[str, ...], warn: bool = False):
        """(stream, message) in bag order, deserialised. A message that cannot be decoded is
        left out (with ``warn``, the first pass, a warning names it): one corrupt record costs
        its frame, not the bag. A bag whose storage cannot be read on is a DatasetError."""
        by_id = {self._connections[s].id: s for s in streams if s in self._connections}
        wanted = [self._connections[s] for s in streams if s in self._connections]
        try:
            for connection, t_ns, raw in reader.messages(connections=wanted):
                try:
                    msg = TYPESTORE.deserialize_cdr(raw, connection.msgtype)
                except Exception as exc:  # noqa: BLE001 - rosbags raises several types for bad CDR
                    if warn:
                        log.warning("%s: a %s message (recorded at %.6f s) cannot be decoded and is skipped: %s",
                                    self.root, connection.topic, t_ns / NS_PER_S, exc)
                    continue
                yield by_id[connection.id], msg
        except ReaderError as exc:
            raise DatasetError(f"{self.root}: the bag is unreadable (truncated?): {exc}") from None

    def _scan(self, reader: Reader, slop: float):
        stamps: dict[str, list[int]] = {"color": [], "depth": []}
        camera, truth_t, truth_poses = None, [], []
        for stream, msg in self._messages(reader, ("color", "depth", "camera_info", "ground_truth"), warn=True):
            if stream == "camera_info":
                if camera is None:
                    try:
                        camera = camera_from_info(msg)
                    except MessageError as exc:
                        raise DatasetError(f"{self.root}: {self.topics.camera_info}: {exc}") from None
            elif stream == "ground_truth":
                try:
                    truth_poses.append(pose_matrix(msg))
                except MessageError as exc:
                    raise DatasetError(f"{self.root}: {self.topics.ground_truth}: {exc}") from None
                truth_t.append(stamp_ns(msg) / NS_PER_S)
            else:  # a compressed image's size is known once decoded: checked as its frame loads
                if camera is not None and self._connections[stream].msgtype == IMAGE \
                        and (msg.width, msg.height) != (camera.width, camera.height):
                    raise DatasetError(f"{self.root}: a {stream} image is {msg.width}x{msg.height} but camera_info "
                                       f"says {camera.width}x{camera.height}")
                stamps[stream].append(stamp_ns(msg))
        if camera is None:
            raise DatasetError(f"{self.root}: no camera_info message on {self.topics.camera_info}")
        color, depth = (np.array(stamps[s], dtype=np.int64) for s in ("color", "depth"))
        ci, di = associate(color / NS_PER_S, depth / NS_PER_S, slop)
        if not len(ci):
            raise DatasetError(f"{self.root}: no colour image has a depth image within {slop} s "
                               f"({len(color)} colour, {len(depth)} depth messages)")
        if len(ci) < len(color):
            log.info("%s: %d of %d colour images have no depth within %.3f s and are skipped",
                     self.root, len(color) - len(ci), len(color), slop)
        pairs = sorted(zip(color[ci].tolist(), depth[di].tolist()))
        truth = None
        if truth_t:
            order = np.argsort(truth_t, kind="stable")
            truth = (np.asarray(truth_t)[order], np.stack(truth_poses)[order])
        return pairs, truth, camera

    # ------------------------------------------------------------------ sequence
    @property
    def timestamps(self) -> np.ndarray:
        return np.array([c for c, _ in self._entries], dtype=np.float64) / NS_PER_S

    @property
    def gt_poses(self) -> np.ndarray | None:
        if self._truth is None:
            return None
        poses = [pose_at(*self._truth, t) for t in self.timestamps]
        return None if any(p is None for p in poses) else np.stack(poses)

    @property
    def gt_trajectory(self) -> tuple[np.ndarray, np.ndarray] | None:
        return self._truth

    def __len__(self) -> int:
        return len(self._entries)

    def load_raw(self, i: int) -> Frame:
        """Frame ``i`` as stored, streaming forward through the bag (restarting it for a backward step)."""
        if self._stream is None or self._stream.next_index > i:
            self._close_stream()
            reader = open_bag(self.root)
            self._stream = _Stream(reader, self._messages(reader, ("color", "depth")))
        wanted_color, wanted_depth = self._entries[i]
        color_msg, depth_msg = self._stream.take(wanted_color, wanted_depth)
        if color_msg is None:
            raise DatasetError(f"{self.root}: frame {i} vanished from the bag while reading")
        self._stream.next_index = i + 1
        if i == len(self) - 1:
            self._close_stream()
        where = f"{self.root}: frame {i} (t={wanted_color / NS_PER_S:.6f})"
        try:
            compressed = {s: self._connections[s].msgtype == COMPRESSED_IMAGE for s in ("color", "depth")}
            color = compressed_to_rgb(color_msg) if compressed["color"] else image_to_rgb(color_msg)
            depth, _ = compressed_depth_to_metres(depth_msg) if compressed["depth"] else depth_to_metres(depth_msg)
        except MessageError as exc:
            raise DatasetError(f"{where}: {exc}") from None
        camera = self._raw_camera
        for kind, shape in (("colour", color.shape), ("depth", depth.shape)):
            if shape[:2] != (camera.height, camera.width):
                raise DatasetError(f"{where}: the {kind} image is {shape[1]}x{shape[0]} but camera_info says "
                                   f"{camera.width}x{camera.height}")
        gt = pose_at(*self._truth, wanted_color / NS_PER_S) if self._truth is not None else None
        return Frame(i, wanted_color / NS_PER_S, color, depth, self._raw_camera, gt,
                     (wanted_depth - wanted_color) / NS_PER_S)

    def _close_stream(self) -> None:
        if self._stream is not None:
            self._stream.messages.close()  # first: a suspended read holds the storage's cursor
            self._stream.reader.close()
            self._stream = None

    def __del__(self):
        self._close_stream()


class _Stream:
    """A forward pass over the colour and depth messages, keeping those not yet wanted."""

    def __init__(self, reader: Reader, messages):
        self.reader, self.messages, self.next_index = reader, messages, 0
        self.pools: dict[str, dict[int, object]] = {"color": {}, "depth": {}}

    def take(self, color_ns: int, depth_ns: int):
        """The colour and depth messages of these stamps (None, None when the bag ends first)."""
        wanted = {"color": color_ns, "depth": depth_ns}
        pools = self.pools
        while color_ns not in pools["color"] or depth_ns not in pools["depth"]:
            try:
                stream, msg = next(self.messages)
            except StopIteration:
                return None, None
            ns = stamp_ns(msg)
            if ns >= wanted[stream]:  # earlier ones are frames left out by the selection
                pools[stream][ns] = msg
        for stream, stamp in wanted.items():  # nothing older is wanted again
            for old in [ns for ns in pools[stream] if ns < stamp]:
                del pools[stream][old]
        return pools["color"].pop(color_ns), pools["depth"].pop(depth_ns)
