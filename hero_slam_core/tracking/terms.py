"""Tracking loss terms: the seam where rendering and feature-metric losses join.

A tracking term is prepared once per frame (it may sample pixels, detect features, look at
the previous frame) and then evaluated at candidate poses inside the optimisation loop. The
tracker sums every term's weighted losses, so new families of losses plug in without the
tracker changing.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Callable

import torch

from ..config import LossWeights, RenderConfig
from ..features.base import FrameFeatures
from ..features.verification import Correspondences
from ..frames import DeviceFrame, sample_pixels
from ..geometry import pixel_directions
from ..losses import rendering_losses
from ..rendering import rays_from_directions, render_rays
from .gauss_newton import Linearisation


@dataclass
class TrackingContext:
    """What a term may use besides the current frame.

    ``reference`` is the already-posed frame the warping losses compare against (the last
    tracked frame, or a keyframe when relocalising); ``correspondences`` are its verified
    keypoint matches into the current frame, whose ``features`` the front-end computed.
    """

    reference: DeviceFrame | None = None
    reference_pose: torch.Tensor | None = None
    correspondences: Correspondences | None = None
    features: FrameFeatures | None = None
    # Depth camera in the colour camera (T_colour^-1 T_depth) of this frame and of the
    # reference, when their depth images were taken apart from the colour ones (None: together).
    depth_motion: torch.Tensor | None = None
    reference_depth_motion: torch.Tensor | None = None


class TrackingTerm(abc.ABC):
    """One family of tracking losses, differentiable in the candidate pose."""

    name: str = "term"

    @abc.abstractmethod
    def prepare(self, frame: DeviceFrame, context: TrackingContext) -> bool:
        """Per-frame setup; returns False when the term has nothing to say about this frame."""

    @abc.abstractmethod
    def losses(self, pose: torch.Tensor) -> dict[str, torch.Tensor]:
        """Weighted loss terms at camera-to-world ``pose`` (4, 4); keys are reported per term."""

    def linearise(self, pose: torch.Tensor, jacobian: bool = True) -> Linearisation | None:
        """Residual rows for the Levenberg-Marquardt refinement (without ``jacobian``, the
        residuals alone); terms without a residual form (the rendering losses) take part
        through ``losses`` only."""
        return None


class RenderingTerm(TrackingTerm):
    """Co-SLAM's rendering losses on a fixed pixel sample of the current frame.

    The pixel set is drawn once per frame so that losses at different candidate poses are
    comparable (the tracker keeps the best-loss pose). ``field`` is a callable returning the
    current field, because the mapper may rebuild it (reset) between frames.
    """

    name = "rendering"

    def __init__(
        self,
        field: Callable[[], torch.nn.Module],
        render: RenderConfig,
        weights: LossWeights,
        n_pixels: int,
        border: int,
        generator: torch.Generator,
    ):
        self.field = field
        self.render = render
        self.weights = weights
        self.n_pixels = n_pixels
        self.border = border
        self.generator = generator
        self._dirs = self._rgb = self._depth = None

    def prepare(self, frame: DeviceFrame, context: TrackingContext) -> bool:
        u, v = sample_pixels(frame, self.n_pixels, self.border, self.generator)
        self._dirs = pixel_directions(frame.camera, u.float(), v.float())
        self._rgb = frame.color[v, u]
        self._depth = frame.depth[v, u]
        return bool((self._depth > 0).any())

    def losses(self, pose: torch.Tensor) -> dict[str, torch.Tensor]:
        origins, dirs = rays_from_directions(self._dirs, pose)
        field = self.field()
        with field.frozen_grid():
            out = render_rays(field, origins, dirs, self._depth, self.render, perturb=False)
        terms = rendering_losses(out, self._rgb, self._depth, self.render.truncation, self.weights)
        return {key: value for key, value in terms.items() if key != "total"}
