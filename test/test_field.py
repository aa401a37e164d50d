"""Neural field: tcnn grid semantics, fast path == reference path, OneBlob, SceneField."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hero_slam_core.config import FieldConfig
from hero_slam_core.errors import ConfigError
from hero_slam_core.field import HashGrid, OneBlob, SceneField, per_level_scale

TUM_LIKE_BOUNDS = [[-3.5, 3.5], [-3.5, 3.5], [-1.0, 3.0]]
P1, P2 = 2654435761, 805459861


def random_table(grid: HashGrid, seed: int = 0) -> None:
    """Replace the tiny init by O(1) values so that every mismatch shows."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        grid.params.copy_(torch.rand(grid.params.shape, generator=gen) * 2 - 1)


# ----------------------------------------------------------------- grid layout
def test_per_level_scale_reaches_finest_resolution():
    b = per_level_scale(350.0, 16, 16)
    assert b == pytest.approx(1.228372, abs=1e-6)  # exp(ln(21.875) / 15)
    assert 16 * b**15 == pytest.approx(350.0)
    assert per_level_scale(100.0, 16, 1) == 1.0


def test_level_resolutions_dense_switch_and_layout():
    # b = 1.3, base 16: scale = 15, 19.8, 26.04 -> res = 16, 21, 28; T = 14 (16384 entries):
    # 16^3 = 4096 and 21^3 = 9261 are dense (9261 padded to 9264), 28^3 = 21952 is hashed.
    grid = HashGrid(n_levels=3, features_per_level=2, log2_hashmap_size=14, base_resolution=16, per_level_scale=1.3)
    assert grid.level_resolutions == [16, 21, 28]
    assert grid.level_is_dense == [True, True, False]
    assert grid.level_sizes == [4096, 9264, 16384]
    assert grid.level_offsets == [0, 4096, 13360]
    assert grid.params.shape == (2 * 29744,)
    assert grid.output_dim == 6
    assert grid.params.abs().max() <= 1e-4 and grid.params.std() > 1e-5


def test_res_cubed_equal_to_table_is_dense():
    # b = 2, base 8, T = 12: res = 8, 16, 32; 16^3 == 2^12 exactly still fits.
    grid = HashGrid(n_levels=3, features_per_level=1, log2_hashmap_size=12, base_resolution=8, per_level_scale=2.0)
    assert grid.level_resolutions == [8, 16, 32]
    assert grid.level_is_dense == [True, True, False]
    assert grid.level_sizes == [512, 4096, 4096]


def test_bad_grid_values_raise_config_error():
    with pytest.raises(ConfigError, match="n_levels"):
        HashGrid(n_levels=0)
    with pytest.raises(ConfigError, match="per_level_scale"):
        HashGrid(per_level_scale=0.9)


# -------------------------------------------------------------------- indexing
def points_at_vertices(grid: HashGrid, level: int, vertices: list[tuple[int, int, int]]) -> torch.Tensor:
    """Points whose lower corner on ``level`` is each vertex (pos = vertex + 0.75)."""
    v = torch.tensor(vertices, dtype=torch.float64)
    return ((v + 0.25) / grid.level_scales[level]).float()


def test_hash_index_equals_tcnn_formula():
    grid = HashGrid(n_levels=3, features_per_level=2, log2_hashmap_size=14, base_resolution=16, per_level_scale=1.3)
    level, size, offset = 2, 1 << 14, grid.level_offsets[2]
    vertices = [(0, 0, 0), (3, 7, 11), (26, 1, 25), (13, 26, 2)]
    idx, _ = grid.corner_indices(points_at_vertices(grid, level, vertices))
    for n, (i, j, k) in enumerate(vertices):
        for c in range(8):
            dx, dy, dz = (c >> 2) & 1, (c >> 1) & 1, c & 1
            expected = (((i + dx) * 1) ^ ((j + dy) * P1) ^ ((k + dz) * P2)) % size + offset
            assert idx[c, level, n].item() == expected


