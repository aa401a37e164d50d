"""ORB keypoints with mutual-nearest-neighbour + ratio-test matching: the CPU front-end.

ORB has no dense descriptor head, so for the dense-descriptor loss this front-end provides
locally normalised intensity patches (each cell's 3x3 neighbourhood of a smoothed image,
zero-mean and unit-norm): cheap, illumination-invariant and smooth enough to interpolate, and
computed only where the loss samples them.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ..parallel import in_background
from .base import DescriptorField, FrameFeatures, FrontEnd, to_gray_uint8


def mutual_ratio_matches(distances: np.ndarray, nearest: np.ndarray, backward: np.ndarray, ratio: float,
                         query: np.ndarray | None = None) -> np.ndarray:
    """(M, 2) index pairs a -> b that pass Lowe's ratio test and are mutual.

    ``distances`` and ``nearest`` (Na, 2) hold each a's two nearest b's, best first, for the a's
    ``query`` (their indices; None: 0 .. Na-1); ``backward`` (Nb,) each b's nearest a. A pair is
    kept when its best distance is at most ``ratio`` times the second best and b's nearest a is
    a again.
    """
    query = np.arange(len(nearest)) if query is None else query
    best = nearest[:, 0].astype(np.int64)
    keep = (distances[:, 0] <= ratio * distances[:, 1]) & (backward[best] == query)
    return np.stack([query[keep], best[keep]], axis=1).astype(np.int64).reshape(-1, 2)


_NEIGHBOURS = 3  # each cell's descriptor: its 3x3 neighbourhood of cells


class NeighbourhoodDescriptors(DescriptorField):
    """Zero-mean, unit-norm 3x3 neighbourhoods of a smoothed, ``stride``-times smaller image.

    Tracking samples them at a few hundred keypoints a frame, so each sample computes the four
    cells it interpolates between from the image, instead of every cell being computed up
    front (a 640x480 frame's 76 800 cells cost the live tracker's prepare stage about 2 ms);
    ``values`` gives the whole map, for inspection. Cell k's centre is at pixel
    ``stride*k + (stride-1)/2``, as for :class:`DenseDescriptors`. The constants of a sample are
    tensors made here: on a CPU a few hundred points cost what its tensor operations' count does.
    """

    def __init__(self, small: torch.Tensor, stride: int):
        self.stride = stride
        self.shape = tuple(small.shape)  # (Hd, Wd) cells
        hd, wd = self.shape
        padded = F.pad(small[None, None], (1, 1, 1, 1), mode="replicate")[0, 0]
        self._row_length = padded.shape[1]
        self._flat = padded.reshape(-1)
        device, row = small.device, self._row_length
        offsets = torch.arange(_NEIGHBOURS, device=device)
        # A cell's neighbourhood in the flat padded image, from its top-left neighbour's index.
        self._neighbours = (offsets[:, None] * row + offsets[None, :]).reshape(-1)
        # The four cells a sample interpolates between, from the top-left one: (x0, y0), (x1, y0),
        # (x0, y1), (x1, y1), each with its neighbourhood.
        self._corner_neighbours = torch.tensor([0, 1, row, row + 1], device=device)[:, None] + self._neighbours
        # Pixel -> cell coordinates, held inside the map as grid_sample's border padding does; the
        # top-left corner at most one cell before the last (its neighbour's weight is 0 at the last).
        self._cell_scale = torch.tensor(1.0 / stride, device=device)
        self._cell_shift = torch.tensor(-(stride - 1) / 2.0 / stride, device=device)
        self._lowest = torch.zeros(2, device=device)
        self._highest = torch.tensor([wd - 1.0, hd - 1.0], device=device)
        self._highest_corner = torch.tensor([max(wd - 2, 0), max(hd - 2, 0)], dtype=torch.float32, device=device)
        self._flat_strides = torch.tensor([1.0, float(row)], device=device)

    @staticmethod
    def _normalised(values: torch.Tensor) -> torch.Tensor:
        """Neighbourhoods (..., 9) less their mean, over their norm (+1e-3: flat ones stay near 0)."""
        values = values - values.mean(-1, keepdim=True)
        return values / (torch.linalg.vector_norm(values, dim=-1, keepdim=True) + 1e-3)

    @property
    def values(self) -> torch.Tensor:
        """The whole (9, Hd, Wd) map."""
        hd, wd = self.shape
        device = self._flat.device
        top_left = torch.arange(hd, device=device)[:, None] * self._row_length + torch.arange(wd, device=device)
        return self._normalised(self._flat[top_left[..., None] + self._neighbours]).permute(2, 0, 1)

    def sample(self, xy: torch.Tensor) -> torch.Tensor:
        cell = torch.clamp(torch.addcmul(self._cell_shift, xy, self._cell_scale), self._lowest, self._highest)  # (N, 2)
        corner = torch.minimum(cell.detach().floor(), self._highest_corner)
        top_left = (corner * self._flat_strides).sum(-1).long()  # exact: far below 2^24 cells
        # index_select of the flat indices: a third of what advanced indexing costs here.
        gathered = self._flat.index_select(0, (top_left[:, None, None] + self._corner_neighbours).reshape(-1))
        corners = self._normalised(gathered.reshape(-1, 4, _NEIGHBOURS**2))  # (N, 4, 9)
        fraction = cell - corner  # (N, 2): x, y
        along = torch.stack([1 - fraction, fraction], dim=-1)  # (N, 2 axes, 2 sides)
        weights = (along[:, 1, :, None] * along[:, 0, None, :]).reshape(-1, 1, 4)  # y side major, as the corners
        return torch.bmm(weights, corners)[:, 0]


def normalised_patch_descriptors(gray: np.ndarray, stride: int, device: torch.device) -> NeighbourhoodDescriptors:
    """ORB's dense descriptors of a grey image (see :class:`NeighbourhoodDescriptors`).

    Each cell is the mean of its stride x stride pixels (area resampling), so its value sits
    at the cell centre; all in float, so brightness changes are not rounded into the descriptors.
    """
    image = gray.astype(np.float32) * np.float32(1 / 255.0)
    h, w = gray.shape
    if stride > 1:
        image = cv2.resize(image, (w // stride, h // stride), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(image, (0, 0), sigmaX=1.0 / stride)  # about one full-resolution pixel
    return NeighbourhoodDescriptors(torch.from_numpy(small).to(device), stride)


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

    def detect(self, color: np.ndarray, grey: np.ndarray | None = None) -> FrameFeatures:
        gray = to_gray_uint8(color, grey)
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

    def match(self, first: FrameFeatures, second: FrameFeatures, first_rows: np.ndarray | None = None) -> np.ndarray:
        queries = first.descriptors if first_rows is None else first.descriptors[first_rows]
        if len(first) < 2 or len(second) < 2 or not len(queries):
            return np.zeros((0, 2), dtype=np.int64)
        # Brute-force Hamming nearest neighbours as arrays (no per-match Python objects), from
        # the a's that may match; the backward search below runs against all of first's.
        distances, nearest = cv2.batchDistance(queries, second.descriptors, cv2.CV_32S,
                                               normType=cv2.NORM_HAMMING, K=2)
        # Only a b that is some a's nearest and passes the ratio test can be in a mutual pair:
        # the backward search runs from those alone (often under half of them).
        passing = np.unique(nearest[distances[:, 0] <= self.ratio * distances[:, 1], 0])
        backward = np.full(len(second), -1, dtype=np.int64)
        if len(passing):
            _, nearest_back = cv2.batchDistance(second.descriptors[passing], first.descriptors, cv2.CV_32S,
                                                normType=cv2.NORM_HAMMING, K=1)
            backward[passing] = nearest_back[:, 0]
        return mutual_ratio_matches(distances, nearest, backward, self.ratio, first_rows)
