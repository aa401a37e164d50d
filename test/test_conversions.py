"""Message <-> numpy conversions for the ROS nodes (no ROS graph needed)."""

from __future__ import annotations

import struct
import time

import cv2
import numpy as np
import pytest
import torch
from builtin_interfaces.msg import Time
from nav_msgs.msg import Path
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointField
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray

from hero_slam_core.geometry import PinholeCamera, se3_exp
from hero_slam_core.io import rvl
from hero_slam_ros import conversions as conv
from hero_slam_ros import mesh_markers as mesh
from hero_slam_ros.conversions import MessageError

STAMP = Time(sec=1_700_000_000, nanosec=123_456_789)


def raw_image(pixels: np.ndarray, encoding: str, pad: int = 0, bigendian: bool = False) -> Image:
    """An Image built by hand: rows padded with ``pad`` garbage bytes."""
    h, w = pixels.shape[:2]
    dtype = pixels.dtype.newbyteorder(">" if bigendian else "<")
    rows = pixels.astype(dtype).reshape(h, -1).view(np.uint8)
    padded = np.hstack([rows, np.full((h, pad), 0xAB, np.uint8)])
    return Image(
        height=h, width=w, encoding=encoding, is_bigendian=int(bigendian),
        step=padded.shape[1], data=padded.tobytes(),
    )


# ----------------------------------------------------------------------------- colour


@pytest.mark.parametrize("pad", [0, 7])
@pytest.mark.parametrize(
    "encoding, channels, to_rgb",
    [
        ("rgb8", 3, lambda p: p),
        ("bgr8", 3, lambda p: p[..., ::-1]),
        ("rgba8", 4, lambda p: p[..., :3]),
        ("bgra8", 4, lambda p: p[..., 2::-1]),
        ("mono8", 1, lambda p: np.repeat(p, 3, axis=2)),
    ],
)
def test_colour_encodings_decode_with_padded_rows(encoding, channels, to_rgb, pad):
    pixels = np.random.default_rng(0).integers(0, 256, (4, 5, channels), dtype=np.uint8)
    rgb = conv.image_to_rgb(raw_image(pixels, encoding, pad))
    assert rgb.dtype == np.float32 and rgb.shape == (4, 5, 3)
    assert rgb.flags["C_CONTIGUOUS"]  # pixels interleaved: what every later pass over the image reads
    np.testing.assert_array_equal(np.rint(rgb * 255), to_rgb(pixels))


@pytest.mark.parametrize("encoding, channels, to_rgb", [
    ("rgb8", 3, lambda p: p), ("bgra8", 4, lambda p: p[..., 2::-1]), ("mono8", 1, lambda p: np.repeat(p, 3, axis=2)),
])
def test_binned_colour_averages_each_block_of_the_stored_pixels(encoding, channels, to_rgb):
    """Binning happens on the stored 8 bits, before the conversion to RGB floats; a partial
    block at the edge (a 5th column, a 7th row) is cropped."""
    pixels = np.random.default_rng(0).integers(0, 256, (7, 5, channels), dtype=np.uint8)
    rgb = conv.image_to_rgb(raw_image(pixels, encoding, pad=3), binning=2)
    assert rgb.shape == (3, 2, 3) and rgb.flags["C_CONTIGUOUS"]
    blocks = to_rgb(pixels)[:6, :4].astype(np.float64).reshape(3, 2, 2, 2, 3).mean((1, 3))
    np.testing.assert_allclose(rgb * 255, blocks, atol=0.5 + 1e-4)  # rounded to 8 bits


@pytest.mark.parametrize("bigendian", [False, True])
def test_mono16_honours_byte_order(bigendian):
    pixels = np.array([[[0], [1]], [[0x1234], [65535]]], dtype=np.uint16)
    rgb = conv.image_to_rgb(raw_image(pixels, "mono16", pad=2, bigendian=bigendian))
    np.testing.assert_allclose(rgb, np.repeat([[[0], [1 / 65535]], [[0x1234 / 65535], [1]]], 3, axis=2), rtol=1e-6)


