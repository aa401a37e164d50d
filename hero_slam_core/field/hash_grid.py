"""Multi-resolution hash grid with tiny-cuda-nn's semantics, in pure PyTorch.

Co-SLAM's field is a tcnn ``HashGrid``; reproducing its level sizes, index function and
parameter layout here lets the same configuration (and the same parameter count) run on a
CPU. The encoder is the hottest code of the whole SLAM loop, so :meth:`HashGrid.forward`
runs a fused, all-levels-at-once path with a hand-written backward; the plain per-level
:meth:`HashGrid.forward_reference` exists so tests and the benchmark can check it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial

import numpy as np
import torch
from torch import nn
from torch.autograd.function import once_differentiable

from ..errors import ConfigError
from ..parallel import shared_pool

# tcnn's "coherent prime hash" constants (the x prime is 1).
HASH_PRIMES = (1, 2654435761, 805459861)
INIT_RANGE = 1e-4

# Corner c = 4*dx + 2*dy + dz: the order used for indices and weights alike.
_CORNERS = torch.tensor([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], dtype=torch.int64)


def per_level_scale(finest_resolution: float, base_resolution: float, n_levels: int) -> float:
    """Growth factor b between levels so that level ``n_levels-1`` reaches ``finest_resolution``."""
    if n_levels < 1 or base_resolution <= 0 or finest_resolution <= 0:
        raise ConfigError(
            f"per_level_scale: need n_levels >= 1 and positive resolutions, got "
            f"finest={finest_resolution}, base={base_resolution}, n_levels={n_levels}"
        )
    if n_levels == 1:
        return 1.0
    return math.exp(math.log(finest_resolution / base_resolution) / (n_levels - 1))


def level_scales(n_levels: int, base_resolution: int, per_level_scale: float) -> np.ndarray:
    """scale_l = b^l * base - 1, evaluated in float32 exactly as tcnn does (exp2 of l*log2 b)."""
    log2_b = np.log2(np.float32(per_level_scale))
    levels = np.arange(n_levels, dtype=np.float32)
    return (np.exp2(levels * log2_b) * np.float32(base_resolution) - np.float32(1.0)).astype(np.float32)


class HashGrid(nn.Module):
    """tcnn-compatible hash-grid encoding of points in [0,1]^3 (outside points are clamped).

    Level ``l`` has ``res_l = ceil(scale_l) + 1`` vertices per axis and a table of
    ``min(next_multiple_of_8(res_l^3), 2^T)`` entries; a level whose ``res_l^3`` fits in
    ``2^T`` is indexed densely, otherwise through the spatial hash. All tables live in one
    flat parameter (``params``, entry-major, ``features_per_level`` floats per entry);
    ``level_offsets[l]`` is the first entry of level ``l``. As in tcnn every index is
    taken modulo the level's table size, which also decides the rare corners at
    ``res_l`` on dense levels.
    """

    def __init__(
        self,
        n_levels: int = 16,
        features_per_level: int = 2,
        log2_hashmap_size: int = 16,
        base_resolution: int = 16,
        per_level_scale: float = 1.5,
    ) -> None:
        super().__init__()
        if n_levels < 1 or features_per_level < 1 or not 1 <= log2_hashmap_size <= 30:
            raise ConfigError(
                f"HashGrid: need n_levels >= 1, features_per_level >= 1 and 1 <= log2_hashmap_size <= 30, "
                f"got {n_levels}, {features_per_level}, {log2_hashmap_size}"
            )
        if base_resolution < 1 or per_level_scale < 1.0:
            raise ConfigError(
                f"HashGrid: need base_resolution >= 1 and per_level_scale >= 1, "
                f"got {base_resolution}, {per_level_scale}"
            )
        self.n_levels = n_levels
        self.features_per_level = features_per_level
        self.log2_hashmap_size = log2_hashmap_size
        self.output_dim = n_levels * features_per_level

        hashmap_size = 1 << log2_hashmap_size
        scales = level_scales(n_levels, base_resolution, per_level_scale)
        self.level_scales = [float(s) for s in scales]
        self.level_resolutions = [int(math.ceil(s)) + 1 for s in scales]
        self.level_is_dense = [r**3 <= hashmap_size for r in self.level_resolutions]
        self.level_sizes = [min(-(-(r**3) // 8) * 8, hashmap_size) for r in self.level_resolutions]
        self.level_offsets = [0]
        for size in self.level_sizes:
            self.level_offsets.append(self.level_offsets[-1] + size)
        self.n_entries = self.level_offsets.pop()
        self.n_dense = sum(self.level_is_dense)  # resolutions only grow, so dense levels come first

        self.params = nn.Parameter(torch.empty(self.n_entries * features_per_level))
        # While frozen, gradients flow to the input points only (pose tracking): the backward
        # then skips the table gradient, the most expensive part of the step.
        self.frozen = False
        nn.init.uniform_(self.params, -INIT_RANGE, INIT_RANGE)
        self._register_index_buffers(hashmap_size)

    def _register_index_buffers(self, hashmap_size: int) -> None:
        """Per-level constants of the fast path, as buffers so they follow ``.to(device)``."""
        max_index = max(self.n_entries, max(r**3 + r**2 + r + 1 for r in self.level_resolutions))
        fits_int32 = (max(self.level_resolutions) + 1) * hashmap_size < 2**31 and 2 * max_index < 2**31
        index_dtype = torch.int32 if fits_int32 else torch.int64
        mask = hashmap_size - 1
        coefs = []
        for res, dense in zip(self.level_resolutions, self.level_is_dense):
            # Hash products only matter modulo 2^T, so the primes are pre-reduced: exact and
            # free of overflow in int32.
            coefs.append((1, res, res * res) if dense else tuple(p & mask for p in HASH_PRIMES))
        coef = torch.tensor(coefs, dtype=torch.int64)  # (L, 3)
        offset = torch.tensor(self.level_offsets, dtype=torch.int64)
        size = torch.tensor(self.level_sizes, dtype=torch.int64)
        ld = self.n_dense
        corner_dense = (_CORNERS[:, None, :] * coef[None, :ld, :]).sum(-1)  # (8, Ld)

        def buffer(name: str, value: torch.Tensor) -> None:
            self.register_buffer(name, value, persistent=False)

        buffer("_scale", torch.tensor(self.level_scales, dtype=torch.float32)[:, None])  # (L, 1)
        buffer("_coef", coef.t()[:, :, None].to(index_dtype).contiguous())  # (3, L, 1)
        buffer("_offset", offset[:, None].to(index_dtype))  # (L, 1)
        buffer("_dense_corner", corner_dense[:, :, None].to(index_dtype))  # (8, Ld, 1)
        buffer("_dense_size", size[:ld, None].to(index_dtype))  # (Ld, 1)
        buffer("_dense_end", (offset + size)[:ld, None].to(index_dtype))  # (Ld, 1)
        self._hash_mask = mask

    @property
    def table(self) -> torch.Tensor:
        """The parameter viewed as (entries, features_per_level)."""
        return self.params.view(self.n_entries, self.features_per_level)

    # ------------------------------------------------------------------ fast path
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Encode points (N, 3) in [0,1]^3 to features (N, n_levels * features_per_level)."""
        if x.dim() != 2 or x.shape[1] != 3:
            raise ValueError(f"HashGrid expects points of shape (N, 3), got {tuple(x.shape)}")
        params = self.params.detach() if self.frozen else self.params
        return _HashGridFunction.apply(x.to(self.params.dtype), params, self)

    def corner_indices(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat table entries of every level's 8 corners (8, L, N) and per-axis weights (3, 2, L, N).

        ``axis_w[a, 1]`` is the fractional position along axis ``a`` (the upper corner's linear
        weight) and ``axis_w[a, 0] = 1 - axis_w[a, 1]``. Corner ``c = 4 dx + 2 dy + dz``.
        The corner-major, level-then-point layout keeps every broadcast on a leading
        dimension, where PyTorch's CPU kernels stay vectorised, and results are written into
        preallocated outputs because fresh multi-megabyte tensors cost page faults.
        """
        n, n_levels, ld = x.shape[0], self.n_levels, self.n_dense
        pos = x.clamp(0.0, 1.0).t().contiguous()[:, None, :] * self._scale + 0.5  # (3, L, N)
        floor = pos.floor()
        axis_w = torch.empty((3, 2, n_levels, n), dtype=pos.dtype, device=x.device)
        torch.sub(pos, floor, out=axis_w[:, 1])
        torch.sub(1.0, axis_w[:, 1], out=axis_w[:, 0])
        lower = floor.to(self._coef.dtype)
        idx = torch.empty((8, n_levels, n), dtype=self._coef.dtype, device=x.device)
        if ld:
            c = self._coef[:, :ld]
            base = lower[0, :ld] + lower[1, :ld] * c[1] + lower[2, :ld] * c[2] + self._offset[:ld]  # (Ld, N)
            dense = torch.add(base, self._dense_corner, out=idx[:, :ld])  # (8, Ld, N)
            # tcnn takes the index modulo the table size; it is < 2 * size, so one wrap suffices.
            dense.sub_((dense >= self._dense_end) * self._dense_size)
        if ld < n_levels:
            c = self._coef[:, ld:]
            terms = torch.empty((3, 2, n_levels - ld, n), dtype=idx.dtype, device=x.device)
            torch.mul(lower[:, ld:], c, out=terms[:, 0])
            torch.add(terms[:, 0], c, out=terms[:, 1])
            # Masking each term equals masking their XOR: only the low T bits matter.
            terms.bitwise_and_(self._hash_mask)
            xy = terms[0, :, None] ^ terms[1, None, :]  # (2, 2, Lh, N)
            hashed = idx[:, ld:].view(2, 2, 2, n_levels - ld, n)
            torch.bitwise_xor(xy[:, :, None], terms[2, None, None, :], out=hashed)
            hashed.add_(self._offset[ld:])
        return idx, axis_w

    # ------------------------------------------------------------- reference path
    def forward_reference(self, x: torch.Tensor) -> torch.Tensor:
        """Straightforward per-level, per-corner encoding through plain autograd (for checks)."""
        x = x.clamp(0.0, 1.0)
        table = self.table
        features = []
        for level in range(self.n_levels):
            pos = x * self.level_scales[level] + 0.5
            lower = pos.floor()
            frac = pos - lower
            lower = lower.long()
            res, size = self.level_resolutions[level], self.level_sizes[level]
            acc = 0.0
            for corner in _CORNERS.tolist():
                c = lower + torch.tensor(corner, device=x.device)
                if self.level_is_dense[level]:
                    index = c[:, 0] + c[:, 1] * res + c[:, 2] * res * res
                else:
                    index = (c[:, 0] * HASH_PRIMES[0]) ^ (c[:, 1] * HASH_PRIMES[1]) ^ (c[:, 2] * HASH_PRIMES[2])
                index = index % size + self.level_offsets[level]
                weight = torch.ones_like(frac[:, 0])
                for axis, d in enumerate(corner):
                    weight = weight * (frac[:, axis] if d else 1.0 - frac[:, axis])
                acc = acc + weight[:, None] * table[index]
            features.append(acc)
        return torch.cat(features, dim=1)


def _corner_weights(axis_w: torch.Tensor) -> torch.Tensor:
    """Trilinear weights (8, L, N) in corner order 4*dx + 2*dy + dz."""
    wx, wy, wz = axis_w.unbind(0)
    wyz = wy[:, None] * wz[None, :]  # (2, 2, L, N)
    return (wx[:, None, None] * wyz[None]).flatten(0, 2)


# index_select on a 1-D tensor and bincount run on one core; below this many elements a
# thread hand-off costs more than it saves.
_PARALLEL_MIN = 1 << 16


def _run_parallel(jobs: list[Callable[[], None]], numel: int) -> None:
    """Run independent ATen calls on ``torch.get_num_threads()`` threads (they release the GIL)."""
    workers = min(torch.get_num_threads(), len(jobs))
    if workers < 2 or numel < _PARALLEL_MIN:
        for job in jobs:
            job()
        return
    pool = shared_pool(workers)
    for future in [pool.submit(job) for job in jobs]:
        future.result()


def _gather_rows(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """table[index] for a (M, F) table; rows of 4 or 8 bytes are gathered as one integer each."""
    row_bytes = table.shape[1] * table.element_size()
    as_int = {4: torch.int32, 8: torch.int64}.get(row_bytes)
    if as_int is None or not table.is_contiguous():
        return table.index_select(0, index)
    rows = table.view(as_int).view(-1)
    if index.device.type != "cpu":
        out = rows.index_select(0, index)
    else:
        out = torch.empty(index.shape, dtype=as_int)
        chunks = zip(index.chunk(torch.get_num_threads()), out.chunk(torch.get_num_threads()))
        _run_parallel([partial(torch.index_select, rows, 0, i, out=o) for i, o in chunks], index.numel())
    return out.view(table.dtype).view(-1, table.shape[1])


def _scatter_table_grad(
    weights: torch.Tensor, grad_fln: torch.Tensor, idx: torch.Tensor, n_entries: int
) -> torch.Tensor:
    """Flat table gradient: corner weight x upstream gradient, summed per table entry.

    On the CPU each feature is a weighted bincount (several times faster than
    ``index_add_``), the features on parallel threads; on CUDA an atomic ``index_add_``.
    """
    n_feat = grad_fln.shape[0]
    flat_idx = idx.view(-1)
    per_corner = (weights * grad_fln[:, None]).view(n_feat, -1)  # (F, 8 L N)
    grad = torch.empty((n_entries, n_feat), dtype=weights.dtype, device=weights.device)
    if weights.device.type != "cpu":
        return grad.zero_().index_add_(0, flat_idx, per_corner.t()).view(-1)

    def feature(f: int) -> None:
        grad[:, f] = torch.bincount(flat_idx, weights=per_corner[f], minlength=n_entries)

    _run_parallel([partial(feature, f) for f in range(n_feat)], flat_idx.numel())
    return grad.view(-1)


class _HashGridFunction(torch.autograd.Function):
    """Fused gather + trilinear blend; the backward scatters straight into the flat table."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, params: torch.Tensor, grid: HashGrid) -> torch.Tensor:  # type: ignore[override]
        n, n_levels, n_feat = x.shape[0], grid.n_levels, grid.features_per_level
        idx, axis_w = grid.corner_indices(x)
        weights = _corner_weights(axis_w)
        values = _gather_rows(params.view(-1, n_feat), idx.view(-1)).view(8, n_levels, n, n_feat)
        out = torch.einsum("clnf,cln->lnf", values, weights)
        # Keep only what the requested gradients need: table gradients (mapping) need the
        # corners and weights, point gradients (pose tracking) the corner values and
        # per-axis weights, which are kept rather than gathered again.
        for_params = (idx, weights) if ctx.needs_input_grad[1] else (None, None)
        for_points = (x, axis_w, values) if ctx.needs_input_grad[0] else (None, None, None)
        ctx.save_for_backward(*for_params, *for_points)
        ctx.grid = grid
        ctx.shape = (n, n_levels, n_feat)
        return out.permute(1, 0, 2).reshape(n, n_levels * n_feat)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: torch.Tensor):  # type: ignore[override]
        idx, weights, x, axis_w, values = ctx.saved_tensors
        grid: HashGrid = ctx.grid
        n, n_levels, n_feat = ctx.shape
        grad_fln = grad_out.reshape(n, n_levels, n_feat).permute(2, 1, 0).contiguous()  # (F, L, N)
        grad_x = grad_params = None
        if ctx.needs_input_grad[1]:
            grad_params = _scatter_table_grad(weights, grad_fln, idx, grid.n_entries)
        if ctx.needs_input_grad[0]:
            grad_x = _position_grad(values, grad_fln, axis_w, grid._scale, x)
        return grad_x, grad_params, None


