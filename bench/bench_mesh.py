"""Mesh extraction benchmark: the band around measured depth against the dense grid, same map.

    python bench/bench_mesh.py DATASET_KIND SEQUENCE_DIR [--keyframes 20] [--step 10] [--device cpu]
                               [--reference MESH]

Builds a map the way the mapper node does (``MapBuilder``, a keyframe every ``--step`` frames
at its ground-truth pose, the dataset's configuration with the CPU profile), then extracts its
mesh twice at ``output.mesh_voxel``: as the engine does (the field queried only in the cubes
within the truncation distance of the keyframes' depth points, then culled) and densely (every
cube of the scene bounds queried, then culled by the same visibility test). Reports both
times, the share of the grid the band queries, and how the two meshes differ (they should
only differ by zero crossings far from every depth measurement: their distance to the nearest
measured point is printed). ``--reference``, a ground-truth mesh in the sequence's world frame
(Replica's), scores both against it where the keyframes saw (accuracy, completion, share within
5 cm).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from hero_slam_core.config import config_path, load_config
from hero_slam_core.datasets import open_dataset
from hero_slam_core.evaluation import mesh_metrics, visible_mask
from hero_slam_core.io import read_mesh
from hero_slam_core.mapping.export import (
    MeshSource,
    band_reach,
    extract_mesh,
    grid_shape,
    observed_points,
    surface_band,
)
from hero_slam_core.mapping.map_builder import MapBuilder, map_mesh


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("kind", choices=("tum", "replica", "scannet", "synthetic"))
    parser.add_argument("sequence", type=Path)
    parser.add_argument("--keyframes", type=int, default=20)
    parser.add_argument("--step", type=int, default=10, help="frames between keyframes")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--reference", type=Path, help="ground-truth mesh to score both meshes against")
    args = parser.parse_args()

    sequence = open_dataset(args.kind, args.sequence)
    cfg = load_config([config_path(args.kind), config_path("cpu")], {"device": args.device})
    builder = MapBuilder(cfg, sequence.camera)
    for index in range(0, min(len(sequence), args.keyframes * args.step), args.step):
        frame = sequence[index]
        builder.add_keyframe(frame, frame.gt_pose)
    with builder.lock:
        source = MeshSource.capture(builder.field, builder.bounds, builder.keyframes)
    voxel, tolerance = cfg.output.mesh_voxel, max(0.05, 2 * cfg.render.truncation)

    start = time.perf_counter()
    band = map_mesh(cfg, source, builder.device)
    band_s = time.perf_counter() - start
    start = time.perf_counter()
    dense = extract_mesh(replace(source, cull_poses=None), voxel, builder.device)  # every cube, no culling
    seen_by = partial(visible_mask, poses=source.cull_poses, camera=source.cull_camera, depths=source.cull_depths,
                      tolerance=tolerance)
    seen = seen_by(dense.vertices)
    kept = dense.vertices[np.unique(dense.faces[seen[dense.faces].all(axis=1)])]
    dense_s = time.perf_counter() - start

    shape = grid_shape(source.bounds, voxel)
    measured = observed_points(source, voxel)
    share = surface_band(measured, source.bounds[:, 0], shape, voxel, band_reach(voxel, cfg.render.truncation)).mean()
    left_out = kept[cKDTree(band.vertices).query(kept)[0] > 1e-6]
    missing = len(left_out)
    far = cKDTree(np.concatenate(measured)).query(left_out)[0] if missing else np.zeros(1)
    extra = int((cKDTree(kept).query(band.vertices)[0] > 1e-6).sum())
    extent = " x ".join(f"{hi - lo:.1f}" for lo, hi in source.bounds)
    print(f"{args.sequence.name}: {len(builder)} keyframes of {sequence.camera.width}x{sequence.camera.height}, "
          f"bounds {extent} m, voxel {voxel} m ({np.prod(shape) / 1e6:.1f} M grid points), {cfg.device}")
    print(f"  band:  {band_s:6.1f} s  ({share:.1%} of the cubes queried), {len(band.vertices)} vertices")
    print(f"  dense: {dense_s:6.1f} s  (every cube, then culled),   {len(kept)} vertices")
    if args.reference:
        truth = read_mesh(args.reference)
        dense_kept = dense.submesh([np.nonzero(seen[dense.faces].all(axis=1))[0]], append=True)
        for name, mesh in (("band", band), ("dense", dense_kept)):
            m = mesh_metrics(mesh, truth, visibility=seen_by)
            print(f"  {name} against {args.reference.name}: accuracy {100 * m.accuracy:.2f} cm, completion "
                  f"{100 * m.completion:.2f} cm, {m.completion_ratio:.1%} within 5 cm")
    print(f"  speed-up {dense_s / band_s:.1f}x; dense vertices the band leaves out: {missing} ({missing / len(kept):.2%}; "
          f"from the nearest measured point: median {100 * np.median(far):.1f} cm, nearest {100 * far.min():.1f} cm); "
          f"band vertices not in the dense mesh: {extra}")


if __name__ == "__main__":
    main()