def test_rgb_image_round_trip_is_exact():
    color = np.random.default_rng(1).integers(0, 256, (6, 4, 3)) / 255.0
    msg = conv.rgb_image(color, STAMP, "camera_color_optical_frame")
    assert (msg.encoding, msg.step, msg.height, msg.width) == ("rgb8", 12, 6, 4)
    assert msg.header.frame_id == "camera_color_optical_frame" and msg.header.stamp == STAMP
    np.testing.assert_array_equal(conv.image_to_rgb(msg), color.astype(np.float32))


# ----------------------------------------------------------------------------- compressed


def compressed(pixels: np.ndarray, fmt: str, extension: str = ".png", header: bytes = b"") -> CompressedImage:
    """A CompressedImage as image_transport's publishers write it (``header``: compressedDepth's)."""
    ok, data = cv2.imencode(extension, pixels)
    assert ok
    return CompressedImage(header=Header(stamp=STAMP), format=fmt, data=header + data.tobytes())


def inverse_depth_header(quantisation: float = 100.0, depth_max: float = 10.0) -> tuple[bytes, float, float]:
    """compressed_depth_image_transport's defaults: A = q (q + 1), B = 1 - A / depth_max."""
    a = quantisation * (quantisation + 1)
    b = 1 - a / depth_max
    return struct.pack("<iff", 0, a, b), a, b


def test_compressed_colour_decodes_bgr_png_exactly_and_jpeg_closely():
    rgb = np.random.default_rng(0).integers(0, 256, (6, 8, 3), dtype=np.uint8)
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    png = conv.compressed_to_rgb(compressed(bgr, "rgb8; png compressed bgr8"))
    assert png.dtype == np.float32 and png.flags["C_CONTIGUOUS"]
    np.testing.assert_array_equal(np.rint(png * 255), rgb)
    smooth = cv2.GaussianBlur(bgr, (0, 0), 2)
    jpeg = conv.compressed_to_rgb(compressed(smooth, "bgr8; jpeg compressed bgr8", ".jpg"))
    assert np.abs(jpeg * 255 - smooth[..., ::-1]).mean() < 4
    grey = conv.compressed_to_rgb(compressed(rgb[..., 0], "mono8; png compressed mono8"))
    np.testing.assert_array_equal(np.rint(grey * 255), np.repeat(rgb[..., :1], 3, axis=2))


def test_compressed_depth_decodes_millimetres_and_quantised_inverse_depth():
    mm = np.array([[1000, 1234, 0], [4500, 1, 500]], dtype=np.uint16)
    depth, invalid = conv.compressed_depth_to_metres(compressed(mm, "16UC1; compressedDepth png",
                                                                header=struct.pack("<iff", 0, 0, 0)))
    np.testing.assert_allclose(depth, mm / 1000.0, rtol=1e-6)
    assert invalid == 0
    header, a, b = inverse_depth_header()
    metres = np.array([[0.5, 1.0, 2.0], [4.0, 9.0, 0.0]], dtype=np.float32)
    stored = np.where(metres > 0, a / np.maximum(metres, 1e-6) + b, 0).astype(np.uint16)
    depth, _ = conv.compressed_depth_to_metres(compressed(stored, "32FC1; compressedDepth png", header=header))
    assert depth[1, 2] == 0  # no depth stays missing
    np.testing.assert_allclose(depth[metres > 0], metres[metres > 0], rtol=metres.max() / a * 1.5)  # quantisation


def rvl_depth(stored: np.ndarray, fmt: str, header: bytes = bytes(12)) -> CompressedImage:
    """compressedDepth's RVL layout: the 12-byte header, width and height (uint32), the RVL stream."""
    h, w = stored.shape
    return CompressedImage(header=Header(stamp=STAMP), format=fmt,
                           data=header + struct.pack("<II", w, h) + rvl.encode(stored))


