"""Rendering losses shared by tracking and mapping (REFERENCE 1, Co-SLAM weights)."""

from __future__ import annotations

import torch

from .config import LossWeights
from .rendering import RenderOutput


def _masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    count = mask.sum()
    if count == 0:
        return pred.sum() * 0.0
    return ((pred - target) ** 2 * mask).sum() / count


def rendering_losses(
    out: RenderOutput,
    target_rgb: torch.Tensor,
    target_depth: torch.Tensor,
    truncation: float,
    weights: LossWeights,
) -> dict[str, torch.Tensor]:
    """Weighted loss terms; ``total`` is their sum.

    rgb: MSE of rendered colour; depth: MSE of rendered depth where depth is valid;
    sdf: inside the truncation band the prediction (times truncation) matches the signed
    distance to the measured surface along the ray; free_space: in front of the band the
    prediction is pushed to +1 (empty).
    """
    valid = (target_depth > 0).to(out.depth.dtype)
    rgb = ((out.rgb - target_rgb) ** 2).mean()
    depth = _masked_mse(out.depth, target_depth, valid)

    d = target_depth[:, None]
    has_depth = (d > 0).to(out.sdf.dtype)
    front = (out.z_vals < d - truncation).to(out.sdf.dtype) * has_depth
    band = ((out.z_vals - d).abs() <= truncation).to(out.sdf.dtype) * has_depth
    sdf = _masked_mse(out.sdf * truncation, (d - out.z_vals), band)
    free_space = _masked_mse(out.sdf, torch.ones_like(out.sdf), front)

    terms = {
        "rgb": weights.rgb * rgb,
        "depth": weights.depth * depth,
        "sdf": weights.sdf * sdf,
        "free_space": weights.free_space * free_space,
    }
    terms["total"] = sum(terms.values())
    return terms
