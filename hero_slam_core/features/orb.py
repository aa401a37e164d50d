"""ORB keypoints with mutual-nearest-neighbour + ratio-test matching: the CPU front-end.

ORB has no dense descriptor head, so for the dense-descriptor loss this front-end provides
locally normalised intensity patches (each cell's 3x3 neighbourhood of a smoothed image,
zero-mean and unit-norm): cheap, illumination-invariant and smooth enough to interpolate.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from ..parallel import in_background
from .base import DenseDescriptors, FrameFeatures, FrontEnd, to_gray_uint8


def mutual_ratio_matches(distances: np.ndarray, nearest: np.ndarray, backward: np.ndarray, ratio: float) -> np.ndarray:
    """(M, 2) index pairs a -> b that pass Lowe's ratio test and are mutual.

    ``distances`` and ``nearest`` (Na, 2) hold each a's two nearest b's, best first;
    ``backward`` (Nb,) each b's nearest a. A pair is kept when its best distance is at most
    ``ratio`` times the second best and b's nearest a is a again.
    """
    query = np.arange(len(nearest))
    best = nearest[:, 0].astype(np.int64)
    keep = (distances[:, 0] <= ratio * distances[:, 1]) & (backward[best] == query)
    return np.stack([query[keep], best[keep]], axis=1).astype(np.int64).reshape(-1, 2)


def normalised_patch_descriptors(gray: np.ndarray, stride: int, device: torch.device) -> DenseDescriptors:
    """(9, H/stride, W/stride) zero-mean unit-norm 3x3 neighbourhoods of the smoothed image.

    Each cell is the mean of its stride x stride pixels (area resampling), so its value sits
    at the cell centre as DenseDescriptors assumes; all in float, so brightness changes are
    not rounded into the descriptors.
    """
    image = gray.astype(np.float32) * np.float32(1 / 255.0)
    h, w = gray.shape
    if stride > 1:
        image = cv2.resize(image, (w // stride, h // stride), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(image, (0, 0), sigmaX=1.0 / stride)  # about one full-resolution pixel
    padded = cv2.copyMakeBorder(small, 1, 1, 1, 1, cv2.BORDER_REPLICATE)
    h, w = small.shape
    channels = np.stack([padded[dy : dy + h, dx : dx + w] for dy in range(3) for dx in range(3)])
    channels -= channels.mean(axis=0, keepdims=True)
    channels /= np.sqrt(np.einsum("kij,kij->ij", channels, channels))[None] + 1e-3
    return DenseDescriptors(torch.from_numpy(channels).to(device), stride=stride)


class OrbFrontEnd(FrontEnd):
    """OpenCV ORB detector/descriptor and brute-force Hamming matching."""

    name = "orb"

    def __init__(
        self,
        max_keypoints: int = 1000,
        levels: int = 8,
        scale_factor: float = 1.2,
        fast_threshold: int = 20,
        ratio: float = 0.8,
        dense_stride: int = 2,
        device: torch.device | str = "cpu",
    ):
        self.orb = cv2.ORB_create(
            nfeatures=max_keypoints, scaleFactor=scale_factor, nlevels=levels, fastThreshold=fast_threshold
        )
        self.ratio = ratio
        self.scale_factor = scale_factor
        self.dense_stride = dense_stride
        self.device = torch.device(device)

    def detect(self, color: np.ndarray) -> FrameFeatures:
        gray = to_gray_uint8(color)
        # The dense descriptors need only the grey image: a second core computes them meanwhile.
        dense = in_background(normalised_patch_descriptors, gray, self.dense_stride, self.device)
        keypoints, descriptors = self.orb.detectAndCompute(gray, None)
        h, w = gray.shape
        if descriptors is None:
            keypoints, descriptors = [], np.zeros((0, 32), dtype=np.uint8)
        return FrameFeatures(
            keypoints=cv2.KeyPoint_convert(keypoints).reshape(-1, 2) if keypoints else np.zeros((0, 2), np.float32),
            descriptors=descriptors,
            scores=np.array([k.response for k in keypoints], dtype=np.float32),
            image_size=(w, h),
            dense=dense.result(),
            sigmas=np.array([self.scale_factor**k.octave for k in keypoints], dtype=np.float32),
        )

    def match(self, first: FrameFeatures, second: FrameFeatures) -> np.ndarray:
        if len(first) < 2 or len(second) < 2:
            return np.zeros((0, 2), dtype=np.int64)
        # Brute-force Hamming nearest neighbours as arrays (no per-match Python objects).
        distances, nearest = cv2.batchDistance(first.descriptors, second.descriptors, cv2.CV_32S,
                                               normType=cv2.NORM_HAMMING, K=2)
        # Only a b that is some a's nearest and passes the ratio test can be in a mutual pair:
        # the backward search runs from those alone (often under half of them).
        passing = np.unique(nearest[distances[:, 0] <= self.ratio * distances[:, 1], 0])
        backward = np.full(len(second), -1, dtype=np.int64)
        if len(passing):
            _, nearest_back = cv2.batchDistance(second.descriptors[passing], first.descriptors, cv2.CV_32S,
                                                normType=cv2.NORM_HAMMING, K=1)
            backward[passing] = nearest_back[:, 0]
        return mutual_ratio_matches(distances, nearest, backward, self.ratio)