def test_rvl_compressed_depth_decodes_millimetres_and_quantised_inverse_depth():
    """As the PNG layout: 16UC1 millimetres exactly; 32FC1 as quantised inverse depth, 0 missing."""
    mm = np.array([[1000, 1234, 0], [4500, 1, 500]], dtype=np.uint16)
    depth, invalid = conv.compressed_depth_to_metres(rvl_depth(mm, "16UC1; compressedDepth rvl"))
    np.testing.assert_allclose(depth, mm / 1000.0, rtol=1e-6)
    assert invalid == 0 and depth.shape == (2, 3)
    header, a, b = inverse_depth_header()
    metres = np.array([[0.5, 1.0, 2.0], [4.0, 9.0, 0.0]], dtype=np.float32)
    stored = np.where(metres > 0, a / np.maximum(metres, 1e-6) + b, 0).astype(np.uint16)
    png, _ = conv.compressed_depth_to_metres(compressed(stored, "32FC1; compressedDepth png", header=header))
    packed, _ = conv.compressed_depth_to_metres(rvl_depth(stored, "32FC1; compressedDepth rvl", header))
    np.testing.assert_array_equal(packed, png)
    assert packed[1, 2] == 0
    # The older format with no compression named is PNG, as the transport reads it.
    older, _ = conv.compressed_depth_to_metres(compressed(mm, "16UC1; compressedDepth", header=bytes(12)))
    np.testing.assert_array_equal(older, depth)


@pytest.mark.parametrize("message, match", [
    (lambda: rvl_depth(np.zeros((2, 0), np.uint16), "16UC1; compressedDepth rvl"), "reports size 0x2"),
    (lambda: CompressedImage(format="16UC1; compressedDepth rvl", data=bytes(16)), "no size"),
    (lambda: CompressedImage(format="16UC1; compressedDepth rvl", data=bytes(12) + struct.pack("<II", 3, 2)
                             + rvl.encode(np.ones(4, np.uint16))), "RVL compressed depth image 3x2: RVL stream ends"),
    (lambda: compressed(np.zeros((2, 2), np.uint16), "16UC1; compressedDepth zstd", header=bytes(12)),
     "unknown compression"),
    (lambda: CompressedImage(format="16UC1; compressedDepth png", data=bytes(12)), "no image after the 12-byte"),
    (lambda: CompressedImage(format="16UC1; compressedDepth png", data=bytes(40)), "cannot decode the compressed"),
    (lambda: compressed(np.zeros((2, 2), np.uint8), "mono8; compressedDepth png", header=bytes(12)),
     "unsupported compressed depth encoding 'mono8'"),
    (lambda: compressed(np.zeros((2, 2), np.uint8), "16UC1; compressedDepth png", header=bytes(12)),
     "not 16-bit single-channel"),
])
def test_malformed_compressed_depth_is_named(message, match):
    with pytest.raises(conv.MessageError, match=match):
        conv.compressed_depth_to_metres(message())


def test_truncated_compressed_colour_is_named():
    whole = compressed(np.zeros((4, 4, 3), np.uint8), "bgr8; jpeg compressed bgr8", ".jpg")
    with pytest.raises(conv.MessageError, match="cannot decode the compressed colour image"):
        conv.compressed_to_rgb(CompressedImage(format=whole.format, data=bytes(whole.data)[:20]))


# ----------------------------------------------------------------------------- depth


def test_16uc1_is_millimetres_unless_scaled():
    mm = np.array([[1000, 1234, 0], [65535, 1, 500]], dtype=np.uint16)
    depth, invalid = conv.depth_to_metres(raw_image(mm, "16UC1", pad=4))
    np.testing.assert_allclose(depth, [[1.0, 1.234, 0.0], [65.535, 0.001, 0.5]], rtol=1e-6)
    assert depth.dtype == np.float32 and invalid == 0
    # e.g. a camera reporting 0.1 mm units
    depth, _ = conv.depth_to_metres(raw_image(mm, "16UC1", bigendian=True), depth_scale=1e-4)
    np.testing.assert_allclose(depth[0], [0.1, 0.1234, 0.0], rtol=1e-6)


