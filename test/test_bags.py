"""rosbag2 conversion (hero-slam convert) and reading (hero-slam run --dataset bag), with rosbags."""

from __future__ import annotations

import itertools
import logging
import shutil
import sqlite3
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from realdata import TUM_FRAMES, make_scannet_folder, make_tum_folder, real_data
from rosbags.rosbag2 import Reader, Writer
from rosbags.rosbag2.metadata import QosDurability, QosReliability

from hero_slam_core import cli
from hero_slam_core.bags import messages
from hero_slam_core.bags.convert import (
    OPTICAL_IN_LINK,
    CompressedImages,
    _size,
    convert_sequence,
)
from hero_slam_core.bags.layout import (
    CAMERA_INFO,
    COMPRESSED_IMAGE,
    IMAGE,
    SENSOR_QOS,
    TYPESTORE,
    BagTopics,
)
from hero_slam_core.bags.sequence import BagSequence
from hero_slam_core.datasets import open_dataset
from hero_slam_core.datasets.replica import ReplicaSequence
from hero_slam_core.datasets.scannet import ScanNetSequence
from hero_slam_core.datasets.synthetic import SyntheticSequence, generate_sequence
from hero_slam_core.datasets.tum import TumSequence
from hero_slam_core.errors import DatasetError, UserError
from hero_slam_core.io import read_tum_trajectory, rvl
from hero_slam_core.io.message_fields import (
    camera_from_info,
    depth_to_metres,
    image_to_rgb,
    pose_matrix,
)

MM = 0.5e-3 + 1e-6  # 16UC1 millimetres: rounding error


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    root = generate_sequence(tmp_path_factory.mktemp("bags") / "room", n_frames=12, width=160, height=120, seed=0)
    return SyntheticSequence(root)


def read_back(bag: Path) -> dict[str, list]:
    """Every message by topic, deserialised with the Jazzy typestore (as a third-party tool would)."""
    out: dict[str, list] = {}
    with Reader(bag) as reader:
        for connection, t_ns, raw in reader.messages():
            msg = TYPESTORE.deserialize_cdr(raw, connection.msgtype)
            out.setdefault(connection.topic, []).append((t_ns, msg))
    return out


