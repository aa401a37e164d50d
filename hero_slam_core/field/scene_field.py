"""The scene model: hash grid + OneBlob encodings and the SDF / colour decoders (REFERENCE 1).

Points arrive in world metres; the field owns the scene bounds, so callers never normalise
by hand and the mesher, renderer and trainer all agree on the mapping to [0,1]^3.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np
import torch
from torch import nn

from ..config import FieldConfig
from ..errors import ConfigError
from .hash_grid import HashGrid, per_level_scale
from .oneblob import OneBlob


def bias_free_mlp(in_dim: int, hidden_dim: int, out_dim: int, n_layers: int) -> nn.Sequential:
    """``n_layers`` bias-free linear layers with ReLU between them (tcnn FullyFusedMLP style)."""
    dims = [in_dim] + [hidden_dim] * (n_layers - 1) + [out_dim]
    layers: list[nn.Module] = []
    for i in range(n_layers):
        layers.append(nn.Linear(dims[i], dims[i + 1], bias=False))
        if i < n_layers - 1:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _check_bounds(bounds: torch.Tensor | np.ndarray | list) -> torch.Tensor:
    if isinstance(bounds, torch.Tensor):
        bounds = bounds.detach().cpu().numpy()
    try:
        b = torch.from_numpy(np.asarray(bounds, dtype=np.float64))
    except (TypeError, ValueError):
        raise ConfigError(f"scene bounds must be a 3x2 array of numbers, got {bounds!r}") from None
    if b.shape != (3, 2) or not torch.isfinite(b).all() or not (b[:, 1] > b[:, 0]).all():
        raise ConfigError(
            f"scene bounds must be finite [[xmin, xmax], [ymin, ymax], [zmin, zmax]] with max > min, got {b.tolist()}"
        )
    return b.to(torch.float32)


def _check_config(cfg: FieldConfig) -> None:
    if cfg.n_layers < 1 or cfg.hidden_dim < 1 or cfg.geo_feat_dim < 0 or cfg.finest_voxel <= 0:
        raise ConfigError(
            f"field: need n_layers >= 1, hidden_dim >= 1, geo_feat_dim >= 0 and finest_voxel > 0, got "
            f"{cfg.n_layers}, {cfg.hidden_dim}, {cfg.geo_feat_dim}, {cfg.finest_voxel}"
        )


class SceneField(nn.Module):
    """Neural SDF + colour field over a fixed world-space box."""

    def __init__(self, cfg: FieldConfig, bounds: torch.Tensor | np.ndarray | list) -> None:
        super().__init__()
        _check_config(cfg)
        self.register_buffer("bounds", _check_bounds(bounds))
        extent = (self.bounds[:, 1] - self.bounds[:, 0]).double()
        self.finest_resolution = float(extent.max()) / cfg.finest_voxel
        # A box smaller than the base level would give b < 1: keep every level at base then.
        finest = max(self.finest_resolution, float(cfg.base_resolution))
        self.grid = HashGrid(
            n_levels=cfg.n_levels,
            features_per_level=cfg.features_per_level,
            log2_hashmap_size=cfg.log2_hashmap_size,
            base_resolution=cfg.base_resolution,
            per_level_scale=per_level_scale(finest, cfg.base_resolution, cfg.n_levels),
        )
        self.oneblob = OneBlob(cfg.oneblob_bins)
        self.geo_feat_dim = cfg.geo_feat_dim
        self.geometry = bias_free_mlp(
            self.grid.output_dim + self.oneblob.output_dim, cfg.hidden_dim, 1 + cfg.geo_feat_dim, cfg.n_layers
        )
        self.colour = bias_free_mlp(self.oneblob.output_dim + cfg.geo_feat_dim, cfg.hidden_dim, 3, cfg.n_layers)

    def normalise(self, points_world: torch.Tensor) -> torch.Tensor:
        """World metres -> [0,1]^3 of the bounds; points outside (or non-finite) land on the box."""
        lo, hi = self.bounds[:, 0], self.bounds[:, 1]
        unit = (points_world.to(lo.dtype) - lo) / (hi - lo)
        return torch.nan_to_num(unit, nan=0.0, posinf=1.0, neginf=0.0).clamp(0.0, 1.0)

    @contextlib.contextmanager
    def frozen_grid(self):
        """Within the block the grid table gets no gradient (tracking needs only point gradients)."""
        previous, self.grid.frozen = self.grid.frozen, True
        try:
            yield self
        finally:
            self.grid.frozen = previous

    def _geometry(self, points_world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.normalise(points_world)
        blob = self.oneblob(x)
        out = self.geometry(torch.cat([self.grid(x), blob], dim=-1))
        return out[:, 0], out[:, 1:], blob

    def forward(self, points_world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw SDF (N,) and colour in [0,1] (N, 3) at world points (N, 3)."""
        sdf, geo_feat, blob = self._geometry(points_world)
        rgb = torch.sigmoid(self.colour(torch.cat([blob, geo_feat], dim=-1)))
        return sdf, rgb

    def sdf(self, points_world: torch.Tensor, chunk: int = 1 << 17) -> torch.Tensor:
        """Raw SDF (N,) only: the colour decoder is skipped (marching cubes, free-space checks).

        Evaluated ``chunk`` points at a time: the grid needs ~2.5 kB of temporaries per point,
        so a whole marching-cubes volume at once would not fit in memory.
        """
        parts = [self._geometry(p)[0] for p in points_world.split(chunk)]
        return torch.cat(parts) if parts else points_world.new_zeros(0)

    def smoothness_loss(self, n_points: int, voxel: float) -> torch.Tensor:
        """Mean squared difference of hash features between lattice neighbours (Co-SLAM's L_smooth).

        The lattice has ``n_points`` points per axis spaced ``voxel`` metres and is placed
        uniformly at random inside the bounds (where it is larger than the box along an axis
        it starts at the box's lower face and the grid clamps the overhang). The sum over the
        three axes is divided by ``n_points**3``.
        """
        if n_points < 2 or voxel <= 0:
            raise ConfigError(f"smoothness lattice needs n_points >= 2 and voxel > 0, got {n_points}, {voxel}")
        device = self.bounds.device
        lo, hi = self.bounds[:, 0], self.bounds[:, 1]
        span = (n_points - 1) * voxel
        offset = lo + torch.rand(3, device=device) * (hi - lo - span).clamp(min=0.0)
        steps = torch.arange(n_points, device=device, dtype=torch.float32) * voxel
        lattice = torch.stack(torch.meshgrid(steps, steps, steps, indexing="ij"), dim=-1) + offset
        feats = self.grid(self.normalise(lattice.view(-1, 3))).view(n_points, n_points, n_points, -1)
        tv = (
            (feats[1:] - feats[:-1]).square().sum()
            + (feats[:, 1:] - feats[:, :-1]).square().sum()
            + (feats[:, :, 1:] - feats[:, :, :-1]).square().sum()
        )
        return tv / n_points**3

    def grid_parameters(self) -> Iterator[nn.Parameter]:
        """The hash tables (one optimiser group; Co-SLAM gives them their own learning rate)."""
        return self.grid.parameters()

    def decoder_parameters(self) -> Iterator[nn.Parameter]:
        """Weights of both MLP decoders."""
        yield from self.geometry.parameters()
        yield from self.colour.parameters()