def test_32fc1_invalid_depths_become_zero_and_are_counted():
    metres = np.array([[1.5, np.nan, np.inf], [-np.inf, -0.2, 0.75]], dtype=np.float32)
    depth, invalid = conv.depth_to_metres(raw_image(metres, "32FC1", pad=4))
    np.testing.assert_array_equal(depth, [[1.5, 0, 0], [0, 0, 0.75]])
    assert invalid == 4


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, -0.2])
def test_one_invalid_32fc1_depth_among_good_ones_is_found(bad):
    """Images without invalid depths skip the per-pixel mask; a single bad pixel must not."""
    metres = np.full((48, 64), 1.25, dtype=np.float32)
    metres[17, 33] = bad
    depth, invalid = conv.depth_to_metres(raw_image(metres, "32FC1"))
    assert invalid == 1 and depth[17, 33] == 0 and np.count_nonzero(depth) == 48 * 64 - 1


def test_depth_image_round_trips_and_zeroes_what_16uc1_cannot_hold():
    metres = np.array([[0.5, 1.234, np.nan], [-1.0, 70.0, 3.0]])
    msg = conv.depth_image(metres, STAMP, "depth")
    assert (msg.encoding, msg.step) == ("16UC1", 6)
    depth, invalid = conv.depth_to_metres(msg)
    np.testing.assert_allclose(depth, [[0.5, 1.234, 0], [0, 0, 3.0]], rtol=1e-6)
    assert invalid == 0  # already zero: 16UC1's own "no data"
    msg = conv.depth_image(metres, STAMP, "depth", encoding="32FC1")
    depth, invalid = conv.depth_to_metres(msg)
    np.testing.assert_allclose(depth, [[0.5, 1.234, 0], [0, 70.0, 3.0]], rtol=1e-6)
    assert invalid == 2


@pytest.mark.parametrize(
    "msg, convert, problem",
    [
        (raw_image(np.zeros((2, 2, 1), np.uint8), "yuv422"), conv.image_to_rgb, r"'yuv422'.*rgb8, bgr8"),
        (raw_image(np.zeros((2, 2), np.uint16), "rgb8"), conv.depth_to_metres, r"'rgb8'.*16UC1, 32FC1"),
        (Image(height=2, width=4, encoding="rgb8", step=10, data=bytes(20)), conv.image_to_rgb, r"step 10.*12"),
        (Image(height=2, width=4, encoding="16UC1", step=8, data=bytes(15)), conv.depth_to_metres, r"15 bytes.*16"),
        (Image(height=0, width=4, encoding="rgb8", step=12), conv.image_to_rgb, r"zero size \(4x0\)"),
    ],
)
def test_malformed_images_raise_message_error_naming_the_problem(msg, convert, problem):
    with pytest.raises(MessageError, match=problem):
        convert(msg)


# ----------------------------------------------------------------------------- camera


@pytest.mark.parametrize(
    "distortion, model",
    [((), "plumb_bob"), ((0.1, -0.2, 0.001, 0.002, 0.03), "plumb_bob"),
     ((0.1, -0.2, 0.001, 0.002, 0.03, 0.4, 0.05, 0.006), "rational_polynomial")],
)
def test_camera_info_round_trip(distortion, model):
    camera = PinholeCamera(525.0, 526.0, 319.5, 239.5, 640, 480, distortion)
    msg = conv.camera_info(camera, STAMP, "camera_color_optical_frame")
    assert msg.distortion_model == model
    assert list(msg.k) == [525.0, 0, 319.5, 0, 526.0, 239.5, 0, 0, 1]
    assert list(msg.p) == [525.0, 0, 319.5, 0, 0, 526.0, 239.5, 0, 0, 0, 1, 0]
    assert conv.camera_from_info(msg) == camera


def info(d, model="plumb_bob", fx=500.0, width=640):
    return CameraInfo(width=width, height=480, k=[fx, 0, 320, 0, fx, 240, 0, 0, 1], d=d, distortion_model=model)


def test_camera_from_info_distortion_cases():
    assert conv.camera_from_info(info([0.0] * 4, model="equidistant")).distortion == ()
    assert conv.camera_from_info(info([])).distortion == ()
    # rational_polynomial with k4..k6 zero is plumb_bob; short D is zero-padded
    assert conv.camera_from_info(info([0.1, 0.2, 0, 0, 0.3, 0, 0, 0], "rational_polynomial")).distortion == (
        0.1, 0.2, 0, 0, 0.3)
    assert conv.camera_from_info(info([0.1, 0.2, 0.01, 0.02])).distortion == (0.1, 0.2, 0.01, 0.02, 0.0)


