"""Volume rendering of the SDF field along camera rays (Co-SLAM style).

Ray directions have unit z in the camera frame, so a sample's parameter along the ray is its
z-depth and rendered depth compares directly with the depth image.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .config import RenderConfig
from .geometry import PinholeCamera, pixel_directions


@dataclass
class RenderOutput:
    """Per-ray rendered colour and depth plus the per-sample values the losses need."""

    rgb: torch.Tensor  # (N, 3)
    depth: torch.Tensor  # (N,)
    sdf: torch.Tensor  # (N, S) raw field output, in truncation units
    z_vals: torch.Tensor  # (N, S)
    weights: torch.Tensor  # (N, S)


def rays_from_pixels(
    camera: PinholeCamera, pose: torch.Tensor, u: torch.Tensor, v: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """World-frame ray origins and unit-z directions for pixels (u, v) of a camera at ``pose`` (c2w)."""
    dirs_cam = pixel_directions(camera, u, v)
    return rays_from_directions(dirs_cam, pose)


def rays_from_directions(dirs_cam: torch.Tensor, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotate camera-frame directions by ``pose`` (4, 4) or per-ray poses (N, 4, 4)."""
    if pose.dim() == 2:
        dirs = dirs_cam @ pose[:3, :3].T
        origins = pose[:3, 3].expand_as(dirs)
    else:
        dirs = (pose[:, :3, :3] @ dirs_cam[..., None])[..., 0]
        origins = pose[:, :3, 3]
    return origins, dirs


def sample_depths(target_depth: torch.Tensor, cfg: RenderConfig, perturb: bool) -> torch.Tensor:
    """Uniform samples over [near, far] plus samples around the measured depth, sorted (N, S).

    Rays without valid depth get their near-surface samples spread over [near, far] instead.
    """
    n = target_depth.shape[0]
    device, dtype = target_depth.device, target_depth.dtype
    steps = torch.linspace(0.0, 1.0, cfg.n_uniform, device=device, dtype=dtype)
    z_uniform = cfg.near + (cfg.far - cfg.near) * steps.expand(n, -1)
    if perturb and cfg.n_uniform > 1:
        mids = 0.5 * (z_uniform[:, 1:] + z_uniform[:, :-1])
        upper = torch.cat([mids, z_uniform[:, -1:]], -1)
        lower = torch.cat([z_uniform[:, :1], mids], -1)
        z_uniform = lower + (upper - lower) * torch.rand_like(z_uniform)
    if cfg.n_near_surface > 0:
        offsets = torch.linspace(-cfg.near_surface_range, cfg.near_surface_range, cfg.n_near_surface, device=device, dtype=dtype)
        z_near = target_depth[:, None] + offsets
        spread = torch.linspace(cfg.near, cfg.far, cfg.n_near_surface, device=device, dtype=dtype)
        z_near = torch.where((target_depth > 0)[:, None], z_near, spread.expand(n, -1))
        z_uniform = torch.cat([z_uniform, z_near.clamp_min(cfg.near)], -1)
    return torch.sort(z_uniform, dim=-1).values


def sdf_to_weights(sdf: torch.Tensor, z_vals: torch.Tensor, truncation: float) -> torch.Tensor:
    """Bell-shaped weights ``sigmoid(s/tr) * sigmoid(-s/tr)``, cut one truncation past the first surface.

    ``s`` is the raw field output (truncation units), as Co-SLAM, so the bell is sharp in metres.
    Samples further than one truncation behind the first zero crossing (interpolated between
    the two samples that bracket it) are masked out as occluded; the sample just behind the
    crossing is always kept, so a sample spacing coarser than the truncation cannot leave only
    free-space samples to share the weight. Weights are normalised per ray.
    """
    weights = torch.sigmoid(sdf / truncation) * torch.sigmoid(-sdf / truncation)
    crossing = (sdf[:, 1:] * sdf[:, :-1]) < 0
    has_crossing = crossing.any(dim=-1, keepdim=True)
    first = torch.argmax(crossing.to(torch.uint8), dim=-1, keepdim=True)
    s0, s1 = torch.gather(sdf, 1, first), torch.gather(sdf, 1, first + 1)
    z0, z1 = torch.gather(z_vals, 1, first), torch.gather(z_vals, 1, first + 1)
    z_cross = z0 + (z1 - z0) * s0 / (s0 - s1).where(s0 != s1, torch.ones_like(s0))
    index = torch.arange(sdf.shape[1], device=sdf.device)
    keep = (z_vals < z_cross + truncation) | (index <= first + 1) | ~has_crossing
    weights = weights * keep.to(weights.dtype)
    return weights / (weights.sum(dim=-1, keepdim=True) + 1e-8)


def render_rays(
    field, origins: torch.Tensor, dirs: torch.Tensor, target_depth: torch.Tensor, cfg: RenderConfig, perturb: bool
) -> RenderOutput:
    """Sample each ray, query the field and composite colour and depth."""
    z_vals = sample_depths(target_depth, cfg, perturb)
    points = origins[:, None, :] + dirs[:, None, :] * z_vals[..., None]
    sdf, rgb = field(points.reshape(-1, 3))
    sdf = sdf.reshape(z_vals.shape)
    rgb = rgb.reshape(*z_vals.shape, 3)
    weights = sdf_to_weights(sdf, z_vals, cfg.truncation)
    return RenderOutput(
        rgb=(weights[..., None] * rgb).sum(dim=1),
        depth=(weights * z_vals).sum(dim=1),
        sdf=sdf,
        z_vals=z_vals,
        weights=weights,
    )
