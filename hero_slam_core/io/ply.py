"""PLY output of meshes and point clouds (binary, with per-vertex colours), and mesh input.

Binary PLY is what MeshLab, CloudCompare and the mesh-evaluation scripts all read; trimesh
does the encoding, :func:`atomic_write` guarantees that a half-written mesh never appears.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh

from ..errors import UserError
from .atomic import atomic_write


def _colors_u8(colors: np.ndarray | None, count: int) -> np.ndarray | None:
    """Float colours in [0, 1] or uint8 (count, 3) -> uint8; None stays None."""
    if colors is None:
        return None
    colors = np.asarray(colors)
    if colors.shape != (count, 3):
        raise ValueError(f"need ({count}, 3) colours, got {colors.shape}")
    if colors.dtype == np.uint8:
        return colors
    return np.round(np.clip(colors.astype(np.float64), 0.0, 1.0) * 255).astype(np.uint8)


def _points(array: np.ndarray, name: str) -> np.ndarray:
    array = np.asarray(array, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got {array.shape}")
    return array


def _export(geometry: trimesh.Trimesh | trimesh.PointCloud, path: str | os.PathLike) -> None:
    with atomic_write(path) as tmp:
        geometry.export(tmp, file_type="ply", encoding="binary")


def write_mesh_ply(
    path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None
) -> None:
    """Write a triangle mesh with optional per-vertex colours as binary PLY."""
    vertices = _points(vertices, "vertices")
    faces = np.asarray(faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"face indices must lie in [0, {len(vertices)})")
    mesh = trimesh.Trimesh(
        vertices, faces, vertex_colors=_colors_u8(colors, len(vertices)), process=False
    )
    _export(mesh, path)


def write_cloud_ply(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Write a coloured point cloud as binary PLY."""
    points = _points(points, "points")
    _export(trimesh.PointCloud(points, colors=_colors_u8(colors, len(points))), path)


def read_mesh(path: str | os.PathLike) -> trimesh.Trimesh:
    """Load a triangle mesh (PLY, OBJ, ...) without merging or reordering its vertices."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"mesh file not found: {path}")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise UserError(f"cannot read mesh {path}: {exc}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise UserError(f"{path} holds no triangle mesh")
    return mesh