@pytest.mark.parametrize(
    "msg, problem",
    [
        (info([0.1, 0, 0, 0], model="equidistant"), r"'equidistant'.*plumb_bob, rational_polynomial"),
        (info([0.1, 0, 0, 0, 0, 0.2]), r"plumb_bob takes 5 coefficients, D has 6"),
        (info([], fx=0.0), r"focal length \(fx=0.0"),
        (info([], width=0), r"zero size \(0x480\)"),
    ],
)
def test_bad_camera_info_raises_message_error(msg, problem):
    with pytest.raises(MessageError, match=problem):
        conv.camera_from_info(msg)


# ----------------------------------------------------------------------------- poses

YAW_90 = np.array([[0.0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]])


def test_pose_and_transform_carry_translation_xyzw_quaternion_and_frames():
    pose = conv.pose_stamped(YAW_90, STAMP, "map")
    assert pose.header.frame_id == "map" and pose.header.stamp == STAMP
    p, q = pose.pose.position, pose.pose.orientation
    assert (p.x, p.y, p.z) == (1, 2, 3)
    np.testing.assert_allclose([q.x, q.y, q.z, q.w], [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)
    tf = conv.transform_stamped(YAW_90, STAMP, "odom", "camera_link")
    assert (tf.header.frame_id, tf.child_frame_id) == ("odom", "camera_link")
    t, r = tf.transform.translation, tf.transform.rotation
    assert (t.x, t.y, t.z) == (1, 2, 3) and (r.z, r.w) == (q.z, q.w)
    # The tracker converts the rotation once per frame and hands the Pose to the other outputs.
    assert conv.transform_from_pose(pose, "camera_link").header.frame_id == "map"
    shared = conv.odometry(YAW_90, STAMP, "odom", "camera_link", pose_msg=pose.pose)
    assert shared.pose.pose == conv.odometry(YAW_90, STAMP, "odom", "camera_link").pose.pose == pose.pose


def test_odometry_twist_is_in_the_child_frame():
    previous = YAW_90.copy()
    moved = YAW_90.copy()
    moved[0, 3] += 0.1  # 0.1 m along the odom x axis, which is the child's -y axis
    stamp = conv.seconds_to_stamp(10.1)
    odom = conv.odometry(moved, stamp, "odom", "camera_link", twist_from=(previous, 10.0))
    assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "camera_link")
    lin, ang = odom.twist.twist.linear, odom.twist.twist.angular
    np.testing.assert_allclose([lin.x, lin.y, lin.z], [0, -1, 0], atol=1e-9)
    np.testing.assert_allclose([ang.x, ang.y, ang.z], [0, 0, 0], atol=1e-12)
    # Turning 0.1 rad about the camera's own z in 0.1 s while moving 0.1 m along its x.
    # The constant body twist (v, w) = ((1, 0, 0), (0, 0, 1)) for 0.1 s.
    step = se3_exp(torch.tensor([0, 0, 0.1, 0.1, 0, 0], dtype=torch.float64)).numpy()
    np.testing.assert_allclose(step[:2, :2], [[np.cos(0.1), -np.sin(0.1)], [np.sin(0.1), np.cos(0.1)]])
    odom = conv.odometry(previous @ step, stamp, "odom", "camera_link", twist_from=(previous, 10.0))
    lin, ang = odom.twist.twist.linear, odom.twist.twist.angular
    np.testing.assert_allclose([lin.x, lin.y, lin.z, ang.x, ang.y, ang.z], [1, 0, 0, 0, 0, 1], atol=1e-9)