def assert_frames_match(source, bag_frames, depth_tolerance: float) -> None:
    assert len(source) == len(bag_frames)
    for a, b in zip(source, bag_frames):
        assert b.timestamp == pytest.approx(a.timestamp, abs=1e-9)
        assert b.depth_offset == pytest.approx(a.depth_offset, abs=1e-6)
        np.testing.assert_allclose(b.color, a.color, atol=0.5 / 255 + 1e-6)  # rgb8 quantisation
        np.testing.assert_allclose(b.depth, a.depth, atol=depth_tolerance)
        if a.gt_pose is not None:
            np.testing.assert_allclose(b.gt_pose, a.gt_pose, atol=1e-5)  # through a quaternion: re-orthonormalised


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
@pytest.mark.parametrize("encoding, tolerance", [("16UC1", MM), ("32FC1", 1e-7)])
def test_round_trip_of_the_synthetic_room(room, tmp_path, storage, encoding, tolerance):
    bag = tmp_path / "room_bag"
    summary = convert_sequence(room, bag, storage=storage, depth_encoding=encoding, progress=False,
                               source={"dataset": "synthetic"})
    assert summary.frames == len(room) and summary.size_bytes > 0 and summary.path == bag
    assert [p.name for p in tmp_path.iterdir()] == ["room_bag"]  # no scratch folder left
    topics = BagTopics()
    got = read_back(bag)
    assert {k: len(v) for k, v in got.items()} == {topics.color: 12, topics.depth: 12, topics.camera_info: 12,
                                                   topics.ground_truth: 12, topics.tf: 12, topics.tf_static: 1}
    stamps = [round(f.timestamp * 1e9) for f in room]
    for topic in (topics.color, topics.depth, topics.camera_info, topics.ground_truth):
        assert [t for t, _ in got[topic]] == stamps  # bag time = header stamp = the dataset's stamp
        assert [messages.stamp_ns(m) for _, m in got[topic]] == stamps
    for (_, color), (_, depth), (_, info), (_, truth), frame in zip(
            got[topics.color], got[topics.depth], got[topics.camera_info], got[topics.ground_truth], room):
        assert color.encoding == "rgb8" and depth.encoding == encoding
        assert color.header.frame_id == depth.header.frame_id == "camera_color_optical_frame"
        np.testing.assert_allclose(image_to_rgb(color), frame.color, atol=0.5 / 255 + 1e-6)
        np.testing.assert_allclose(depth_to_metres(depth)[0], frame.depth, atol=tolerance)
        assert camera_from_info(info) == room.camera and info.distortion_model == "plumb_bob"
        assert truth.header.frame_id == "world"
        np.testing.assert_allclose(pose_matrix(truth), frame.gt_pose, atol=1e-12)
    transform = got[topics.tf_static][0][1].transforms[0]
    assert (transform.header.frame_id, transform.child_frame_id) == ("camera_link", "camera_color_optical_frame")
    q = transform.transform.rotation
    np.testing.assert_allclose(pose_matrix(messages.PoseStamped(header=transform.header, pose=messages.Pose(
        position=messages.Point(x=0.0, y=0.0, z=0.0), orientation=q))), OPTICAL_IN_LINK, atol=1e-12)
    tf = got[topics.tf][3][1].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ("world", "camera_ground_truth")
    assert tf.transform.translation.x == pytest.approx(room[3].gt_pose[0, 3])

    with Reader(bag) as reader:
        qos = {c.topic: c.ext.offered_qos_profiles[0] for c in reader.connections}
    assert qos[topics.color] == SENSOR_QOS and qos[topics.color].reliability == QosReliability.BEST_EFFORT
    assert qos[topics.tf_static].durability == QosDurability.TRANSIENT_LOCAL
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["storage_identifier"] == storage
    assert info["custom_data"]["hero_slam.dataset"] == "synthetic"
    assert info["custom_data"]["hero_slam.depth_encoding"] == encoding
    assert "hero_slam.converter_version" in info["custom_data"]
    assert "hero_slam.end_s" not in info["custom_data"]  # no --end: to the last frame (not "None")
    # Jazzy's rosbag2 (0.26) reads metadata version 9, whose offered QoS is a list of policies by
    # name (a YAML string of numbers up to version 8, all Humble and Iron read).
    assert info["version"] == 9
    offered = {t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
               for t in info["topics_with_message_count"]}
    assert offered[topics.color][0]["reliability"] == "best_effort"
    assert offered[topics.tf_static][0]["durability"] == "transient_local"
    if storage == "sqlite3":  # the schema Jazzy's sqlite3 plugin creates and reads: version 4
        with sqlite3.connect(bag / info["relative_file_paths"][0]) as db:
            assert db.execute("SELECT schema_version FROM schema").fetchone()[0] == 4
            columns = {row[1] for row in db.execute("PRAGMA table_info(topics)")}
        assert {"offered_qos_profiles", "type_description_hash"} <= columns
    else:  # an MCAP file of the ros2 profile, ROS 2 message definitions as schemas
        start = (bag / info["relative_file_paths"][0]).read_bytes()[:64]
        # magic, then the header record: opcode 1, its length (8 bytes), the profile (4 + n bytes)
        assert start[:9] == b"\x89MCAP0\r\n\x01"
        assert start[21:21 + int.from_bytes(start[17:21], "little")] == b"ros2"

    sequence = BagSequence(bag)  # our reader gives back the source frames
    assert sequence.camera == room.camera and sequence.config_name == "synthetic"
    assert_frames_match(list(room), list(sequence), tolerance)
    np.testing.assert_allclose(sequence.gt_poses, room.gt_poses, atol=1e-12)