def test_dense_index_and_wrap_at_the_far_face():
    grid = HashGrid(n_levels=3, features_per_level=2, log2_hashmap_size=14, base_resolution=16, per_level_scale=1.3)
    level, res, offset = 1, 21, 4096
    vertices = [(0, 0, 0), (5, 9, 2), (19, 19, 19)]
    idx, _ = grid.corner_indices(points_at_vertices(grid, level, vertices))
    for n, (i, j, k) in enumerate(vertices):
        for c in range(8):
            dx, dy, dz = (c >> 2) & 1, (c >> 1) & 1, c & 1
            assert idx[c, level, n].item() == (i + dx) + (j + dy) * res + (k + dz) * res * res + offset
    # Level 0 has scale 15 exactly: x = 1 gives pos 15.5, so the upper corner is vertex 16 = res,
    # which tcnn folds back modulo the level's 4096 entries.
    idx, axis_w = grid.corner_indices(torch.ones(1, 3))
    assert axis_w[:, :, 0, 0].tolist() == [[0.5, 0.5]] * 3
    assert idx[0, 0, 0].item() == 15 + 15 * 16 + 15 * 256
    assert idx[7, 0, 0].item() == (16 + 16 * 16 + 16 * 256) % 4096


def test_trilinear_reproduces_a_linear_function_on_a_dense_level():
    grid = HashGrid(n_levels=1, features_per_level=2, log2_hashmap_size=14, base_resolution=16, per_level_scale=1.0)
    res = grid.level_resolutions[0]
    axis = torch.arange(res, dtype=torch.float32)
    k, j, i = torch.meshgrid(axis, axis, axis, indexing="ij")  # flat index = i + j res + k res^2
    with torch.no_grad():
        table = grid.table
        table[:, 0] = (0.3 * i - 0.2 * j + 0.1 * k + 1.0).flatten()
        table[:, 1] = (-0.05 * i + 0.07 * j + 0.02 * k).flatten()
    # Stay where all 8 corners exist (pos <= res - 1), i.e. no wrap-around.
    x = torch.rand(500, 3, generator=torch.Generator().manual_seed(1)) * (res - 1.5) / grid.level_scales[0]
    pos = x.double() * grid.level_scales[0] + 0.5
    px, py, pz = pos.unbind(1)
    expected = torch.stack([0.3 * px - 0.2 * py + 0.1 * pz + 1.0, -0.05 * px + 0.07 * py + 0.02 * pz], 1)
    with torch.no_grad():
        assert torch.allclose(grid(x).double(), expected, atol=2e-5)
        assert torch.allclose(grid.forward_reference(x).double(), expected, atol=2e-5)


@pytest.mark.parametrize("n_levels,log2_size,features", [(16, 16, 2), (6, 12, 1), (4, 13, 4)])
def test_fast_path_matches_reference(n_levels, log2_size, features):
    grid = HashGrid(n_levels, features, log2_size, 16, per_level_scale(300.0, 16, n_levels))
    assert any(grid.level_is_dense) and not all(grid.level_is_dense)
    random_table(grid)
    gen = torch.Generator().manual_seed(2)
    x = torch.rand(3000, 3, generator=gen) * 1.2 - 0.1  # includes clamped points
    x[:8] = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, 0.25, 0.75]]).repeat(3, 1)[:8]
    upstream = torch.randn(3000, grid.output_dim, generator=gen)

    def run(encode):
        xi = x.clone().requires_grad_(True)
        out = encode(xi)
        gx, gp = torch.autograd.grad((out * upstream).sum(), [xi, grid.params])
        return out.detach(), gx, gp

    out_fast, gx_fast, gp_fast = run(grid)
    out_ref, gx_ref, gp_ref = run(grid.forward_reference)
    assert (out_fast - out_ref).abs().max() < 1e-6
    assert (gp_fast - gp_ref).abs().max() < 1e-5
    assert gp_fast.abs().sum() > 0
    # Input gradients carry the level scale (up to ~300): compare relative to their size.
    assert (gx_fast - gx_ref).abs().max() <= 1e-5 * gx_ref.abs().max()
    outside = ((x < 0) | (x > 1))
    assert (gx_fast[outside] == 0).all() and (gx_fast[~outside] != 0).all()