def test_odometry_covariance_follows_tracking_state():
    for state, variance in [("ok", 1e-4), ("weak", 1e-2), ("lost", 1e6)]:
        odom = conv.odometry(YAW_90, STAMP, "odom", "base", state=state, twist_from=(YAW_90, 1.7e9))
        cov = odom.pose.covariance.reshape(6, 6)
        np.testing.assert_array_equal(cov, np.eye(6) * variance)
        np.testing.assert_array_equal(odom.twist.covariance.reshape(6, 6), np.eye(6) * variance)
    odom = conv.odometry(YAW_90, STAMP, "odom", "base")  # no previous pose: twist unknown
    assert odom.twist.covariance[0] == 1e6 and odom.pose.covariance[0] == 1e-4
    with pytest.raises(ValueError, match="unknown tracking state 'confused'"):
        conv.odometry(YAW_90, STAMP, "odom", "base", state="confused")
    with pytest.raises(ValueError, match="dt="):
        conv.odometry(YAW_90, STAMP, "odom", "base", twist_from=(YAW_90, 1.8e9))


def test_append_path_keeps_the_newest_poses():
    path = Path()
    for k in range(7):
        conv.append_path(path, conv.pose_stamped(np.eye(4), Time(sec=k), "map"), max_length=5)
    assert [p.header.stamp.sec for p in path.poses] == [2, 3, 4, 5, 6]
    assert path.header.frame_id == "map" and path.header.stamp.sec == 6


# ----------------------------------------------------------------------------- time


@pytest.mark.parametrize(
    "seconds, sec, nanosec",
    [(1.999999999, 1, 999_999_999), (1.9999999999, 2, 0), (1e-9, 0, 1), (-1e-9, -1, 999_999_999),
     (-0.5, -1, 500_000_000), (0.0, 0, 0), (2**31 - 1, 2**31 - 1, 0)],
)
def test_seconds_to_stamp_edges(seconds, sec, nanosec):
    t = conv.seconds_to_stamp(seconds)
    assert (t.sec, t.nanosec) == (sec, nanosec)


def test_stamp_conversions_are_exact_to_the_nanosecond():
    assert conv.stamp_to_seconds(Time(sec=1, nanosec=1)) == 1.000000001
    rng = np.random.default_rng(0)
    for ns in rng.integers(-(2**22) * 10**9, 2**22 * 10**9, 2000).tolist():
        t = conv.ns_to_stamp(ns)
        assert conv.stamp_to_ns(t) == ns
        assert conv.stamp_to_ns(conv.seconds_to_stamp(conv.stamp_to_seconds(t))) == ns
    # Epoch stamps: exact through integers, within a float's ~240 ns through seconds.
    assert conv.stamp_to_ns(conv.ns_to_stamp(conv.stamp_to_ns(STAMP))) == 1_700_000_000_123_456_789
    assert abs(conv.stamp_to_ns(conv.seconds_to_stamp(conv.stamp_to_seconds(STAMP))) - conv.stamp_to_ns(STAMP)) <= 120
    with pytest.raises(MessageError, match="int32"):
        conv.seconds_to_stamp(2.0**31)
    with pytest.raises(MessageError, match="non-finite"):
        conv.seconds_to_stamp(float("nan"))


# ----------------------------------------------------------------------------- point clouds


def test_point_cloud2_round_trip_and_packed_rgb_layout():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(50, 3)).astype(np.float32)
    colors = rng.integers(0, 256, (50, 3), dtype=np.uint8)
    colors[0] = (0x12, 0x34, 0x56)
    msg = conv.point_cloud2(points, colors, STAMP, "map")
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ("x", 0, PointField.FLOAT32, 1), ("y", 4, PointField.FLOAT32, 1),
        ("z", 8, PointField.FLOAT32, 1), ("rgb", 12, PointField.FLOAT32, 1),
    ]
    assert (msg.height, msg.width, msg.point_step, msg.row_step, msg.is_dense) == (1, 50, 16, 800, True)
    assert bytes(msg.data[12:16]) == b"\x56\x34\x12\x00"  # little-endian uint32 0x00123456
    assert np.frombuffer(bytes(msg.data[12:16]), "<f4")[0] == np.uint32(0x123456).view(np.float32)
    assert bytes(msg.data[:4]) == points[0, 0].tobytes()
    got_points, got_colors = conv.read_point_cloud2(msg)
    np.testing.assert_array_equal(got_points, points)
    np.testing.assert_array_equal(got_colors, colors)
    # float colours in [0, 1]; a NaN point makes the cloud not dense
    points[3] = np.nan
    msg = conv.point_cloud2(points, colors / 255.0, STAMP, "map")
    assert not msg.is_dense
    np.testing.assert_array_equal(conv.read_point_cloud2(msg)[1], colors)