def test_real_tum_scannet_and_replica_frames_round_trip(tmp_path):
    real = real_data()
    folder = make_tum_folder(real, tmp_path / "rgbd_dataset_freiburg1_xyz", list(TUM_FRAMES))
    tum = TumSequence(folder)  # fr1: distorted raw images, undistorted by the reader
    for storage in ("sqlite3", "mcap"):
        bag = tmp_path / f"tum_{storage}"
        convert_sequence(tum, bag, storage=storage, progress=False, source={"dataset": "tum"})
        sequence = BagSequence(bag)
        assert sequence.camera == tum.camera and not sequence.camera.has_distortion
        assert_frames_match(list(tum), list(sequence), MM)  # TUM's 1/5000 m steps, rounded to mm

    # As the camera published them: distorted images, the distortion in camera_info's D. Read
    # back, the bag's reader undistorts them into the dataset reader's frames.
    bag = tmp_path / "tum_raw"
    convert_sequence(tum, bag, progress=False, source={"dataset": "tum"}, raw_images=True)
    topics = read_back(bag)
    info = topics["/camera/color/camera_info"][0][1]
    assert info.distortion_model == "plumb_bob" and tuple(info.d) == pytest.approx(tum.raw_camera.distortion)
    assert camera_from_info(info) == tum.raw_camera and tum.raw_camera.has_distortion
    raw = [tum.load_raw(i) for i in range(len(tum))]
    for frame, (_, image), (_, depth) in zip(raw, topics["/camera/color/image_raw"], topics["/camera/depth/image_raw"]):
        np.testing.assert_allclose(image_to_rgb(image), frame.color, atol=0.5 / 255 + 1e-6)  # not undistorted
        np.testing.assert_allclose(depth_to_metres(depth)[0], frame.depth, atol=MM)
    assert np.abs(raw[0].color - tum[0].color).max() > 0.2  # distortion does move fr1's pixels
    sequence = BagSequence(bag)
    assert sequence.camera == tum.camera and sequence.raw_camera == tum.raw_camera
    assert_frames_match(list(tum), list(sequence), MM)
    assert sequence.custom_data["images"] == "raw"

    scannet = ScanNetSequence(make_scannet_folder(real, tmp_path / "scene0000_00"))  # 3DMatch frames, one pose invalid
    bag = tmp_path / "scannet"
    convert_sequence(scannet, bag, storage="mcap", progress=False, source={"dataset": "scannet"})
    sequence = BagSequence(bag)
    assert len(sequence) == 3 and sequence.config_name == "scannet"
    assert_frames_match(list(scannet), list(sequence), MM)  # already millimetres: exact but for rounding

    replica = ReplicaSequence(real / "replica_office0" / "office0", end=4)
    bag = tmp_path / "replica"
    convert_sequence(replica, bag, depth_encoding="16UC1", progress=False, source={"dataset": "replica"})
    sequence = BagSequence(bag)
    assert sequence.camera == replica.camera and sequence.config_name == "replica"
    assert_frames_match(list(replica), list(sequence), MM)
    assert sequence.timestamps[1] - sequence.timestamps[0] == pytest.approx(1 / replica.fps)


def test_start_end_seconds_interval_and_the_cli(room, tmp_path, capsys):
    out = tmp_path / "part"
    status = cli.main(["convert", "synthetic", str(room.root), "--out", str(out), "--interval", "2",
                       "--start", "0.1", "--end", "0.3", "--storage", "mcap", "--quiet"])
    every_other = [f.timestamp for f in open_dataset("synthetic", room.root, interval=2)]  # 30 Hz room
    kept = [t for t in every_other if 0.1 - 1e-9 <= t - every_other[0] <= 0.3 + 1e-9]
    assert len(kept) == 3 and status == 0 and "3 frames" in capsys.readouterr().out  # t = 0.133, 0.2, 0.267
    np.testing.assert_allclose(BagSequence(out).timestamps, kept)
    info = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]["custom_data"]
    assert info["hero_slam.interval"] == "2" and info["hero_slam.source_path"] == str(room.root.resolve())
    assert (info["hero_slam.start_s"], info["hero_slam.end_s"]) == ("0.1", "0.3")

    # An existing output is refused (and left alone) unless --overwrite.
    before = sorted(p.name for p in out.iterdir())
    assert cli.main(["convert", "synthetic", str(room.root), "--out", str(out), "--quiet"]) == 2
    assert "exists" in capsys.readouterr().err and sorted(p.name for p in out.iterdir()) == before
    assert cli.main(["convert", "synthetic", str(room.root), "--out", str(out), "--overwrite", "--quiet"]) == 0
    assert len(BagSequence(out)) == len(room)
    assert cli.main(["convert", "synthetic", str(room.root), "--out", str(tmp_path / "x"), "--start", "5",
                     "--quiet"]) == 2
    assert "no frame between 5.0 s" in capsys.readouterr().err and not (tmp_path / "x").exists()
    for parent, why in ((tmp_path / "none", "does not exist"), (out / "metadata.yaml", "is not a folder")):
        assert cli.main(["convert", "synthetic", str(room.root), "--out", str(parent / "bag"), "--quiet"]) == 2
        assert f"the folder for {parent / 'bag'} {why}: {parent}" in capsys.readouterr().err


