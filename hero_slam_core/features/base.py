"""The keypoint front-end interface: detect keypoints and descriptors, match two frames.

Front-ends differ in how they describe and match (binary ORB, learned SuperPoint +
LightGlue), but tracking only needs what this module defines: pixel keypoints, per-keypoint
descriptors the same front-end can match, and optionally a dense descriptor map for the
dense-descriptor loss L_fd.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F


class DescriptorField(abc.ABC):
    """Descriptors defined at every pixel position, for the dense-descriptor loss L_fd."""

    @abc.abstractmethod
    def sample(self, xy: torch.Tensor) -> torch.Tensor:
        """Bilinearly interpolated descriptors (N, C) at pixel positions ``xy`` (N, 2);
        differentiable in ``xy``, so a loss on them moves whatever produced the positions."""


@dataclass
class DenseDescriptors(DescriptorField):
    """A (C, Hd, Wd) descriptor map at ``stride`` pixels per cell.

    Cell k covers pixels [stride*k, stride*(k+1)); its centre is at pixel
    ``stride*k + (stride-1)/2``, which is where its value is taken to hold.
    """

    values: torch.Tensor
    stride: int = 1

    def sample(self, xy: torch.Tensor) -> torch.Tensor:
        _, hd, wd = self.values.shape
        offset = (self.stride - 1) / 2.0
        gx = (xy[:, 0] - offset) / (self.stride * max(wd - 1, 1)) * 2 - 1
        gy = (xy[:, 1] - offset) / (self.stride * max(hd - 1, 1)) * 2 - 1
        grid = torch.stack([gx, gy], dim=-1).view(1, 1, -1, 2)
        out = F.grid_sample(self.values[None], grid, mode="bilinear", padding_mode="border", align_corners=True)
        return out[0, :, 0].T


@dataclass
class FrameFeatures:
    """Keypoints of one image and what the front-end needs to match them."""

    keypoints: np.ndarray  # (N, 2) float32 pixel x, y
    descriptors: np.ndarray | torch.Tensor  # (N, D): uint8 bits (ORB) or float (learned)
    scores: np.ndarray  # (N,) detector response, higher is stronger
    image_size: tuple[int, int]  # (width, height)
    dense: DescriptorField | None = None
    # Localisation uncertainty (pixels, 1 sigma) per keypoint: a pyramid detector's coarse
    # levels place keypoints less precisely. None = one pixel for all.
    sigmas: np.ndarray | None = None

    def keypoint_sigmas(self, indices: np.ndarray) -> np.ndarray:
        if self.sigmas is None:
            return np.ones(len(indices), dtype=np.float32)
        return self.sigmas[indices].astype(np.float32)

    def __len__(self) -> int:
        return len(self.keypoints)


class FrontEnd(abc.ABC):
    """Detects and matches keypoints; one instance per tracker (it may hold a network)."""

    name: str = "front-end"

    @abc.abstractmethod
    def detect(self, color: np.ndarray, grey: np.ndarray | None = None) -> FrameFeatures:
        """Features of an RGB image, float32 (H, W, 3) in [0, 1]; ``grey``: its :func:`luminance`
        where the caller has worked it out already."""

    @abc.abstractmethod
    def match(self, first: FrameFeatures, second: FrameFeatures, first_rows: np.ndarray | None = None) -> np.ndarray:
        """Index pairs (M, 2) int64: row (a, b) matches ``first`` keypoint a to ``second`` keypoint b.

        ``first_rows`` (ascending indices; None: all): the keypoints of ``first`` a match may
        start from. A reference's keypoints without depth cannot be verified: leaving them out
        gives the matches the others would have got (they still take part as competitors where
        the method compares candidates), without their share of the search."""


def luminance(color: np.ndarray) -> np.ndarray:
    """ITU-R 601 luminance (H, W) float32 of an RGB image in [0, 1]: the grey level of the
    keypoint detectors and of the photometric residuals (``DeviceFrame``), worked out once a frame."""
    return cv2.cvtColor(np.ascontiguousarray(color, dtype=np.float32), cv2.COLOR_RGB2GRAY)


def to_gray_uint8(color: np.ndarray, grey: np.ndarray | None = None) -> np.ndarray:
    """ITU-R 601 luminance as uint8 (rounded half up, saturated), the input OpenCV detectors
    expect; from ``grey``, the colour's :func:`luminance`, where the caller has it."""
    level = (luminance(color) if grey is None else grey) * np.float32(255.0)
    level += np.float32(0.5)
    return np.clip(level, 0, 255, out=level).astype(np.uint8)
