"""Reconstruction quality: accuracy, completion, completion ratio and depth L1.

The protocol follows the neural-SLAM papers (NICE-SLAM, Co-SLAM): sample the same number of
points on both surfaces, optionally drop points no camera ever saw (a method must not be
punished for not reconstructing what it never observed), then use nearest-neighbour
distances between the two samples.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..errors import UserError
from ..geometry import PinholeCamera


def sample_surface(mesh: trimesh.Trimesh, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points uniformly distributed over the mesh's area (reproducible by ``seed``)."""
    if len(mesh.faces) == 0 or not mesh.area > 0:
        raise UserError("cannot sample a mesh without triangles of positive area")
    points, _ = trimesh.sample.sample_surface(mesh, int(n), seed=seed)
    return np.asarray(points, dtype=np.float64)


def visible_mask(
    points: np.ndarray,
    poses: np.ndarray,
    camera: PinholeCamera,
    depths: Sequence[np.ndarray] | None = None,
    tolerance: float = 0.05,
    max_depth: float | None = None,
    chunk: int = 65536,
) -> np.ndarray:
    """Which points (N, 3) at least one camera saw.

    A point counts as seen by a frame (``poses`` camera-to-world, OpenCV axes) when it
    projects inside the image with positive depth, no farther than ``max_depth``, and, when
    that frame's ``depths`` map is given, the measured depth at its pixel is valid and the
    point is at most ``tolerance`` metres behind it. The camera is treated as undistorted.
    Each frame only tests the points not yet seen, in cache-sized chunks, so memory stays
    bounded and the work shrinks as coverage grows.
    """
    points = np.asarray(points, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    if depths is not None and len(depths) != len(poses):
        raise ValueError(f"{len(depths)} depth maps for {len(poses)} poses")
    seen = np.zeros(len(points), dtype=bool)
    for index, pose in enumerate(poses):
        depth = None
        if depths is not None:
            depth = np.asarray(depths[index])
            if depth.shape != (camera.height, camera.width):
                raise UserError(
                    f"depth map {index} is {depth.shape[1]}x{depth.shape[0]}, camera is "
                    f"{camera.width}x{camera.height}"
                )
        rotation = pose[:3, :3]
        offset = pose[:3, 3] @ rotation  # world -> camera is p @ R - t @ R
        todo = np.flatnonzero(~seen)
        for start in range(0, len(todo), chunk):
            ids = todo[start:start + chunk]
            local = points[ids] @ rotation - offset
            z = local[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                col = np.floor(camera.fx * local[:, 0] / z + camera.cx + 0.5)
                row = np.floor(camera.fy * local[:, 1] / z + camera.cy + 0.5)
            ok = (z > 1e-6) & (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height)
            if max_depth is not None:
                ok &= z <= max_depth
            ids, z = ids[ok], z[ok]
            if depth is not None:
                measured = depth[row[ok].astype(np.int64), col[ok].astype(np.int64)]
                ids = ids[(measured > 0) & (z <= measured + tolerance)]
            seen[ids] = True
    return seen


@dataclass
class MeshMetrics:
    """Distances in metres; ``completion_ratio`` is the share of truth points within threshold."""

    accuracy: float
    completion: float
    completion_ratio: float
    threshold: float
    n_reconstruction: int
    n_truth: int


def _culled(points: np.ndarray, visibility: Callable[[np.ndarray], np.ndarray] | None, name: str) -> np.ndarray:
    if visibility is not None:
        points = points[np.asarray(visibility(points), dtype=bool)]
    if len(points) == 0:
        raise UserError(f"no {name} surface points are left after visibility culling")
    return points


def mesh_metrics(
    reconstruction: trimesh.Trimesh,
    truth: trimesh.Trimesh,
    n_points: int = 200_000,
    threshold: float = 0.05,
    seed: int = 0,
    visibility: Callable[[np.ndarray], np.ndarray] | None = None,
) -> MeshMetrics:
    """Accuracy (recon -> truth), completion (truth -> recon) and completion ratio.

    ``visibility`` maps (N, 3) points to a bool mask (for example a partial application of
    :func:`visible_mask`); both samples are culled by it before distances are taken. Both
    meshes are sampled with the same ``seed``, so identical meshes score exactly 0 / 0 / 1.
    """
    recon_points = _culled(sample_surface(reconstruction, n_points, seed), visibility, "reconstruction")
    truth_points = _culled(sample_surface(truth, n_points, seed), visibility, "ground-truth")
    to_truth, _ = cKDTree(truth_points).query(recon_points, workers=-1)
    to_recon, _ = cKDTree(recon_points).query(truth_points, workers=-1)
    return MeshMetrics(
        accuracy=float(np.mean(to_truth)),
        completion=float(np.mean(to_recon)),
        completion_ratio=float(np.mean(to_recon < threshold)),
        threshold=threshold,
        n_reconstruction=len(recon_points),
        n_truth=len(truth_points),
    )


def depth_l1(rendered: np.ndarray, measured: np.ndarray) -> float:
    """Mean |rendered - measured| in metres over pixels with a valid measurement (> 0)."""
    rendered = np.asarray(rendered, dtype=np.float64)
    measured = np.asarray(measured, dtype=np.float64)
    if rendered.shape != measured.shape:
        raise ValueError(f"rendered depth {rendered.shape} and measured depth {measured.shape} differ")
    valid = np.isfinite(measured) & (measured > 0)
    if not valid.any():
        raise UserError("depth L1: the measured depth map has no valid pixels")
    return float(np.mean(np.abs(rendered[valid] - measured[valid])))
