"""OneBlob encoding (Mueller et al., "Neural importance sampling"), as tcnn implements it.

Each coordinate is smeared by a quartic kernel of radius one bin and the mass falling in
each of ``n_bins`` bins of [0,1] becomes a feature. Co-SLAM feeds it to both decoders so
they see a smooth, coarse position code next to the high-frequency hash features.
"""

from __future__ import annotations

import torch
from torch import nn

from ..errors import ConfigError


def quartic_cdf(v: torch.Tensor) -> torch.Tensor:
    """CDF of the kernel 15/16 (1 - v^2)^2 on [-1, 1]: clamp(15/16 v (1 - 2/3 v^2 + 1/5 v^4) + 1/2, 0, 1).

    The polynomial is monotone (its derivative is the kernel) and reaches 0 and 1 at v = -1
    and 1, so clamping v instead of the result is the same function; Horner form.
    """
    v = v.clamp(-1.0, 1.0)
    v2 = v * v
    return (v2 * (3.0 / 16.0) - 5.0 / 8.0).mul_(v2).add_(15.0 / 16.0).mul_(v).add_(0.5)


class OneBlob(nn.Module):
    """Encode points (N, 3) to (N, 3 * n_bins), axis-major: bin j of axis a is column a * n_bins + j."""

    def __init__(self, n_bins: int = 16) -> None:
        super().__init__()
        if n_bins < 1:
            raise ConfigError(f"OneBlob: n_bins must be >= 1, got {n_bins}")
        self.n_bins = n_bins
        self.output_dim = 3 * n_bins
        edges = torch.arange(n_bins + 1, dtype=torch.float32) / n_bins
        self.register_buffer("_edges", edges, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 2 or x.shape[1] != 3:
            raise ValueError(f"OneBlob expects points of shape (N, 3), got {tuple(x.shape)}")
        # Kernel CDF at every bin edge, then differences: each edge is evaluated once.
        cdf = quartic_cdf((self._edges - x[:, :, None]) * self.n_bins)  # (N, 3, n_bins + 1)
        return (cdf[:, :, 1:] - cdf[:, :, :-1]).flatten(1)