class BrokenSequence(SyntheticSequence):
    """Fails on its fifth frame, as an unreadable image would."""

    def load(self, i):
        if i == 4:
            raise DatasetError("frame 4 is unreadable")
        return super().load(i)


def test_a_failed_conversion_leaves_nothing_and_keeps_an_old_bag(room, tmp_path):
    out = tmp_path / "bag"
    with pytest.raises(DatasetError, match="frame 4"):
        convert_sequence(BrokenSequence(room.root), out, progress=False)
    assert list(tmp_path.iterdir()) == []
    convert_sequence(room, out, progress=False)
    with pytest.raises(DatasetError, match="frame 4"):
        convert_sequence(BrokenSequence(room.root), out, progress=False, overwrite=True)
    assert [p.name for p in tmp_path.iterdir()] == ["bag"] and len(BagSequence(out)) == len(room)


@pytest.mark.slow
def test_info_summarises_a_bag_as_ros2_bag_info_does(room, tmp_path, capsys):
    bag = tmp_path / "info_bag"
    convert_sequence(room, bag, storage="mcap", progress=False, source={"dataset": "synthetic"})
    assert cli.main(["info", str(bag)]) == 0
    lines = capsys.readouterr().out.splitlines()
    fields = {line[:19].strip(): line[19:] for line in lines if line[:19].strip()}
    assert fields["Files:"] == "info_bag.mcap" and fields["Storage id:"] == "mcap"
    assert fields["Metadata version:"] == "9"
    last = room.timestamps[-1] + max(f.depth_offset for f in room)  # the last message: a depth image
    assert float(fields["Duration:"].rstrip("s")) == pytest.approx(last - room.timestamps[0], abs=1e-6)
    topics = [line.strip() for line in lines if "Topic: " in line]
    assert len(topics) == 6  # colour, depth, camera_info, ground truth, /tf, /tf_static
    n = len(room)
    assert (f"Topic: /camera/color/image_raw | Type: sensor_msgs/msg/Image | Count: {n} | "
            "Serialization Format: cdr | QoS: best_effort, volatile, depth 5") in topics
    assert any(t.startswith("Topic: /tf_static ") and "Count: 1 " in t and "transient_local" in t for t in topics)
    assert int(fields["Messages:"]) == 5 * n + 1
    assert "hero_slam.dataset: synthetic" in "\n".join(lines)

    assert cli.main(["info", str(tmp_path / "missing")]) == 2
    assert "bag not found" in capsys.readouterr().err
    assert cli.main(["info", str(tmp_path)]) == 2
    assert "not a rosbag2 folder" in capsys.readouterr().err


def test_run_on_the_bag_gives_the_dataset_run_trajectory(room, tmp_path, capsys):
    """32FC1 depth is lossless, so the frames and the trajectory are the same. (16UC1's millimetre
    rounding moves depth by up to 0.5 mm: 0.004 mm of trajectory on a semireal TUM sequence, but
    here, at 160x120, it flips one keypoint decision and the trajectory differs by up to 5 mm.)"""
    bag = tmp_path / "bag"
    assert cli.main(["convert", "synthetic", str(room.root), "--out", str(bag), "--depth-encoding", "32FC1",
                     "--quiet"]) == 0
    common = ["--profile", "feature_metric", "--device", "cpu", "--quiet"]
    assert cli.main(["run", "--dataset", "synthetic", str(room.root), "--out", str(tmp_path / "a"), *common]) == 0
    assert cli.main(["run", "--dataset", "bag", str(bag), "--out", str(tmp_path / "b"), *common]) == 0
    ta, pa = read_tum_trajectory(tmp_path / "a" / "trajectory.txt")
    tb, pb = read_tum_trajectory(tmp_path / "b" / "trajectory.txt")
    np.testing.assert_allclose(tb, ta, atol=1e-6)
    assert np.linalg.norm(pb[:, :3, 3] - pa[:, :3, 3], axis=1).max() < 1e-3
    assert "ATE RMSE" in capsys.readouterr().out.splitlines()[-1]  # ground truth came along


