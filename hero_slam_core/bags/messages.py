"""Typestore (rosbags) messages of the bag's streams, built from core data."""

from __future__ import annotations

import numpy as np

from ..geometry import PinholeCamera, rotation_to_quaternion
from ..io.message_fields import camera_info_fields, depth_fields, rgb_fields
from ..timestamps import NS_PER_S
from .layout import TYPESTORE

_T = TYPESTORE.types
Time = _T["builtin_interfaces/msg/Time"]
Header = _T["std_msgs/msg/Header"]
Image = _T["sensor_msgs/msg/Image"]
CompressedImage = _T["sensor_msgs/msg/CompressedImage"]
CameraInfo = _T["sensor_msgs/msg/CameraInfo"]
RegionOfInterest = _T["sensor_msgs/msg/RegionOfInterest"]
Point = _T["geometry_msgs/msg/Point"]
Quaternion = _T["geometry_msgs/msg/Quaternion"]
Pose = _T["geometry_msgs/msg/Pose"]
PoseStamped = _T["geometry_msgs/msg/PoseStamped"]
Vector3 = _T["geometry_msgs/msg/Vector3"]
Transform = _T["geometry_msgs/msg/Transform"]
TransformStamped = _T["geometry_msgs/msg/TransformStamped"]
TFMessage = _T["tf2_msgs/msg/TFMessage"]


def header(ns: int, frame_id: str):
    sec, nanosec = divmod(int(ns), NS_PER_S)
    return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=frame_id)


def stamp_ns(msg) -> int:
    """Exact nanoseconds of a message's header stamp."""
    return msg.header.stamp.sec * NS_PER_S + msg.header.stamp.nanosec


def rgb_image(color: np.ndarray, ns: int, frame_id: str):
    return Image(header=header(ns, frame_id), **rgb_fields(color))


def depth_image(depth_m: np.ndarray, ns: int, frame_id: str, encoding: str):
    return Image(header=header(ns, frame_id), **depth_fields(depth_m, encoding))


def compressed_image(fields: dict, ns: int, frame_id: str):
    """A CompressedImage of :func:`~..io.message_fields.compressed_colour_fields` or
    :func:`~..io.message_fields.compressed_depth_fields`."""
    return CompressedImage(header=header(ns, frame_id), **fields)


def camera_info(camera: PinholeCamera, ns: int, frame_id: str):
    roi = RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return CameraInfo(header=header(ns, frame_id), binning_x=0, binning_y=0, roi=roi, **camera_info_fields(camera))


def _parts(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pose = np.asarray(pose, dtype=np.float64)
    return pose[:3, 3], rotation_to_quaternion(pose[:3, :3])


def pose_stamped(pose: np.ndarray, ns: int, frame_id: str):
    (x, y, z), (qx, qy, qz, qw) = _parts(pose)
    return PoseStamped(header=header(ns, frame_id), pose=Pose(
        position=Point(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw)))


def tf_message(pose: np.ndarray, ns: int, parent: str, child: str):
    (x, y, z), (qx, qy, qz, qw) = _parts(pose)
    transform = Transform(translation=Vector3(x=x, y=y, z=z), rotation=Quaternion(x=qx, y=qy, z=qz, w=qw))
    return TFMessage(transforms=[TransformStamped(header=header(ns, parent), child_frame_id=child,
                                                  transform=transform)])