# ----------------------------------------------------------------------------- mesh markers


def small_mesh(seed=0, faces=1000, vertices=300, channels=3):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(vertices, 3)), rng.integers(0, vertices, (faces, 3)),
            rng.integers(0, 256, (vertices, channels), dtype=np.uint8))


def test_mesh_markers_chunks_and_per_vertex_colours():
    vertices, faces, colors = small_mesh()
    array = mesh.mesh_markers(vertices, faces, colors, STAMP, "map", namespace="hero_mesh", max_vertices=99)
    sizes = [len(m.points) for m in array.markers]
    assert all(s % 3 == 0 and s < 99 for s in sizes) and sum(sizes) == 3 * len(faces)
    assert sizes[:-1] == [96] * (len(sizes) - 1)
    assert [m.id for m in array.markers] == list(range(len(sizes)))
    corners = faces.ravel()
    got_points = np.array([(p.x, p.y, p.z) for m in array.markers for p in m.points])
    got_colors = np.array([(c.r, c.g, c.b, c.a) for m in array.markers for c in m.colors])
    np.testing.assert_array_equal(got_points, vertices[corners])
    np.testing.assert_allclose(got_colors[:, :3], colors[corners] / 255, rtol=1e-6)
    assert (got_colors[:, 3] == 1).all()
    for m in array.markers:
        assert (m.type, m.action, m.ns, m.header.frame_id, m.header.stamp) == (
            Marker.TRIANGLE_LIST, Marker.ADD, "hero_mesh", "map", STAMP)
        assert (m.scale.x, m.scale.y, m.scale.z, m.pose.orientation.w, m.color.a) == (1, 1, 1, 1, 1)
        assert len(m.colors) == len(m.points)


@pytest.mark.parametrize("frame_id", ["m", "ma", "map", "mapp", "map_0", "map_01", "map_012", "map_0123"])
def test_serialized_mesh_markers_deserialise_to_the_same_message(frame_id):
    """Every string length once, so every alignment padding before the float64 points occurs."""
    for vertices, faces, colors, max_vertices in [
        (*small_mesh(1, faces=50, vertices=40, channels=4), 10),
        (*small_mesh(2, faces=0), 60000),
    ]:
        colors = colors / 255.0
        expected = mesh.mesh_markers(vertices, faces, colors, STAMP, frame_id, max_vertices=max_vertices)
        data = mesh.serialized_mesh_markers(vertices, faces, colors, STAMP, frame_id, max_vertices=max_vertices)
        # rclpy leaves alignment padding uninitialised, so compare sizes and decoded content.
        assert len(data) == len(serialize_message(expected))
        assert deserialize_message(data, MarkerArray) == expected


def test_serialized_mesh_of_100k_faces_is_fast():
    n = 225  # a 225 x 225 grid: 50625 vertices, 100352 faces
    grid = np.arange(n * n).reshape(n, n)
    a, b, c, d = grid[:-1, :-1].ravel(), grid[1:, :-1].ravel(), grid[:-1, 1:].ravel(), grid[1:, 1:].ravel()
    faces = np.concatenate([np.c_[a, b, c], np.c_[b, d, c]])[:100_000]
    vertices = np.random.default_rng(0).random((n * n, 3))
    start = time.perf_counter()
    data = mesh.serialized_mesh_markers(vertices, faces, vertices, STAMP, "map")
    assert time.perf_counter() - start < 0.5  # ~20 ms; the message-object path takes ~0.7 s
    assert len(data) > 300_000 * (24 + 16)


def test_delete_all_markers():
    (marker,) = mesh.delete_all_markers(STAMP, "map", "hero_mesh").markers
    assert (marker.action, marker.ns, marker.header.frame_id) == (Marker.DELETEALL, "hero_mesh", "map")