def test_point_only_and_table_only_gradients_match_reference():
    grid = HashGrid(8, 2, 12, 8, 1.6)
    random_table(grid, seed=3)
    x = torch.rand(500, 3, generator=torch.Generator().manual_seed(4))
    # Tracking: frozen table, gradient to the points only.
    grid.params.requires_grad_(False)
    xs = [x.clone().requires_grad_(True) for _ in range(2)]
    (g_fast,) = torch.autograd.grad(grid(xs[0]).square().sum(), xs[0])
    (g_ref,) = torch.autograd.grad(grid.forward_reference(xs[1]).square().sum(), xs[1])
    assert (g_fast - g_ref).abs().max() <= 1e-5 * g_ref.abs().max()
    # Mapping with fixed points: gradient to the table only.
    grid.params.requires_grad_(True)
    (p_fast,) = torch.autograd.grad(grid(x).square().sum(), grid.params)
    (p_ref,) = torch.autograd.grad(grid.forward_reference(x).square().sum(), grid.params)
    assert (p_fast - p_ref).abs().max() < 1e-5 and p_fast.abs().sum() > 0


def test_encoding_without_any_gradient_request():
    grid = HashGrid(4, 2, 12, 8, 1.5)
    random_table(grid)
    x = torch.rand(100, 3)
    with torch.no_grad():
        assert torch.allclose(grid(x), grid.forward_reference(x), atol=1e-6)


# --------------------------------------------------------------------- OneBlob
def quartic_bin_mass(x: float, j: int, n: int) -> float:
    """Mass of the kernel 15/16 (1 - s^2)^2, s = (t - x) n, inside bin [j/n, (j+1)/n], by Simpson's rule."""
    t = np.linspace(j / n, (j + 1) / n, 2001)
    s = (t - x) * n
    density = np.where(np.abs(s) <= 1.0, 15.0 / 16.0 * (1.0 - s**2) ** 2, 0.0) * n
    h = t[1] - t[0]
    return float(h / 3 * (density[0] + density[-1] + 4 * density[1:-1:2].sum() + 2 * density[2:-1:2].sum()))