def _contract(pair: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """pair[0] * w[0] + pair[1] * w[1] (a reduction over a leading size-2 dimension, done by hand
    because PyTorch's CPU sum over small outer dimensions is several times slower)."""
    return torch.addcmul(pair[0] * w[0], pair[1], w[1])


def _position_grad(
    values: torch.Tensor, grad_fln: torch.Tensor, axis_w: torch.Tensor, scale: torch.Tensor, x: torch.Tensor
) -> torch.Tensor:
    """d loss / d x: derivative of the trilinear weights times scale_l, summed over levels.

    The corner dot products are contracted one axis at a time, which needs far fewer
    passes than forming each axis' weight derivative. Points clamped to the unit cube get
    zero gradient, as the clamp's derivative says.
    """
    dot = values[..., 0] * grad_fln[0]  # dL/d(corner weight), (8, L, N); strided reads beat einsum's bmm here
    for f in range(1, grad_fln.shape[0]):
        dot.addcmul_(values[..., f], grad_fln[f])
    dot = dot.view(2, 2, 2, *grad_fln.shape[1:])  # [dx, dy, dz]
    wx, wy, wz = axis_w.unbind(0)  # each (2, L, N): lower / upper weight
    over_z = _contract(dot.movedim(2, 0), wz)  # (2, 2, L, N) [dx, dy]
    gx = _contract(over_z[1] - over_z[0], wy)
    gy = _contract(over_z[:, 1] - over_z[:, 0], wx)
    gz = _contract(_contract((dot[:, :, 1] - dot[:, :, 0]).movedim(1, 0), wy), wx)
    grad_x = torch.matmul(scale.t(), torch.stack((gx, gy, gz)))  # (3, 1, N): sum over levels of scale_l * g
    inside = (x >= 0.0) & (x <= 1.0)
    return torch.where(inside, grad_x[:, 0].t(), torch.zeros((), dtype=grad_x.dtype, device=x.device)).to(x.dtype)
