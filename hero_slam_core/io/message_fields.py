"""ROS messages <-> numpy at the level of fields: Image, CameraInfo, Pose.

rclpy's message classes (the nodes) and the ``rosbags`` typestore's (bag conversion and
reading) have the same field names, so decoding reads fields only, and encoding returns the
fields (:func:`rgb_fields`, :func:`depth_fields`, :func:`camera_info_fields`) for the caller's
class. Encodings follow REP 118: depth 16UC1 in millimetres, 32FC1 in metres.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import cv2
import numpy as np

from ..binning import bin_colour, bin_depth
from ..geometry import PinholeCamera, quaternion_to_rotation
from . import rvl


class MessageError(ValueError):
    """A message that cannot be converted; the text names the field and the problem."""


# encoding -> (channels, dtype, OpenCV's conversion to RGB or None)
_COLOUR_ENCODINGS = {
    "rgb8": (3, np.uint8, None),
    "bgr8": (3, np.uint8, cv2.COLOR_BGR2RGB),
    "rgba8": (4, np.uint8, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, np.uint8, cv2.COLOR_BGRA2RGB),
    "mono8": (1, np.uint8, cv2.COLOR_GRAY2RGB),
    "mono16": (1, np.uint16, cv2.COLOR_GRAY2RGB),
}
# encoding -> (dtype, metres per stored unit) as REP 118 defines them
_DEPTH_ENCODINGS = {"16UC1": (np.uint16, 0.001), "32FC1": (np.float32, 1.0)}


def _pixels(msg, channels: int, dtype: type, kind: str) -> np.ndarray:
    """(H, W, channels) view of ``msg.data`` honouring ``step`` padding and byte order."""
    h, w, step = msg.height, msg.width, msg.step
    if h == 0 or w == 0:
        raise MessageError(f"{kind} image has zero size ({w}x{h})")
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    row = w * channels * dt.itemsize
    if step < row:
        raise MessageError(
            f"{kind} image step {step} is less than width x bytes per pixel = {w} x "
            f"{channels * dt.itemsize} = {row} ({msg.encoding})"
        )
    if len(msg.data) != step * h:
        raise MessageError(
            f"{kind} image data has {len(msg.data)} bytes, but step x height = {step} x {h} = {step * h}"
        )
    return np.ndarray((h, w, channels), dt, buffer=msg.data, strides=(step, channels * dt.itemsize, dt.itemsize))


def _unsupported(encoding: str, kind: str, supported: Mapping) -> MessageError:
    return MessageError(f"unsupported {kind} encoding '{encoding}'; supported: {', '.join(supported)}")


def image_to_rgb(msg, binning: int = 1) -> np.ndarray:
    """sensor_msgs/Image -> float32 (H, W, 3) RGB in [0, 1] (grey replicated, alpha dropped),
    each ``binning`` x ``binning`` block averaged (:func:`bin_colour`, in the stored dtype).

    C-contiguous, pixels interleaved, as every later pass over the image expects: channels
    picked by a list index came out planar, and copying that back cost the live tracker's
    prepare stage about 3 ms a frame (grey conversion, device copy).
    """
    if msg.encoding not in _COLOUR_ENCODINGS:
        raise _unsupported(msg.encoding, "colour", _COLOUR_ENCODINGS)
    channels, dtype, conversion = _COLOUR_ENCODINGS[msg.encoding]
    pixels = _pixels(msg, channels, dtype, "colour")
    if not pixels.dtype.isnative:  # OpenCV reads native byte order only
        pixels = pixels.astype(pixels.dtype.newbyteorder("="))
    return _rgb_floats(bin_colour(pixels, binning), conversion)


def _rgb_floats(pixels: np.ndarray, conversion: int | None) -> np.ndarray:
    """Integer pixels -> float32 (H, W, 3) RGB in [0, 1], C-contiguous (see :func:`image_to_rgb`)."""
    if conversion is not None:
        pixels = cv2.cvtColor(pixels, conversion)
    rgb = pixels.astype(np.float32, order="C")
    rgb /= np.iinfo(pixels.dtype).max
    return rgb


# image_transport's "compressed" colour: OpenCV decodes to grey, BGR or BGRA (8 or 16 bits).
_DECODED_TO_RGB = {1: cv2.COLOR_GRAY2RGB, 3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGB}
# compressed_depth_image_transport's "compressedDepth": a 12-byte header (int32 format, float32
# quantisation parameters A and B) before a PNG of the depth (16-bit encodings: the stored units)
# or of the quantised inverse depth (32FC1: v = A / z + B, 0 for none); or, for ``rvl``, the
# image's width and height (uint32) and its RVL stream (:mod:`.rvl`).
_DEPTH_HEADER = np.dtype([("format", "<i4"), ("a", "<f4"), ("b", "<f4")])
_MAX_RVL_PIXELS = 1 << 28  # a larger size read from an RVL image is corrupt data (16k x 16k)


def compressed_to_rgb(msg) -> np.ndarray:
    """sensor_msgs/CompressedImage (JPEG or PNG, image_transport's ``compressed``) -> float32
    (H, W, 3) RGB in [0, 1]."""
    pixels = _decode(msg.data, "colour", msg.format)
    channels = 1 if pixels.ndim == 2 else pixels.shape[2]
    if channels not in _DECODED_TO_RGB:
        raise MessageError(f"compressed colour image decodes to {channels} channels ('{msg.format}')")
    return _rgb_floats(pixels, _DECODED_TO_RGB[channels])


def compressed_depth_to_metres(msg, depth_scale: float | None = None) -> tuple[np.ndarray, int]:
    """sensor_msgs/CompressedImage of compressed_depth_image_transport (``compressedDepth``, PNG
    or RVL) -> (float32 (H, W) metres, number of invalid pixels set to 0), as :func:`depth_to_metres`."""
    encoding, _, compression = msg.format.partition(";")
    encoding = encoding.strip()
    if encoding not in _DEPTH_ENCODINGS:
        raise _unsupported(encoding, "compressed depth", _DEPTH_ENCODINGS)
    data = bytes(msg.data)
    if len(data) <= _DEPTH_HEADER.itemsize:
        raise MessageError(f"compressed depth image has {len(data)} bytes: no image after the "
                           f"{_DEPTH_HEADER.itemsize}-byte compressedDepth header")
    header = np.frombuffer(data[: _DEPTH_HEADER.itemsize], _DEPTH_HEADER)[0]
    if _depth_codec(compression, msg.format) == "rvl":
        stored = _decode_rvl(data[_DEPTH_HEADER.itemsize :], msg.format)
    else:
        stored = _decode(data[_DEPTH_HEADER.itemsize :], "depth", msg.format)
    if stored.ndim != 2 or stored.dtype != np.uint16:
        raise MessageError(f"compressed depth image decodes to {stored.dtype} with shape {stored.shape}, not "
                           f"16-bit single-channel ('{msg.format}')")
    if encoding == "32FC1":  # quantised inverse depth; 0 = no depth
        inverse = stored.astype(np.float32) - np.float32(header["b"])
        depth = np.divide(np.float32(header["a"]), inverse, out=np.zeros_like(inverse), where=stored > 0)
    else:
        depth = stored.astype(np.float32)
    depth *= np.float32(_metres_per_unit(encoding, depth_scale))
    return _zero_invalid(depth)


def _depth_codec(compression: str, fmt: str) -> str:
    """'png' or 'rvl' by the format's text after ';', as compressed_depth_image_transport reads it
    (none, or a bare ``compressedDepth``, is its older PNG-only format)."""
    if "compressedDepth rvl" in compression:
        return "rvl"
    if not compression or "compressedDepth png" in compression or (
        "compressedDepth" in compression and "compressedDepth " not in compression
    ):
        return "png"
    raise MessageError(f"compressed depth format '{fmt}': unknown compression (expected compressedDepth png or rvl)")


def _decode_rvl(payload: bytes, fmt: str) -> np.ndarray:
    """uint32 width and height (little-endian) before the RVL stream -> (H, W) uint16."""
    if len(payload) < 8:
        raise MessageError(f"RVL compressed depth image has {len(payload)} bytes after its header: no size")
    width, height = (int(n) for n in np.frombuffer(payload[:8], "<u4"))
    if not 0 < width * height <= _MAX_RVL_PIXELS:
        raise MessageError(f"RVL compressed depth image reports size {width}x{height} ('{fmt}')")
    try:
        return rvl.decode(payload[8:], width * height).reshape(height, width)
    except rvl.RvlError as error:
        raise MessageError(f"cannot decode the RVL compressed depth image {width}x{height}: {error}") from None


def _decode(data, kind: str, fmt: str) -> np.ndarray:
    pixels = cv2.imdecode(np.frombuffer(bytes(data), np.uint8), cv2.IMREAD_UNCHANGED) if len(data) else None
    if pixels is None:
        raise MessageError(f"cannot decode the compressed {kind} image ({len(data)} bytes, format '{fmt}')")
    return pixels


def depth_to_metres(msg, depth_scale: float | None = None, binning: int = 1) -> tuple[np.ndarray, int]:
    """sensor_msgs/Image depth -> (float32 (H, W) metres, number of invalid pixels set to 0),
    each ``binning`` x ``binning`` block binned by :func:`bin_depth`.

    ``depth_scale`` is metres per stored unit (default 0.001 for 16UC1, 1 for 32FC1). NaN, inf
    and negative depths (REP 118's "no return" / "too near" / "too far") become 0, the value
    the core treats as missing.
    """
    if msg.encoding not in _DEPTH_ENCODINGS:
        raise _unsupported(msg.encoding, "depth", _DEPTH_ENCODINGS)
    dtype, _ = _DEPTH_ENCODINGS[msg.encoding]
    scale = _metres_per_unit(msg.encoding, depth_scale)
    depth = _pixels(msg, 1, dtype, "depth")[..., 0].astype(np.float32)
    depth *= np.float32(scale)
    depth, count = _zero_invalid(depth)
    return bin_depth(depth, binning), count


def _metres_per_unit(encoding: str, depth_scale: float | None) -> float:
    """``depth_scale``, or REP 118's for the encoding (16UC1: mm, 32FC1: m); a ValueError unless positive."""
    scale = _DEPTH_ENCODINGS[encoding][1] if depth_scale is None else depth_scale
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"depth_scale must be a positive number of metres per unit, got {scale}")
    return scale


def _zero_invalid(depth: np.ndarray) -> tuple[np.ndarray, int]:
    """NaN, inf and negative depths set to 0 (missing), in place; with their count."""
    if depth.min() >= 0 and depth.max() < np.inf:  # none (a NaN fails both): two cheap passes, no mask
        return depth, 0
    invalid = ~np.isfinite(depth) | (depth < 0)
    count = int(invalid.sum())
    if count:
        depth[invalid] = 0.0
    return depth, count


def _fields(pixels: np.ndarray, encoding: str) -> dict:
    """height, width, encoding, is_bigendian, step and data (contiguous uint8, little-endian)."""
    h, w = pixels.shape[:2]
    data = np.ascontiguousarray(pixels).reshape(-1).view(np.uint8)
    return {"height": h, "width": w, "encoding": encoding, "is_bigendian": 0, "step": pixels.nbytes // h,
            "data": data}


def rgb_fields(color: np.ndarray) -> dict:
    """Float (H, W, 3) RGB in [0, 1] (or uint8) -> rgb8 Image fields: the inverse of :func:`image_to_rgb`."""
    color = np.asarray(color)
    if color.ndim != 3 or color.shape[2] != 3:
        raise ValueError(f"colour must be (H, W, 3), got {color.shape}")
    if color.dtype != np.uint8:
        color = np.clip(np.rint(np.nan_to_num(color) * 255), 0, 255).astype(np.uint8)
    return _fields(color, "rgb8")


def depth_fields(depth_m: np.ndarray, encoding: str = "16UC1", depth_scale: float | None = None) -> dict:
    """Float (H, W) metres -> 16UC1 (units of ``depth_scale``, default mm) or 32FC1 Image fields.

    16UC1 has no invalid value but 0, so non-finite, non-positive and out-of-range depths become 0.
    """
    if encoding not in _DEPTH_ENCODINGS:
        raise _unsupported(encoding, "depth", _DEPTH_ENCODINGS)
    dtype, default_scale = _DEPTH_ENCODINGS[encoding]
    units = np.asarray(depth_m, dtype=np.float64) / (default_scale if depth_scale is None else depth_scale)
    if units.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {units.shape}")
    if dtype is np.uint16:
        units = np.rint(units)
        units[~(np.isfinite(units) & (units > 0) & (units <= np.iinfo(np.uint16).max))] = 0
    return _fields(units.astype(np.dtype(dtype).newbyteorder("<")), encoding)


COLOUR_CODECS = ("jpeg", "png")
DEPTH_CODECS = ("png", "rvl")
# compressed_depth_image_transport's publisher defaults for 32FC1's inverse depth.
_DEPTH_MAX_M, _DEPTH_QUANTISATION = 10.0, 100.0


def compressed_colour_fields(color: np.ndarray, codec: str = "jpeg", jpeg_quality: int = 95) -> dict:
    """Float (H, W, 3) RGB in [0, 1] (or uint8) -> CompressedImage fields (format, data) as
    image_transport's compressed publisher writes rgb8 images: BGR, JPEG or PNG."""
    if codec not in COLOUR_CODECS:
        raise ValueError(f"unknown colour codec '{codec}' (choose from {', '.join(COLOUR_CODECS)})")
    rgb = rgb_fields(color)
    bgr = cv2.cvtColor(rgb["data"].reshape(rgb["height"], rgb["width"], 3), cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if codec == "jpeg" else []
    return {"format": f"rgb8; {codec} compressed bgr8", "data": _encoded(bgr, codec, params)}


def compressed_depth_fields(depth_m: np.ndarray, encoding: str = "16UC1", codec: str = "png") -> dict:
    """Float (H, W) metres -> CompressedImage fields as compressed_depth_image_transport's
    publisher writes them: the 12-byte header, then a PNG or RVL stream of 16UC1's millimetres
    or of 32FC1's quantised inverse depth (its defaults: depth_max 10 m, quantisation 100;
    depths it cannot represent, beyond depth_max or nearer than about 0.15 m, become missing)."""
    if codec not in DEPTH_CODECS:
        raise ValueError(f"unknown depth codec '{codec}' (choose from {', '.join(DEPTH_CODECS)})")
    if encoding == "16UC1":
        fields = depth_fields(depth_m, "16UC1")
        stored, a, b = fields["data"].view("<u2").reshape(fields["height"], fields["width"]), 0.0, 0.0
    elif encoding == "32FC1":
        depth = np.asarray(depth_m, dtype=np.float32)
        a = _DEPTH_QUANTISATION * (_DEPTH_QUANTISATION + 1)
        b = 1 - a / _DEPTH_MAX_M
        inverse = np.divide(a, depth, out=np.zeros_like(depth), where=depth > 0) + b
        stored = np.where((depth > 0) & (depth < _DEPTH_MAX_M) & (inverse < 65536), inverse, 0).astype(np.uint16)
    else:
        raise _unsupported(encoding, "depth", _DEPTH_ENCODINGS)
    header = np.array([(0, a, b)], _DEPTH_HEADER).tobytes()
    if codec == "rvl":
        payload = np.array(stored.shape[::-1], "<u4").tobytes() + rvl.encode(stored)
    else:
        payload = _encoded(stored, "png", []).tobytes()
    return {"format": f"{encoding}; compressedDepth {codec}", "data": np.frombuffer(header + payload, np.uint8)}


def _encoded(pixels: np.ndarray, codec: str, params: list[int]) -> np.ndarray:
    ok, data = cv2.imencode(".jpg" if codec == "jpeg" else ".png", pixels, params)
    if not ok:
        raise ValueError(f"OpenCV could not encode a {pixels.shape} {pixels.dtype} image as {codec}")
    return data.reshape(-1)


# distortion_model -> coefficient count, in OpenCV's order (k1, k2, p1, p2, k3[, k4, k5, k6])
_DISTORTION_MODELS = {"plumb_bob": 5, "rational_polynomial": 8}


def camera_from_info(msg) -> PinholeCamera:
    """sensor_msgs/CameraInfo (K, D of the raw image) -> PinholeCamera.

    rational_polynomial keeps k4..k6 when they are non-zero (PinholeCamera and OpenCV take 8);
    all-zero D means no distortion, whatever the model.
    """
    if msg.width == 0 or msg.height == 0:
        raise MessageError(f"camera_info has zero size ({msg.width}x{msg.height}): the camera is not calibrated")
    k = [float(v) for v in msg.k]
    fx, cx, fy, cy = k[0], k[2], k[4], k[5]
    if not (fx > 0 and fy > 0):
        raise MessageError(
            f"camera_info K has a non-positive focal length (fx={fx}, fy={fy}): the camera is not calibrated"
        )
    d = [float(v) for v in msg.d]
    distortion: tuple[float, ...] = ()
    if any(d):
        count = _DISTORTION_MODELS.get(msg.distortion_model)
        if count is None:
            raise MessageError(
                f"unsupported distortion model '{msg.distortion_model}' with non-zero D {d}; "
                f"supported: {', '.join(_DISTORTION_MODELS)}"
            )
        if any(d[count:]):
            raise MessageError(f"{msg.distortion_model} takes {count} coefficients, D has {len(d)}: {d}")
        d = (d + [0.0] * count)[:count]
        distortion = tuple(d if any(d[5:]) else d[:5])
    return PinholeCamera(fx, fy, cx, cy, msg.width, msg.height, distortion)


def camera_info_fields(camera: PinholeCamera) -> dict:
    """PinholeCamera -> CameraInfo fields (R identity, P = [K | 0]): the inverse of :func:`camera_from_info`."""
    d = list(camera.distortion) + [0.0] * (5 - len(camera.distortion))  # 4 coefficients: k3 = 0
    return {
        "width": camera.width, "height": camera.height,
        "distortion_model": "rational_polynomial" if len(d) == 8 else "plumb_bob",
        "d": np.asarray(d, dtype=np.float64), "k": camera.K.astype(np.float64).ravel(),
        "r": np.eye(3).ravel(), "p": np.hstack([camera.K, np.zeros((3, 1))]).astype(np.float64).ravel(),
    }


def pose_matrix(msg) -> np.ndarray:
    """geometry_msgs Pose or PoseStamped -> 4x4 pose (MessageError if not finite or not a unit quaternion)."""
    pose_msg = getattr(msg, "pose", msg)
    p, q = pose_msg.position, pose_msg.orientation
    values = np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w], dtype=np.float64)
    if not np.isfinite(values).all():
        raise MessageError(f"pose has non-finite values {values.tolist()}")
    norm = float(np.linalg.norm(values[3:]))
    if abs(norm - 1.0) > 1e-3:
        raise MessageError(f"pose orientation is not a unit quaternion (norm {norm:.6f})")
    pose = np.eye(4)
    pose[:3, :3] = quaternion_to_rotation(values[3:])
    pose[:3, 3] = values[:3]
    return pose
