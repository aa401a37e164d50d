"""Time one optimisation step (forward + backward + Adam) of the hash grid and the scene field.

Sizes: 1024 rays x 43 samples (a Co-SLAM tracking/mapping batch on CPU settings) and
256 x 24 (a small tracking batch). The grid is timed on both its fused path and the plain
reference path, so the speed-up is measured on the same machine and inputs.

    python bench/bench_field.py [--device cpu|cuda] [--repeats 10]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hero_slam_core.config import FieldConfig  # noqa: E402
from hero_slam_core.field import HashGrid, SceneField, per_level_scale  # noqa: E402

TUM_LIKE_BOUNDS = [[-3.5, 3.5], [-3.5, 3.5], [-1.0, 3.0]]
BATCHES = {"1024x43": 1024 * 43, "256x24": 256 * 24}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def median_ms(step: Callable[[], None], device: torch.device, repeats: int, warmup: int = 2) -> float:
    """Median wall time of ``step`` in milliseconds after ``warmup`` untimed calls."""
    for _ in range(warmup):
        step()
    _sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        _sync(device)
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def grid_step(grid: HashGrid, encode: Callable[[torch.Tensor], torch.Tensor], n: int, device: torch.device):
    optimiser = torch.optim.Adam(grid.parameters(), lr=1e-2)

    def step() -> None:
        x = torch.rand(n, 3, device=device)
        loss = encode(x).square().mean()
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()

    return step


def field_step(field: SceneField, n: int, device: torch.device):
    optimiser = torch.optim.Adam(
        [{"params": list(field.grid_parameters())}, {"params": list(field.decoder_parameters())}], lr=1e-2
    )
    lo, hi = field.bounds[:, 0], field.bounds[:, 1]

    def step() -> None:
        points = lo + torch.rand(n, 3, device=device) * (hi - lo)
        sdf, rgb = field(points)
        loss = sdf.square().mean() + rgb.square().mean()
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=10, help="timed steps per measurement (median reported)")
    args = parser.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)

    cfg = FieldConfig()
    field = SceneField(cfg, TUM_LIKE_BOUNDS).to(device)
    extent = max(b[1] - b[0] for b in TUM_LIKE_BOUNDS)
    grid = HashGrid(
        cfg.n_levels, cfg.features_per_level, cfg.log2_hashmap_size, cfg.base_resolution,
        per_level_scale(extent / cfg.finest_voxel, cfg.base_resolution, cfg.n_levels),
    ).to(device)
    print(f"device {device}, torch {torch.__version__}, threads {torch.get_num_threads()}, repeats {args.repeats}")
    print(f"grid: {cfg.n_levels} levels x {cfg.features_per_level}, T={cfg.log2_hashmap_size}, "
          f"{grid.params.numel()} params; field: {sum(p.numel() for p in field.parameters())} params")
    print(f"{'batch':>9} {'points':>7} {'grid ref ms':>12} {'grid fast ms':>13} {'speed-up':>9} {'field ms':>9}")
    for name, n in BATCHES.items():
        ref = median_ms(grid_step(grid, grid.forward_reference, n, device), device, args.repeats)
        fast = median_ms(grid_step(grid, grid, n, device), device, args.repeats)
        full = median_ms(field_step(field, n, device), device, args.repeats)
        print(f"{name:>9} {n:>7} {ref:>12.1f} {fast:>13.1f} {ref / fast:>8.1f}x {full:>9.1f}")


if __name__ == "__main__":
    main()