def test_oneblob_matches_integrated_quartic_kernel():
    n = 16
    enc = OneBlob(n)
    xs = [0.0, 1.0, 0.5, 3 / 16, 0.0312, 0.7777, 0.999, 0.4]
    points = torch.tensor([[a, b, c] for a, b, c in zip(xs, xs[::-1], xs[3:] + xs[:3])])
    out = enc(points)
    assert out.shape == (len(xs), 3 * n)
    for p in range(len(xs)):
        for axis in range(3):
            for j in range(n):
                expected = quartic_bin_mass(points[p, axis].item(), j, n)
                assert out[p, axis * n + j].item() == pytest.approx(expected, abs=2e-6)
    x = torch.rand(20, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(enc, (x,))
    # A point at least one bin from both ends puts all of its mass in bins: rows sum to 1.
    inner = enc(torch.rand(50, 3) * (1 - 2 / n) + 1 / n).view(50, 3, n).sum(-1)
    assert torch.allclose(inner, torch.ones_like(inner), atol=1e-5)


# ------------------------------------------------------------------ SceneField
def expected_field_parameters(cfg: FieldConfig, extent: float) -> int:
    b = math.exp(math.log(extent / cfg.finest_voxel / cfg.base_resolution) / (cfg.n_levels - 1))
    entries = 0
    for level in range(cfg.n_levels):
        res = math.ceil(b**level * cfg.base_resolution - 1) + 1
        entries += min(math.ceil(res**3 / 8) * 8, 2**cfg.log2_hashmap_size)
    blob = 3 * cfg.oneblob_bins
    geometry = (cfg.n_levels * cfg.features_per_level + blob) * cfg.hidden_dim + cfg.hidden_dim * (1 + cfg.geo_feat_dim)
    colour = (blob + cfg.geo_feat_dim) * cfg.hidden_dim + cfg.hidden_dim * 3
    return entries * cfg.features_per_level + geometry + colour


def test_scene_field_shapes_and_parameter_count():
    cfg = FieldConfig()
    field = SceneField(cfg, TUM_LIKE_BOUNDS)
    n_params = sum(p.numel() for p in field.parameters())
    assert n_params == expected_field_parameters(cfg, 7.0)
    assert 1.6e6 < n_params < 1.7e6
    assert field.grid.level_resolutions[-1] == 350 and field.grid.n_dense == 5
    grid_ids = {id(p) for p in field.grid_parameters()}
    decoder = list(field.decoder_parameters())
    assert grid_ids == {id(field.grid.params)} and len(decoder) == 4
    assert sum(p.numel() for p in decoder) + field.grid.params.numel() == n_params
    assert all(m.bias is None for m in field.modules() if isinstance(m, torch.nn.Linear))
    points = torch.rand(37, 3) * 6 - 3
    sdf, rgb = field(points)
    assert sdf.shape == (37,) and rgb.shape == (37, 3)
    assert ((rgb > 0) & (rgb < 1)).all()
    assert torch.equal(field.sdf(points), sdf)
    assert torch.allclose(field.sdf(points, chunk=10), sdf, atol=1e-6)
    assert field.bounds.tolist() == TUM_LIKE_BOUNDS


def test_normalisation_and_clamping():
    field = SceneField(FieldConfig(finest_voxel=0.1), [[0.0, 2.0], [-1.0, 1.0], [1.0, 5.0]])
    random_table(field.grid)
    corners = torch.tensor([[0.0, -1.0, 1.0], [2.0, 1.0, 5.0], [1.0, 0.0, 4.0]])
    assert torch.allclose(field.normalise(corners), torch.tensor([[0.0, 0, 0], [1, 1, 1], [0.5, 0.5, 0.75]]))
    outside = torch.tensor([[-3.0, 0.0, 4.0], [1.0, 9.0, 4.0]])
    clamped = torch.tensor([[0.0, 0.0, 4.0], [1.0, 1.0, 4.0]])
    assert torch.equal(field.sdf(outside), field.sdf(clamped))
    assert torch.equal(field(outside)[1], field(clamped)[1])


def test_bad_bounds_raise_config_error():
    with pytest.raises(ConfigError, match="bounds"):
        SceneField(FieldConfig(), [[0.0, 1.0], [2.0, 1.0], [0.0, 1.0]])
    with pytest.raises(ConfigError, match="bounds"):
        SceneField(FieldConfig(), [[0.0, 1.0], [0.0, 1.0]])
    with pytest.raises(ConfigError, match="bounds"):
        SceneField(FieldConfig(), [[0.0, 1.0], [0.0], [0.0, 1.0]])
    assert SceneField(FieldConfig(), torch.tensor(TUM_LIKE_BOUNDS)).bounds.tolist() == TUM_LIKE_BOUNDS


def test_gradients_reach_grid_decoders_and_points():
    field = SceneField(FieldConfig(finest_voxel=0.05), [[-1.0, 1.0]] * 3)
    points = (torch.rand(256, 3) * 2.4 - 1.2).requires_grad_(True)
    sdf, rgb = field(points)
    (sdf.square().sum() + rgb.sum()).backward()
    assert field.grid.params.grad.abs().sum() > 0
    for p in field.decoder_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0
    inside = ((points.detach() > -1) & (points.detach() < 1)).all(1)
    assert (points.grad[inside].abs().sum(1) > 0).all()  # tracking optimises poses through this
    assert (points.grad[~((points.detach() >= -1) & (points.detach() <= 1))] == 0).all()


def test_smoothness_loss_on_a_lattice_that_fills_the_box():
    # Extent 0.35 = (8 - 1) * 0.05: the lattice must start at the lower corner, so it is known.
    lo = torch.tensor([0.1, -0.2, 0.3])
    field = SceneField(FieldConfig(finest_voxel=0.01), torch.stack([lo, lo + 0.35], 1))
    random_table(field.grid)
    loss = field.smoothness_loss(8, 0.05)
    steps = np.arange(8) * 0.05
    grid_pts = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), -1).reshape(-1, 3) + lo.numpy()
    with torch.no_grad():
        feats = field.grid(field.normalise(torch.tensor(grid_pts, dtype=torch.float32))).numpy().reshape(8, 8, 8, -1)
    expected = sum((np.diff(feats, axis=a) ** 2).sum() for a in range(3)) / 8**3
    assert loss.item() == pytest.approx(expected, rel=1e-4)
    loss.backward()
    assert field.grid.params.grad.abs().sum() > 0
    with torch.no_grad():
        field.grid.params.zero_()
    assert field.smoothness_loss(8, 0.05).item() == 0.0


