"""Rigid-body geometry and the pinhole camera, one convention throughout.

Conventions: OpenCV optical camera frame (x right, y down, z forward); poses are 4x4
camera-to-world matrices; pose parameters are ``[axis-angle (3), translation (3)]``. The pose
algebra takes torch tensors (differentiable, any leading batch shape) or numpy arrays (single
poses in float64 on the host, see ``_array_module``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch
from scipy.spatial.transform import Rotation

from .errors import UserError

_SMALL_ANGLE = 1e-4


def rotation_to_quaternion(rotations: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions xyzw with ``w >= 0`` (one
    text per pose in files and messages); a non-orthonormal input is projected onto SO(3)."""
    rotations = np.asarray(rotations, dtype=np.float64)
    if rotations.shape == (3, 3):
        return _quaternion_single(rotations)
    flat = rotations.reshape(-1, 3, 3)
    quats = Rotation.from_matrix(flat).as_quat() if len(flat) else np.zeros((0, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    quats[quats[:, 3] < 0] *= -1
    return quats.reshape(*rotations.shape[:-2], 4)


def _nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """The rotation nearest a host (3, 3) matrix (SVD; a reflection flips the smallest singular
    direction), without the batched path's per-call overhead."""
    u, _, vh = np.linalg.svd(matrix)
    if np.linalg.det(u @ vh) < 0:
        u[:, 2] = -u[:, 2]
    return u @ vh


def _quaternion_single(rotation: np.ndarray) -> np.ndarray:
    """:func:`rotation_to_quaternion` of one matrix as scipy does it (the nearest rotation by SVD,
    then Markley's column of the largest of trace and diagonal), without scipy's per-call
    overhead: 127 -> about 25 us for each pose a tracker node publishes."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = _nearest_rotation(rotation).tolist()
    trace = m00 + m11 + m22
    largest = max(trace, m00, m11, m22)
    if largest == m00:
        q = [1 + 2 * m00 - trace, m01 + m10, m02 + m20, m21 - m12]
    elif largest == m11:
        q = [m01 + m10, 1 + 2 * m11 - trace, m12 + m21, m02 - m20]
    elif largest == m22:
        q = [m02 + m20, m12 + m21, 1 + 2 * m22 - trace, m10 - m01]
    else:
        q = [m21 - m12, m02 - m20, m10 - m01, 1 + trace]
    quat = np.array(q) / math.sqrt(sum(x * x for x in q))
    return quat if quat[3] >= 0 else -quat


def quaternion_to_rotation(quats: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions xyzw (normalised here) -> (..., 3, 3) rotation matrices."""
    quats = np.asarray(quats, dtype=np.float64)
    flat = quats.reshape(-1, 4)
    matrices = Rotation.from_quat(flat).as_matrix() if len(flat) else np.zeros((0, 3, 3))
    return matrices.reshape(*quats.shape[:-1], 3, 3)


Array = np.ndarray | torch.Tensor


def _array_module(x: Array):
    """numpy for arrays, torch for tensors: the pose algebra below serves both. A single pose
    (a motion-model guess, a Levenberg-Marquardt step) costs far less as a float64 numpy array
    on the host, where each torch call's fixed cost (5-10 us on a CPU) is most of the time;
    batches and anything differentiable stay in torch."""
    return torch if isinstance(x, torch.Tensor) else np


def skew(v: Array) -> Array:
    """Cross-product matrix of ``v`` (..., 3) -> (..., 3, 3)."""
    xp = _array_module(v)
    zero = xp.zeros_like(v[..., 0])
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return xp.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*v.shape[:-1], 3, 3)


def _eye3(like: Array) -> Array:
    if isinstance(like, torch.Tensor):
        return torch.eye(3, dtype=like.dtype, device=like.device)
    return np.eye(3, dtype=like.dtype)


def _angle_coefficients(theta2: Array):
    """(sin t)/t, (1-cos t)/t^2, (t - sin t)/t^3 with Taylor series near zero."""
    xp = _array_module(theta2)
    small = theta2 < _SMALL_ANGLE**2
    safe2 = xp.where(small, 1.0, theta2)
    theta = xp.sqrt(safe2)
    sin = xp.sin(theta)
    a = xp.where(small, 1 - theta2 / 6, sin / theta)
    b = xp.where(small, 0.5 - theta2 / 24, (1 - xp.cos(theta)) / safe2)
    c = xp.where(small, 1.0 / 6 - theta2 / 120, (theta - sin) / (safe2 * theta))
    return a, b, c


def so3_exp(omega: Array) -> Array:
    """Rodrigues: axis-angle (..., 3) -> rotation matrix (..., 3, 3)."""
    theta2 = (omega * omega).sum(-1)
    a, b, _ = _angle_coefficients(theta2)
    k = skew(omega)
    return _eye3(omega) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def so3_log(rotation: Array) -> Array:
    """Rotation matrix (..., 3, 3) -> axis-angle (..., 3), for angles in [0, pi).

    atan2 of the sine (from the skew part) and the cosine (from the trace) keeps full
    precision at small angles, where acos of the trace alone would not.
    """
    xp = _array_module(rotation)
    trace = rotation[..., 0, 0] + rotation[..., 1, 1] + rotation[..., 2, 2]
    vee = xp.stack(
        [
            rotation[..., 2, 1] - rotation[..., 1, 2],
            rotation[..., 0, 2] - rotation[..., 2, 0],
            rotation[..., 1, 0] - rotation[..., 0, 1],
        ],
        -1,
    )
    sin = 0.5 * xp.sqrt((vee * vee).sum(-1))
    theta = xp.arctan2(sin, 0.5 * (trace - 1))
    small = theta < _SMALL_ANGLE
    factor = xp.where(small, 0.5 + theta**2 / 12, theta / (2 * xp.where(small, xp.ones_like(sin), sin)))
    return factor[..., None] * vee


def se3_exp(xi: Array) -> Array:
    """Exponential map of twist ``[omega, v]`` (..., 6) -> pose (..., 4, 4)."""
    if isinstance(xi, np.ndarray) and xi.shape == (6,):
        return _se3_exp_single(xi)
    omega, v = xi[..., :3], xi[..., 3:]
    theta2 = (omega * omega).sum(-1)
    a, b, c = _angle_coefficients(theta2)
    k = skew(omega)
    kk = k @ k
    eye = _eye3(xi)
    rotation = eye + a[..., None, None] * k + b[..., None, None] * kk
    jac = eye + b[..., None, None] * k + c[..., None, None] * kk
    translation = (jac @ v[..., None])[..., 0]
    return compose_rt(rotation, translation)


def _se3_exp_single(xi: np.ndarray) -> np.ndarray:
    """:func:`se3_exp` of one host twist in Python floats (K = skew(omega), K^2 written out): a
    Levenberg-Marquardt step's exponential took 94 us through the batched numpy path, forty calls
    on 0-d arrays."""
    wx, wy, wz, vx, vy, vz = xi.tolist()
    xx, yy, zz, xy, xz, yz = wx * wx, wy * wy, wz * wz, wx * wy, wx * wz, wy * wz
    theta2 = xx + yy + zz
    if theta2 < _SMALL_ANGLE**2:
        a, b, c = 1 - theta2 / 6, 0.5 - theta2 / 24, 1.0 / 6 - theta2 / 120
    else:
        theta = math.sqrt(theta2)
        sin = math.sin(theta)
        a, b, c = sin / theta, (1 - math.cos(theta)) / theta2, (theta - sin) / (theta2 * theta)

    def matrix(first: float, second: float) -> list[list[float]]:
        """I + first K + second K^2."""
        return [[1 - second * (yy + zz), -first * wz + second * xy, first * wy + second * xz],
                [first * wz + second * xy, 1 - second * (xx + zz), -first * wx + second * yz],
                [-first * wy + second * xz, first * wx + second * yz, 1 - second * (xx + yy)]]

    jac = matrix(b, c)
    rows = [[*row, r[0] * vx + r[1] * vy + r[2] * vz] for row, r in zip(matrix(a, b), jac)]
    return np.array([*rows, [0.0, 0.0, 0.0, 1.0]])


def se3_log(pose: Array) -> Array:
    """Logarithm of a pose (..., 4, 4) -> twist ``[omega, v]`` (..., 6)."""
    if isinstance(pose, np.ndarray) and pose.shape == (4, 4):
        return _se3_log_single(pose)
    xp = _array_module(pose)
    rotation, translation = pose[..., :3, :3], pose[..., :3, 3]
    omega = so3_log(rotation)
    theta2 = (omega * omega).sum(-1)
    a, b, _ = _angle_coefficients(theta2)
    small = theta2 < _SMALL_ANGLE**2
    # V^-1 = I - K/2 + (1 - a / (2 b)) / theta^2 K^2
    coeff = xp.where(small, 1.0 / 12 + theta2 / 720, (1 - a / (2 * b)) / xp.where(small, xp.ones_like(theta2), theta2))
    k = skew(omega)
    jac_inv = _eye3(pose) - 0.5 * k + coeff[..., None, None] * (k @ k)
    v = (jac_inv @ translation[..., None])[..., 0]
    return xp.concatenate([omega, v], -1)


def _se3_log_single(pose: np.ndarray) -> np.ndarray:
    """:func:`se3_log` of one host pose in Python floats (the same formulas: ``so3_log``'s atan2,
    V^-1 = I - K/2 + coeff K^2): the batched numpy path took 110 us, and a tracked frame takes
    two or three (motion model, depth-time offset, odometry twist)."""
    (r00, r01, r02, tx), (r10, r11, r12, ty), (r20, r21, r22, tz) = pose[:3].tolist()
    vx, vy, vz = r21 - r12, r02 - r20, r10 - r01
    sin = 0.5 * math.sqrt(vx * vx + vy * vy + vz * vz)
    theta = math.atan2(sin, 0.5 * (r00 + r11 + r22 - 1))
    factor = 0.5 + theta**2 / 12 if theta < _SMALL_ANGLE else theta / (2 * sin)
    wx, wy, wz = factor * vx, factor * vy, factor * vz
    theta2 = wx * wx + wy * wy + wz * wz
    if theta2 < _SMALL_ANGLE**2:
        coeff = 1.0 / 12 + theta2 / 720
    else:
        angle = math.sqrt(theta2)
        a, b = math.sin(angle) / angle, (1 - math.cos(angle)) / theta2
        coeff = (1 - a / (2 * b)) / theta2
    # K t and K (K t), K = skew(omega): v = t - K t / 2 + coeff K K t.
    kx, ky, kz = wy * tz - wz * ty, wz * tx - wx * tz, wx * ty - wy * tx
    kkx, kky, kkz = wy * kz - wz * ky, wz * kx - wx * kz, wx * ky - wy * kx
    return np.array([wx, wy, wz, tx - 0.5 * kx + coeff * kkx, ty - 0.5 * ky + coeff * kky, tz - 0.5 * kz + coeff * kkz])


def compose_rt(rotation: Array, translation: Array) -> Array:
    """Stack (..., 3, 3) rotation and (..., 3) translation into (..., 4, 4)."""
    xp = _array_module(rotation)
    top = xp.concatenate([rotation, translation[..., None]], -1)
    bottom = xp.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1
    return xp.concatenate([top, bottom], -2)


def pose_from_params(params: torch.Tensor) -> torch.Tensor:
    """``[axis-angle, translation]`` (..., 6) -> pose (..., 4, 4) (rotation and translation decoupled)."""
    return compose_rt(so3_exp(params[..., :3]), params[..., 3:])


def params_from_pose(pose: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`pose_from_params`."""
    return torch.cat([so3_log(pose[..., :3, :3]), pose[..., :3, 3]], dim=-1)


def update_pose(pose: torch.Tensor, rotation_delta: torch.Tensor, translation_delta: torch.Tensor) -> torch.Tensor:
    """``pose`` with its rotation pre-multiplied by exp(rotation_delta) and its centre shifted.

    The update rotates about the camera centre in world axes and is well conditioned at zero,
    which is why optimisers work on these deltas rather than on absolute axis-angles.
    """
    rotation = so3_exp(rotation_delta) @ pose[..., :3, :3]
    return compose_rt(rotation, pose[..., :3, 3] + translation_delta)


def orthonormalise(pose: Array) -> Array:
    """Project a pose's rotation block onto SO(3) (nearest rotation, via SVD).

    Composing float32 poses frame after frame (motion-model guesses) lets rounding errors
    compound; an inverse by transpose then amplifies them, so chained poses are re-projected.
    """
    if isinstance(pose, np.ndarray) and pose.shape == (4, 4):  # the tracker's, each frame
        single = np.eye(4)
        single[:3, :3], single[:3, 3] = _nearest_rotation(pose[:3, :3]), pose[:3, 3]
        return single
    xp = _array_module(pose)
    u, _, vh = xp.linalg.svd(pose[..., :3, :3])
    # A reflection (det -1) becomes the nearest rotation by flipping the last singular vector.
    sign = xp.sign(xp.linalg.det(u @ vh))
    ones = xp.ones_like(sign)
    rotation = (u * xp.stack([ones, ones, sign], -1)[..., None, :]) @ vh
    return compose_rt(rotation, pose[..., :3, 3])


def invert_pose(pose: Array) -> Array:
    """Inverse of a rigid transform (..., 4, 4)."""
    xp = _array_module(pose)
    rt = pose[..., :3, :3].swapaxes(-1, -2)
    top = xp.concatenate([rt, -(rt @ pose[..., :3, 3:])], -1)
    return xp.concatenate([top, pose[..., 3:, :]], -2)  # the bottom row (0, 0, 0, 1) as it is


def rotation_angle(rotation: np.ndarray) -> np.ndarray | float:
    """Angle (radians) of host rotation matrices (..., 3, 3), from the trace: how far a relative
    rotation turned (clipped, so rounding past +-1 gives 0 or pi, not NaN)."""
    cos = (np.trace(rotation, axis1=-2, axis2=-1) - 1) / 2
    return np.arccos(np.clip(cos, -1.0, 1.0))


def to_host(tensor: torch.Tensor) -> np.ndarray:
    """A tensor (a pose, a twist) as a float64 host array, for the pose algebra above."""
    return tensor.detach().cpu().numpy().astype(np.float64)


def to_tensor(pose: np.ndarray, like: torch.Tensor) -> torch.Tensor:
    """A host pose back as a tensor of ``like``'s dtype and device."""
    return torch.as_tensor(pose, dtype=like.dtype, device=like.device)


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics with optional OpenCV distortion ``(k1, k2, p1, p2, k3)``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = ()

    def __post_init__(self):
        if not (self.fx > 0 and self.fy > 0):
            raise UserError(f"camera focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise UserError(f"camera size must be positive, got {self.width}x{self.height}")
        if len(self.distortion) not in (0, 4, 5, 8):
            raise UserError(f"distortion needs 4, 5 or 8 coefficients, got {len(self.distortion)}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    @property
    def has_distortion(self) -> bool:
        return any(abs(d) > 0 for d in self.distortion)

    def without_distortion(self) -> PinholeCamera:
        return replace(self, distortion=())

    def with_size(self, width: int, height: int) -> PinholeCamera:
        """Intrinsics for the same view resampled to ``width`` x ``height``."""
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
            width, height, self.distortion,
        )

    def binned(self, factor: int) -> PinholeCamera:
        """Intrinsics of the image with each ``factor`` x ``factor`` block of pixels averaged into
        one (a partial block at the right or bottom edge cropped); the distortion, defined on
        normalised coordinates, is unchanged."""
        if factor == 1:
            return self
        return PinholeCamera(
            self.fx / factor, self.fy / factor, (self.cx + 0.5) / factor - 0.5, (self.cy + 0.5) / factor - 0.5,
            self.width // factor, self.height // factor, self.distortion,
        )

    @classmethod
    def parse(cls, text: str, width: int, height: int) -> PinholeCamera:
        """Parse ``fx,fy,cx,cy[,k1,k2,p1,p2,k3]`` (the CLI's ``--camera``)."""
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            raise UserError(f"--camera: expected comma-separated numbers, got '{text}'") from None
        if len(values) not in (4, 8, 9):
            raise UserError(f"--camera: expected fx,fy,cx,cy[,k1,k2,p1,p2[,k3]], got {len(values)} values")
        return cls(*values[:4], width=width, height=height, distortion=tuple(values[4:]))

    def undistort_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """Remap tables that turn a distorted image into one of ``without_distortion()``."""
        return cv2.initUndistortRectifyMap(
            self.K, np.asarray(self.distortion, dtype=np.float64), None, self.K,
            (self.width, self.height), cv2.CV_32FC1,
        )

    def undistort(self, color: np.ndarray, depth: np.ndarray, maps=None) -> tuple[np.ndarray, np.ndarray]:
        """Undistort colour (bilinear) and depth (nearest, so edges never blend)."""
        if not self.has_distortion:
            return color, depth
        map_x, map_y = maps if maps is not None else self.undistort_maps()
        color = cv2.remap(color, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        depth = cv2.remap(depth, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        return color, depth


def pixel_directions(camera: PinholeCamera, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Camera-frame ray directions with unit z for pixel coordinates (u, v)."""
    x = (u - camera.cx) / camera.fx
    y = (v - camera.cy) / camera.fy
    return torch.stack([x, y, torch.ones_like(x)], dim=-1)


def backproject(camera: PinholeCamera, u: torch.Tensor, v: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """Pixels with z-depth -> camera-frame points (..., 3)."""
    return pixel_directions(camera, u, v) * depth[..., None]


class PinholeProjection:
    """A camera's projection as tensors on the compute device, for the warping residuals.

    On a CPU those are a few thousand points, where each tensor operation's fixed cost sets the
    time, and an operand that is a Python number costs one more operation (torch copies it into
    a tensor first). So channel-first points (3, ...) are brought to normalised coordinates
    once, and pixels, ``grid_sample`` coordinates and image Jacobians are each one fused
    operation from there, with the intrinsics as tensors.
    """

    def __init__(self, camera: PinholeCamera, device: torch.device):
        self.camera, self.device = camera, device
        focal = torch.tensor([camera.fx, camera.fy], dtype=torch.float32, device=device)
        centre = torch.tensor([camera.cx, camera.cy], dtype=torch.float32, device=device)
        span = torch.tensor([camera.width - 1, camera.height - 1], dtype=torch.float32, device=device)
        self.fx, self.fy = focal[0], focal[1]  # 0-dim: the image Jacobian's factors
        self._focal, self._centre = focal[:, None], centre[:, None]  # (2, 1): against (2, M) points
        # grid_sample's normalised coordinates (align_corners: -1 and 1 at the border pixels'
        # centres) straight from normalised image coordinates, x last.
        self._grid_scale, self._grid_offset = 2 * focal / span, 2 * centre / span - 1

    @staticmethod
    def normalise(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised image coordinates (2, ...) = (x / z, y / z) of channel-first points (3, ...),
        and 1 / z (...), z held above 1e-6 (a point behind the camera lands far outside)."""
        inverse_z = points[2].clamp_min(1e-6).reciprocal()
        return points[:2] * inverse_z, inverse_z

    def pixels(self, normalised: torch.Tensor) -> torch.Tensor:
        """Pixel coordinates (2, M): u and v rows, of normalised coordinates (2, M)."""
        return torch.addcmul(self._centre, self._focal, normalised)

    def grid(self, normalised: torch.Tensor) -> torch.Tensor:
        """``grid_sample`` coordinates (1, 1, K, 2) of normalised coordinates (2, ...) (K of them):
        in [-1, 1] inside the image."""
        return torch.addcmul(self._grid_offset, self._grid_scale, normalised.movedim(0, -1)).reshape(1, 1, -1, 2)


def transform_points(rotation: torch.Tensor, translation: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """R X + t of channel-first points (3, ...): one (3, 3) x (3, M) product, about a fifth of
    the time (M, 3) x (3, 3) takes on a CPU at M of a few thousand (K = 3 suits that kernel
    badly), and the result's coordinates stay contiguous."""
    return torch.addmm(translation[:, None], rotation, points.reshape(3, -1)).reshape(points.shape)
