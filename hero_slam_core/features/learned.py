"""The learned front-end: SuperPoint keypoints matched by LightGlue.

Neither network's weights ship with this project, because their licences differ from it; the
user downloads them and passes the paths. Anything wrong with a weight file is a user error
(:class:`ConfigError`) naming the file and what to fetch instead.
"""

from __future__ import annotations

import pickle
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError
from .base import DenseDescriptors, FrameFeatures, FrontEnd, to_gray_uint8
from .lightglue import LightGlue, canonical_state_dict
from .superpoint import SuperPoint

SUPERPOINT_SOURCE = (
    "weights/superpoint_v1.pth from https://github.com/magicleap/SuperPointPretrainedNetwork "
    "(Magic Leap licence: academic or non-profit noncommercial research use only)"
)
LIGHTGLUE_SOURCE = (
    "superpoint_lightglue.pth from the cvg/LightGlue releases, "
    "https://github.com/cvg/LightGlue/releases/download/v0.1_arxiv/superpoint_lightglue.pth (Apache-2.0)"
)
_LISTED_KEYS = 5


def _listing(keys: list[str]) -> str:
    more = f" and {len(keys) - _LISTED_KEYS} more" if len(keys) > _LISTED_KEYS else ""
    return ", ".join(keys[:_LISTED_KEYS]) + more


def _shape(value: object) -> str:
    return str(tuple(value.shape)) if isinstance(value, torch.Tensor) else type(value).__name__


def load_weights(
    module: nn.Module,
    path: Path,
    source: str,
    convert: Callable[[dict[str, torch.Tensor]], dict[str, torch.Tensor]] = dict,
) -> None:
    """Load a state dict file into ``module`` (taking the file's tensors as its parameters, so
    ``module`` may live on the meta device), or say what is wrong with the file and where the
    right one comes from. ``weights_only`` loading never runs code from the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"weight file {path} not found; download {source}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, OSError, EOFError, ValueError, pickle.UnpicklingError) as error:
        raise ConfigError(f"cannot read weight file {path} ({error}); download {source}") from error
    if not isinstance(state, dict):
        raise ConfigError(f"weight file {path} holds a {type(state).__name__}, not a state dict; download {source}")
    state = convert(state)
    expected = module.state_dict()
    missing = [key for key in expected if key not in state]
    unexpected = [key for key in state if key not in expected]
    reshaped = [
        f"{key} {_shape(state[key])} (expected {_shape(value)})"
        for key, value in expected.items()
        if key in state and _shape(state[key]) != _shape(value)
    ]
    problems = [
        f"{label}: {_listing(keys)}"
        for label, keys in (("missing keys", missing), ("unexpected keys", unexpected), ("wrong shapes", reshaped))
        if keys
    ]
    if problems:
        report = "; ".join(problems)
        raise ConfigError(f"weight file {path} does not fit {type(module).__name__} ({report}); download {source}")
    module.load_state_dict(state, assign=True)


class SuperPointLightGlue(FrontEnd):
    """SuperPoint detection and description, LightGlue matching, on one torch device."""

    name = "superpoint_lightglue"

    def __init__(
        self,
        superpoint_weights: Path,
        lightglue_weights: Path,
        device: torch.device | str = "cpu",
        max_keypoints: int | None = 1024,
        nms_radius: int = 4,
        detection_threshold: float = 0.005,
        match_threshold: float = 0.1,
    ) -> None:
        self.device = torch.device(device)
        # Built without storage: the weight files replace every parameter, so initialising
        # them first would be wasted work.
        with torch.device("meta"):
            self.superpoint = SuperPoint(nms_radius, detection_threshold, max_keypoints)
            self.lightglue = LightGlue(match_threshold)
        load_weights(self.superpoint, superpoint_weights, SUPERPOINT_SOURCE)
        load_weights(self.lightglue, lightglue_weights, LIGHTGLUE_SOURCE, canonical_state_dict)
        self.superpoint.eval().to(self.device)
        self.lightglue.eval().to(self.device)

    def detect(self, color: np.ndarray, grey: np.ndarray | None = None) -> FrameFeatures:
        if color.ndim != 3 or color.shape[2] != 3:
            raise ValueError(f"expected an (H, W, 3) RGB image, got shape {color.shape}")
        # Quantised luminance, as the published SuperPoint saw its grayscale training images.
        gray = torch.from_numpy(to_gray_uint8(color, grey)).to(self.device, torch.float32) / 255.0
        with torch.inference_mode():
            found = self.superpoint(gray[None, None])
        height, width = gray.shape
        return FrameFeatures(
            keypoints=found.keypoints.cpu().numpy().astype(np.float32),
            descriptors=found.descriptors,
            scores=found.scores.cpu().numpy(),
            image_size=(width, height),
            # A clone outside inference mode, so a descriptor loss can backpropagate through it.
            dense=DenseDescriptors(values=found.dense.values.clone(), stride=found.dense.stride),
        )

    def match(self, first: FrameFeatures, second: FrameFeatures, first_rows: np.ndarray | None = None) -> np.ndarray:
        def inputs(frame: FrameFeatures) -> tuple[torch.Tensor, torch.Tensor, tuple[int, int]]:
            keypoints = torch.as_tensor(frame.keypoints, dtype=torch.float32, device=self.device)
            descriptors = torch.as_tensor(frame.descriptors, dtype=torch.float32, device=self.device)
            return keypoints, descriptors, frame.image_size

        with torch.inference_mode():
            matches, _ = self.lightglue(*inputs(first), *inputs(second))
        matches = matches.cpu().numpy().astype(np.int64)
        # LightGlue's attention sees every keypoint of both: the others' matches are dropped after.
        return matches if first_rows is None else matches[np.isin(matches[:, 0], first_rows)]