def test_smoothness_loss_scales_quadratically_with_the_features():
    field = SceneField(FieldConfig(finest_voxel=0.05), [[-1.0, 1.0]] * 3)
    random_table(field.grid)
    torch.manual_seed(5)
    base = field.smoothness_loss(16, 0.04).item()
    with torch.no_grad():
        field.grid.params.mul_(3.0)
    torch.manual_seed(5)
    assert field.smoothness_loss(16, 0.04).item() == pytest.approx(9 * base, rel=1e-4)
    assert base > 0


def test_field_fits_a_sphere_sdf():
    torch.manual_seed(0)
    cfg = FieldConfig(n_levels=8, base_resolution=8, log2_hashmap_size=12, finest_voxel=0.05)
    field = SceneField(cfg, [[-1.0, 1.0]] * 3)
    optimiser = torch.optim.Adam(
        [{"params": list(field.grid_parameters())}, {"params": list(field.decoder_parameters())}], lr=1e-2
    )

    def sphere(p: torch.Tensor) -> torch.Tensor:
        return p.norm(dim=1) - 0.5

    for _ in range(200):
        p = torch.rand(1024, 3) * 2 - 1
        loss = (field.sdf(p) - sphere(p)).square().mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    test = torch.rand(4000, 3) * 1.6 - 0.8  # unseen points
    with torch.no_grad():
        err = (field.sdf(test) - sphere(test)).abs()
        directions = torch.nn.functional.normalize(torch.randn(500, 3), dim=1)
        inside, outside = field.sdf(0.4 * directions), field.sdf(0.6 * directions)
    assert err.mean() < 0.01 and err.max() < 0.08, (err.mean(), err.max())
    assert (inside < 0).all() and (outside > 0).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_runs_on_cuda_and_matches_cpu():
    field = SceneField(FieldConfig(), TUM_LIKE_BOUNDS)
    random_table(field.grid)
    points = (torch.rand(5000, 3) * 8 - 4).requires_grad_(True)
    sdf, rgb = field(points)
    (sdf.sum() + rgb.sum()).backward()
    cuda_field = SceneField(FieldConfig(), TUM_LIKE_BOUNDS)
    cuda_field.load_state_dict(field.state_dict())
    cuda_field = cuda_field.cuda()
    cuda_points = points.detach().cuda().requires_grad_(True)
    sdf_c, rgb_c = cuda_field(cuda_points)
    (sdf_c.sum() + rgb_c.sum()).backward()
    assert sdf_c.device.type == "cuda"
    assert torch.allclose(sdf_c.cpu(), sdf, atol=1e-4) and torch.allclose(rgb_c.cpu(), rgb, atol=1e-4)
    assert torch.allclose(cuda_field.grid.params.grad.cpu(), field.grid.params.grad, atol=1e-5)
    assert torch.allclose(cuda_points.grad.cpu(), points.grad, rtol=1e-3, atol=1e-3)
    assert cuda_field.smoothness_loss(16, 0.04).device.type == "cuda"
