"""Frames on the compute device, and the pixel sampling that tracking and mapping share."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from .datasets.base import Frame
from .geometry import PinholeCamera

_CENTRAL_DIFFERENCE = np.array([[-0.5, 0.0, 0.5]], dtype=np.float32)


@dataclass
class DeviceFrame:
    """A frame's images as tensors on the compute device (colour (H, W, 3), depth (H, W) metres)."""

    index: int
    timestamp: float
    color: torch.Tensor
    depth: torch.Tensor
    camera: PinholeCamera
    known_valid_fraction: float | None = None  # when the caller has counted already
    depth_offset: float = 0.0  # seconds from the colour image to the depth image (Frame's)
    grey_blur_px: float = 0.0  # Gaussian sigma on the grey level of intensity_with_gradients
    # The colour's luminance (H, W) on the host where the caller worked it out (its keypoint
    # detector's input too): intensity_with_gradients starts from it instead of converting again.
    host_grey: np.ndarray | None = field(default=None, repr=False)
    _intensity: torch.Tensor | None = field(default=None, init=False, repr=False)
    _depth_samples: torch.Tensor | None = field(default=None, init=False, repr=False)

    @classmethod
    def from_frame(
        cls, frame: Frame, device: torch.device, valid_fraction: float | None = None, grey_blur_px: float = 0.0,
        grey: np.ndarray | None = None,
    ) -> DeviceFrame:
        return cls(
            index=frame.index,
            timestamp=frame.timestamp,
            color=torch.from_numpy(np.ascontiguousarray(frame.color, dtype=np.float32)).to(device),
            depth=torch.from_numpy(np.ascontiguousarray(frame.depth, dtype=np.float32)).to(device),
            camera=frame.camera,
            known_valid_fraction=valid_fraction,
            depth_offset=frame.depth_offset,
            grey_blur_px=grey_blur_px,
            host_grey=grey,
        )

    @property
    def intensity_with_gradients(self) -> torch.Tensor:
        """(3, H, W) planes: grey level (low-passed by ``grey_blur_px`` when set) and its
        central-difference derivatives in u and v, computed once.

        Photometric alignment samples all three at sub-pixel positions with one bilinear lookup;
        sampled central differences vary smoothly, where the bilinear interpolant's own slope
        jumps at every pixel border. OpenCV's filters on the host copy write each plane in place
        (a third of the time torch's elementwise passes take on a CPU, and no interleaving copy).
        """
        if self._intensity is None:
            planes = np.empty((3, *self.color.shape[:2]), np.float32)
            if self.host_grey is None:
                cv2.cvtColor(self.color.cpu().numpy(), cv2.COLOR_RGB2GRAY, dst=planes[0])
            grey = planes[0] if self.host_grey is None else self.host_grey
            if self.grey_blur_px > 0:
                cv2.GaussianBlur(grey, (0, 0), self.grey_blur_px, dst=planes[0], borderType=cv2.BORDER_REPLICATE)
            elif self.host_grey is not None:
                planes[0] = self.host_grey
            self.host_grey = None  # used: planes recomputed after release_lookups convert again
            for plane, kernel in ((planes[1], _CENTRAL_DIFFERENCE), (planes[2], _CENTRAL_DIFFERENCE.T)):
                cv2.filter2D(planes[0], -1, kernel, dst=plane, borderType=cv2.BORDER_REPLICATE)
            self._intensity = torch.from_numpy(planes).to(self.color.device)
        return self._intensity

    @property
    def depth_with_gradients(self) -> torch.Tensor:
        """(4, H, W) planes: depth, validity (1 where measured), and the depth's central
        differences in u and v (0 where a neighbour is missing), computed once for bilinear
        lookups: a sampled validity below 1 marks a blend with a missing pixel."""
        if self._depth_samples is None:
            planes = np.empty((4, *self.depth.shape), np.float32)
            planes[0] = self.depth.cpu().numpy()
            np.greater(planes[0], 0, out=planes[1])
            for plane, kernel in ((planes[2], _CENTRAL_DIFFERENCE), (planes[3], _CENTRAL_DIFFERENCE.T)):
                cv2.filter2D(planes[0], -1, kernel, dst=plane, borderType=cv2.BORDER_CONSTANT)
                plane *= cv2.erode(planes[1], np.ones(kernel.shape, np.uint8), borderType=cv2.BORDER_CONSTANT,
                                   borderValue=0)
            self._depth_samples = torch.from_numpy(planes).to(self.depth.device)
        return self._depth_samples

    def compute_lookups(self) -> None:
        """Fill both lookup plane caches now (a live tracker does it in its prepare thread)."""
        _ = self.intensity_with_gradients, self.depth_with_gradients

    def release_depth_lookups(self) -> None:
        """Free the depth planes (5 MB): only the frame being tracked samples them."""
        self._depth_samples = None

    def release_lookups(self) -> None:
        """Free all lookup planes (9 MB), for a frame kept only as a keyframe; they are
        recomputed if it serves as a reference again."""
        self._depth_samples = self._intensity = None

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
