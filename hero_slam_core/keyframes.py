"""Keyframe database: a fixed share of each keyframe's pixels, their poses, and a memory bound.

Bundle adjustment samples rays uniformly over all stored pixels of all keyframes. Every
keyframe stores the same number of pixels, so that is a uniform keyframe index plus a uniform
pixel index. When the database is full the most redundant keyframe (smallest motion from its
predecessor) is dropped, never the first (the fixed gauge) or the newest, so a long run stays
within ``max_keyframes``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .config import KeyframeConfig
from .frames import DeviceFrame, sample_pixels
from .geometry import PinholeCamera, pixel_directions

# Low-resolution depth kept per keyframe for visibility culling of the mesh.
_CULL_DEPTH_STEP = 8


@dataclass
class RaySample:
    """Rays drawn from the database: owning keyframe slot, camera-frame direction, targets."""

    keyframe: torch.Tensor  # (N,) slot index into ``poses``
    dirs_cam: torch.Tensor  # (N, 3)
    rgb: torch.Tensor  # (N, 3)
    depth: torch.Tensor  # (N,)


class KeyframeDatabase:
    """Stored keyframe pixels (direction, colour, depth) and keyframe camera-to-world poses."""

    def __init__(self, cfg: KeyframeConfig, camera: PinholeCamera, device: torch.device, seed: int = 0):
        if cfg.max_keyframes < 3:
            raise ValueError("keyframes.max_keyframes must be at least 3")
        self.cfg = cfg
        self.camera = camera
        self.device = device
        self.pixels_per_keyframe = max(16, int(round(cfg.pixel_fraction * camera.width * camera.height)))
        self.generator = torch.Generator().manual_seed(seed)
        self.frame_ids: list[int] = []
        self.timestamps: list[float] = []
        self.poses = torch.zeros(0, 4, 4, device=device)
        # (capacity, P, 7): direction xyz, rgb, depth; rows [0, len) are in use.
        self._storage = torch.zeros(min(8, cfg.max_keyframes + 1), self.pixels_per_keyframe, 7, device=device)
        self.cull_depths: list[torch.Tensor] = []
        self.dropped = 0

    def __len__(self) -> int:
        return len(self.frame_ids)

    @property
    def stored_bytes(self) -> int:
        return self._storage.numel() * self._storage.element_size()

    @property
    def _rays(self) -> torch.Tensor:
        return self._storage[: len(self)]

    def add(self, frame: DeviceFrame, pose: torch.Tensor) -> None:
        """Store a sampled share of ``frame``'s valid-depth pixels with its pose."""
        u, v = sample_pixels(frame, self.pixels_per_keyframe, 0, self.generator, valid_only=True)
        dirs = pixel_directions(self.camera, u.float(), v.float())
        rays = torch.cat([dirs, frame.color[v, u], frame.depth[v, u, None]], dim=-1)
        if len(self) == self._storage.shape[0]:
            capacity = min(2 * len(self), self.cfg.max_keyframes + 1)
            grown = torch.zeros(capacity, *self._storage.shape[1:], device=self.device)
            grown[: len(self)] = self._storage
            self._storage = grown
        self._storage[len(self)] = rays
        self.poses = torch.cat([self.poses, pose.detach().to(self.device)[None]], dim=0)
        self.frame_ids.append(frame.index)
        self.timestamps.append(frame.timestamp)
        self.cull_depths.append(frame.depth[::_CULL_DEPTH_STEP, ::_CULL_DEPTH_STEP].clone())
        while len(self) > self.cfg.max_keyframes:
            self._drop(self._most_redundant())

    def sample(self, n: int) -> RaySample:
        """``n`` rays uniformly over all stored pixels."""
        k = torch.randint(len(self), (n,), generator=self.generator).to(self.device)
        p = torch.randint(self.pixels_per_keyframe, (n,), generator=self.generator).to(self.device)
        rays = self._rays[k, p]
        return RaySample(keyframe=k, dirs_cam=rays[:, :3], rgb=rays[:, 3:6], depth=rays[:, 6])

    def all_rays(self) -> RaySample:
        """Every stored ray (for point-cloud export)."""
        k = torch.arange(len(self), device=self.device).repeat_interleave(self.pixels_per_keyframe)
        rays = self._rays.reshape(-1, 7)
        return RaySample(keyframe=k, dirs_cam=rays[:, :3], rgb=rays[:, 3:6], depth=rays[:, 6])

    def set_poses(self, poses: torch.Tensor) -> None:
        self.poses = poses.detach().clone()

    def cull_camera(self) -> PinholeCamera:
        """Intrinsics matching the low-resolution depth in ``cull_depths``."""
        h, w = self.cull_depths[0].shape
        c, step = self.camera, _CULL_DEPTH_STEP  # pixel i of the strided map is pixel step*i
        return PinholeCamera(c.fx / step, c.fy / step, c.cx / step, c.cy / step, w, h)

    def _most_redundant(self) -> int:
        positions = self.poses[:, :3, 3]
        step = (positions[1:] - positions[:-1]).norm(dim=-1)
        rel = self.poses[:-1, :3, :3].transpose(-1, -2) @ self.poses[1:, :3, :3]
        cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
        motion = step + 0.2 * torch.acos(cos)  # 0.2 m per radian
        # Candidate i (1..K-2) is judged by the motion from its predecessor; first and newest stay.
        return int(torch.argmin(motion[:-1])) + 1

    def _drop(self, slot: int) -> None:
        keep = [i for i in range(len(self)) if i != slot]
        self._storage[: len(keep)] = self._storage[keep]
        self.poses = self.poses[keep]
        for seq in (self.frame_ids, self.timestamps, self.cull_depths):
            del seq[slot]
        self.dropped += 1