def write_bag(path: Path, streams: dict[str, tuple[str, list]]) -> None:
    """A bag of our own making: topic -> (type, [(ns, message)])."""
    with Writer(path, version=9) as writer:
        for topic, (msgtype, items) in streams.items():
            conn = writer.add_connection(topic, msgtype, typestore=TYPESTORE)
            for ns, msg in items:
                writer.write(conn, ns, bytes(TYPESTORE.serialize_cdr(msg, msgtype)))


def test_bad_bags_give_clear_errors(room, tmp_path, capsys):
    frame = room[0]
    info = messages.camera_info(room.camera, 10, "cam")
    color = messages.rgb_image(frame.color, 10, "cam")
    depth = messages.depth_image(frame.depth, 10, "cam", "16UC1")

    with pytest.raises(DatasetError, match="dataset folder not found"):
        BagSequence(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="not a rosbag2 folder"):
        BagSequence(tmp_path / "empty")

    other = tmp_path / "other_topics"
    write_bag(other, {"/rgb": (IMAGE, [(10, color)]), "/d": (IMAGE, [(10, depth)]), "/info": (CAMERA_INFO, [(10, info)])})
    with pytest.raises(DatasetError) as caught:
        BagSequence(other)
    text = str(caught.value)
    assert "/rgb [sensor_msgs/msg/Image]" in text and "--bag-topics" in text and "color (/camera/color/image_raw)" in text
    mapped = BagSequence(other, topics=BagTopics.parse("color=/rgb,depth=/d,camera_info=/info"))
    assert len(mapped) == 1 and mapped.config_name == "tum" and mapped.gt_poses is None
    np.testing.assert_allclose(mapped[0].depth, frame.depth, atol=MM)
    assert cli.main(["run", "--dataset", "bag", str(other), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "--bag-topics" in capsys.readouterr().err
    with pytest.raises(DatasetError, match="bad topic mapping"):
        BagTopics.parse("colour=/rgb")

    wrong_type = tmp_path / "wrong_type"
    write_bag(wrong_type, {"/camera/color/image_raw": (CAMERA_INFO, [(10, info)]),
                           "/camera/depth/image_raw": (IMAGE, [(10, depth)]),
                           "/camera/color/camera_info": (CAMERA_INFO, [(10, info)])})
    with pytest.raises(DatasetError, match="carries sensor_msgs/msg/CameraInfo, expected sensor_msgs/msg/Image"):
        BagSequence(wrong_type)

    small = messages.camera_info(room.camera.with_size(80, 60), 10, "cam")
    mismatch = tmp_path / "mismatch"
    write_bag(mismatch, {"/camera/color/camera_info": (CAMERA_INFO, [(10, small)]),
                         "/camera/color/image_raw": (IMAGE, [(11, color)]),
                         "/camera/depth/image_raw": (IMAGE, [(11, depth)])})
    with pytest.raises(DatasetError, match="image is 160x120 but camera_info says 80x60"):
        BagSequence(mismatch)

    truncated = tmp_path / "truncated"
    convert_sequence(room, truncated, progress=False)
    db = next(truncated.glob("*.db3"))
    db.write_bytes(db.read_bytes()[: db.stat().st_size // 3])
    with pytest.raises(UserError):
        list(BagSequence(truncated))
    shutil.rmtree(truncated)


def test_a_bag_of_compressed_topics_reads_as_its_raw_frames(room, tmp_path, caplog):
    """image_transport's compressed colour (PNG of BGR) and compressedDepth (PNG or RVL of 16UC1
    behind the 12-byte header) in place of the raw topics (mapped with --bag-topics): the same frames,
    bit for bit; a compressed frame of the wrong size costs that frame only, naming it."""
    raw, bag = tmp_path / "raw", tmp_path / "compressed"
    convert_sequence(room, raw, progress=False)
    kind = TYPESTORE.types[COMPRESSED_IMAGE]
    topics = {BagTopics().color: "/camera/color/image_raw/compressed",
              BagTopics().depth: "/camera/depth/image_raw/compressedDepth"}
    colour_count, depth_count = 0, itertools.count()
    with Reader(raw) as reader, Writer(bag, version=9) as writer:
        out = {}
        for c in reader.connections:
            compressed = c.topic in topics
            out[c.id] = writer.add_connection(topics.get(c.topic, c.topic), COMPRESSED_IMAGE if compressed
                                              else c.msgtype, typestore=TYPESTORE)
        for connection, t_ns, data in reader.messages():
            if connection.topic in topics:
                msg = TYPESTORE.deserialize_cdr(data, connection.msgtype)
                pixels = msg.data.reshape(msg.height, msg.width, -1)
                if connection.topic == BagTopics().color:
                    colour_count += 1
                    if colour_count == 3:
                        pixels = pixels[:-1]  # one row short
                    encoded = cv2.imencode(".png", np.ascontiguousarray(pixels[..., ::-1]))[1]
                    msg = kind(header=msg.header, format="rgb8; png compressed bgr8", data=encoded.reshape(-1))
                elif next(depth_count) % 2:  # compressedDepth's two layouts, in turn: RVL (width, height, stream) ...
                    units = pixels.view(np.uint16)[..., 0]
                    stream = struct.pack("<II", msg.width, msg.height) + rvl.encode(units)
                    msg = kind(header=msg.header, format="16UC1; compressedDepth rvl",
                               data=np.frombuffer(bytes(12) + stream, np.uint8))
                else:  # ... and PNG
                    encoded = cv2.imencode(".png", pixels.view(np.uint16)[..., 0])[1]
                    msg = kind(header=msg.header, format="16UC1; compressedDepth png",
                               data=np.concatenate([np.zeros(12, np.uint8), encoded.reshape(-1)]))
                data = bytes(TYPESTORE.serialize_cdr(msg, COMPRESSED_IMAGE))
            writer.write(out[connection.id], t_ns, data)
    mapped = BagTopics.parse("color=/camera/color/image_raw/compressed,depth=/camera/depth/image_raw/compressedDepth")
    plain, packed = BagSequence(raw), BagSequence(bag, topics=mapped)
    assert len(packed) == len(plain) and packed.camera == plain.camera
    for i in (0, 1, 3, len(plain) - 1):
        np.testing.assert_array_equal(packed[i].color, plain[i].color)
        np.testing.assert_array_equal(packed[i].depth, plain[i].depth)
    with pytest.raises(DatasetError, match=r"frame 2 \(t=.*\): the colour image is 160x119 but camera_info says "
                                            r"160x120"):
        packed[2]


@pytest.mark.parametrize("encoding, codecs", [
    ("16UC1", CompressedImages("png", 95, "rvl")),  # lossless both
    ("16UC1", CompressedImages("jpeg", 90, "png")),
    ("32FC1", CompressedImages("png", 95, "rvl")),  # quantised inverse depth
])
def test_a_compressed_conversion_reads_back_as_its_raw_one(room, tmp_path, caplog, encoding, codecs):
    """--image-transport compressed: the images on <colour>/compressed and <depth>/compressedDepth
    (CompressedImage, formats as image_transport writes them); reading the bag with the default
    topics finds those forms (a driver's bag often has nothing else) and gives the raw bag's
    frames: exactly where both codecs are lossless, JPEG colour within its loss, 32FC1's
    inverse depth within its quantisation."""
    raw, packed = tmp_path / "raw", tmp_path / "packed"
    convert_sequence(room, raw, depth_encoding=encoding, progress=False)
    convert_sequence(room, packed, depth_encoding=encoding, progress=False, compressed=codecs)
    got = read_back(packed)
    topics = BagTopics()
    assert topics.color not in got and topics.depth not in got
    colour, depth = got[topics.color + "/compressed"][0][1], got[topics.depth + "/compressedDepth"][0][1]
    assert colour.format == f"rgb8; {codecs.colour} compressed bgr8"
    assert depth.format == f"{encoding}; compressedDepth {codecs.depth}"
    with caplog.at_level(logging.INFO):
        plain, frames = BagSequence(raw), BagSequence(packed)
    assert "reading its image_transport form /camera/color/image_raw/compressed" in caplog.text
    assert len(frames) == len(plain) and frames.camera == plain.camera
    for i in (0, 5, len(plain) - 1):
        a, b = plain[i], frames[i]
        if codecs.colour == "png":
            np.testing.assert_array_equal(b.color, a.color)
        else:  # JPEG of the room's sensor noise: 5-6 levels off on average (RGB and BGR swapped: 22)
            assert np.abs(b.color - a.color).mean() < 8 / 255
        if encoding == "16UC1":
            np.testing.assert_array_equal(b.depth, a.depth)
        else:  # one quantisation step of v = A / z + B at z: z^2 / A
            step = a.depth**2 / (100 * 101)
            assert np.all(np.abs(b.depth - a.depth) <= step + 1e-6) and np.array_equal(b.depth > 0, a.depth > 0)
    if codecs.colour == "jpeg":
        assert _size(packed) < 0.5 * _size(raw)


def test_unknown_codecs_are_refused_before_anything_is_written(room, tmp_path):
    for codecs, match in ((CompressedImages("webp"), "unknown colour codec 'webp'"),
                          (CompressedImages(depth="zstd"), "unknown depth codec 'zstd'"),
                          (CompressedImages(jpeg_quality=0), r"JPEG quality must lie in \[1, 100\], got 0")):
        with pytest.raises(UserError, match=match):
            convert_sequence(room, tmp_path / "bag", progress=False, compressed=codecs)
    assert not list(tmp_path.iterdir())


def test_a_corrupt_message_or_a_bad_image_costs_its_frame_only(room, tmp_path, caplog):
    """Copied from a converted bag: frame 4's colour record is not valid CDR (skipped when the bag
    is scanned, with a warning naming the topic) and frame 8's depth has too few bytes for its
    size (skipped by the run, naming the frame); every other frame is tracked and written."""
    import json

    good, bag = tmp_path / "good", tmp_path / "bag"
    convert_sequence(room, good, progress=False)
    color_topic, depth_topic = BagTopics().color, BagTopics().depth
    counts = {color_topic: 0, depth_topic: 0}
    with Reader(good) as reader, Writer(bag, version=9) as writer:
        out = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=TYPESTORE) for c in reader.connections}
        for connection, t_ns, raw in reader.messages():
            index = counts.get(connection.topic)
            if index is not None:
                counts[connection.topic] += 1
            if connection.topic == color_topic and index == 4:
                raw = b"\x00\x01\x00\x00not an image"
            elif connection.topic == depth_topic and index == 8:
                msg = TYPESTORE.deserialize_cdr(raw, connection.msgtype)
                msg.data = msg.data[: len(msg.data) // 2]
                raw = bytes(TYPESTORE.serialize_cdr(msg, connection.msgtype))
            writer.write(out[connection.id], t_ns, raw)
    result = tmp_path / "out"
    with caplog.at_level("WARNING"):
        code = cli.main(["run", "--dataset", "bag", str(bag), "--out", str(result), "--profile", "feature_metric",
                         "--device", "cpu", "--quiet"])
    assert code == 0
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert any(f"a {color_topic} message" in w and "cannot be decoded and is skipped" in w for w in warnings), warnings
    # Frame 8 of the bag is frame 7 of the sequence (frame 4 is gone); its depth data is half its size.
    assert any(w.startswith("frame 7 skipped:") and "depth" in w for w in warnings), warnings
    assert len(np.loadtxt(result / "trajectory.txt", ndmin=2)) == len(room) - 2
    metrics = json.loads((result / "metrics.json").read_text())
    assert metrics["states"]["skipped"] == 1 and metrics["frames_seen"] == len(room) - 1
