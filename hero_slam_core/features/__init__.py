"""Keypoint front-ends (ORB, SuperPoint + LightGlue) and geometric verification of matches."""

from __future__ import annotations

from pathlib import Path

import torch

from ..config import FeatureConfig
from ..errors import ConfigError
from .base import DenseDescriptors, FrameFeatures, FrontEnd
from .orb import OrbFrontEnd

__all__ = ["DenseDescriptors", "FrameFeatures", "FrontEnd", "OrbFrontEnd", "make_front_end", "make_retry_front_end"]


def _orb(cfg: FeatureConfig, device: torch.device, max_keypoints: int, fast_threshold: int) -> OrbFrontEnd:
    return OrbFrontEnd(
        max_keypoints=max_keypoints, levels=cfg.orb_levels, scale_factor=cfg.orb_scale_factor,
        fast_threshold=fast_threshold, ratio=cfg.ratio_test, dense_stride=cfg.dense_stride, device=device,
    )


def make_retry_front_end(cfg: FeatureConfig, device: torch.device) -> FrontEnd | None:
    """The denser ORB detector a frame about to be lost retries with (None: no retry)."""
    if cfg.front_end != "orb" or cfg.retry_max_keypoints <= 0:
        return None
    return _orb(cfg, device, cfg.retry_max_keypoints, cfg.retry_orb_fast_threshold)


def make_front_end(cfg: FeatureConfig, device: torch.device) -> FrontEnd:
    """The configured front-end; learned ones load their weight files here (errors name them)."""
    if cfg.front_end == "orb":
        return _orb(cfg, device, cfg.max_keypoints, cfg.orb_fast_threshold)
    if cfg.front_end == "superpoint_lightglue":
        from .learned import SuperPointLightGlue

        for key in ("superpoint_weights", "lightglue_weights"):
            if not getattr(cfg, key):
                raise ConfigError(f"features.front_end superpoint_lightglue needs features.{key} (a weight file path)")
        return SuperPointLightGlue(
            superpoint_weights=Path(cfg.superpoint_weights).expanduser(),
            lightglue_weights=Path(cfg.lightglue_weights).expanduser(),
            device=device, max_keypoints=cfg.max_keypoints, nms_radius=cfg.nms_radius,
            detection_threshold=cfg.detection_threshold, match_threshold=cfg.match_threshold,
        )
    raise ConfigError(f"unknown features.front_end '{cfg.front_end}'")
