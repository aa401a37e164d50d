"""Frames on the compute device, and the pixel sampling that tracking and mapping share."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .datasets.base import Frame
from .geometry import PinholeCamera


@dataclass
class DeviceFrame:
    """A frame's images as tensors on the compute device (colour (H, W, 3), depth (H, W) metres)."""

    index: int
    timestamp: float
    color: torch.Tensor
    depth: torch.Tensor
    camera: PinholeCamera
    known_valid_fraction: float | None = None  # when the caller has counted already

    @classmethod
    def from_frame(cls, frame: Frame, device: torch.device, valid_fraction: float | None = None) -> DeviceFrame:
        return cls(
            index=frame.index,
            timestamp=frame.timestamp,
            color=torch.from_numpy(np.ascontiguousarray(frame.color, dtype=np.float32)).to(device),
            depth=torch.from_numpy(np.ascontiguousarray(frame.depth, dtype=np.float32)).to(device),
            camera=frame.camera,
            known_valid_fraction=valid_fraction,
        )

    @property
    def valid_fraction(self) -> float:
        """Share of pixels with depth, computed once (tracking asks for it on every frame)."""
        if self.known_valid_fraction is None:
            self.known_valid_fraction = float((self.depth > 0).float().mean())
        return self.known_valid_fraction


def sample_pixels(
    frame: DeviceFrame, n: int, border: int, generator: torch.Generator, valid_only: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random integer pixel coordinates (u, v) away from the image border.

    With ``valid_only`` the samples are drawn among pixels with depth (with replacement),
    falling back to all interior pixels when the frame has none.
    """
    h, w = frame.depth.shape
    border = min(border, (min(h, w) - 1) // 2)
    device = frame.depth.device
    if valid_only:
        interior = frame.depth[border : h - border, border : w - border] > 0
        flat = torch.nonzero(interior.reshape(-1), as_tuple=False)[:, 0]
        if flat.numel() > 0:
            pick = flat[torch.randint(flat.numel(), (n,), generator=generator, device="cpu").to(device)]
            iw = w - 2 * border
            return pick % iw + border, pick // iw + border
    u = torch.randint(border, w - border, (n,), generator=generator, device="cpu").to(device)
    v = torch.randint(border, h - border, (n,), generator=generator, device="cpu").to(device)
    return u, v
