"""Turning the field into user outputs: a coloured mesh and a coloured point cloud."""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from skimage.measure import marching_cubes

from ..evaluation.mesh_metrics import visible_mask
from ..geometry import PinholeCamera
from ..keyframes import KeyframeDatabase
from ..rendering import rays_from_directions

log = logging.getLogger(__name__)

_CHUNK = 65536


@torch.no_grad()
def _query(fn, points: np.ndarray, device: torch.device) -> list[np.ndarray]:
    outputs = []
    for start in range(0, len(points), _CHUNK):
        chunk = torch.from_numpy(points[start : start + _CHUNK]).float().to(device)
        outputs.append(fn(chunk))
    return outputs


@dataclass
class MeshSource:
    """A copy of the field and of the keyframes' culling views, taken under the map's lock, so
    that marching cubes (seconds on a CPU) runs without holding it: tracking and bundle
    adjustment in other threads wait only for the copy."""

    field: torch.nn.Module
    bounds: np.ndarray
    cull_poses: np.ndarray | None  # (K, 4, 4) keyframe camera-to-world; None: no culling
    cull_camera: PinholeCamera | None
    cull_depths: list[np.ndarray]

    @classmethod
    def capture(cls, field: torch.nn.Module, bounds: np.ndarray, keyframes: KeyframeDatabase | None) -> MeshSource:
        """Call under the lock that guards ``field`` and ``keyframes``."""
        field_copy = copy.deepcopy(field)
        if keyframes is None or not len(keyframes):
            return cls(field_copy, np.array(bounds, dtype=np.float64), None, None, [])
        return cls(
            field_copy, np.array(bounds, dtype=np.float64), keyframes.poses.cpu().numpy().astype(np.float64),
            keyframes.cull_camera(), [d.cpu().numpy() for d in keyframes.cull_depths],
        )


def extract_mesh(source: MeshSource, voxel: float, device: torch.device, cull_tolerance: float = 0.1) -> trimesh.Trimesh:
    """Marching cubes of the SDF over the bounds, coloured by the colour decoder.

    Faces with a vertex that no keyframe observed (outside every frustum, or far behind the
    observed surface) are removed: the field is unconstrained there and its zero level set is
    noise, not geometry.
    """
    field, bounds = source.field, source.bounds
    axes = [np.arange(lo, hi + 0.5 * voxel, voxel) for lo, hi in bounds]
    shape = tuple(len(a) for a in axes)
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3).astype(np.float32)
    sdf = np.concatenate([s.cpu().numpy() for s in _query(field.sdf, grid, device)]).reshape(shape)
    if not (sdf.min() < 0 < sdf.max()):
        log.warning("the field has no surface inside the bounds yet; the mesh is empty")
        return trimesh.Trimesh()
    verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(voxel,) * 3)
    verts = verts + bounds[:, 0]
    if source.cull_poses is not None:
        seen = visible_mask(verts, source.cull_poses, source.cull_camera, source.cull_depths, tolerance=cull_tolerance)
        faces = faces[seen[faces].all(axis=1)]
    if len(faces) == 0:
        log.warning("no observed surface in the field yet; the mesh is empty")
        return trimesh.Trimesh()
    mesh = trimesh.Trimesh(verts, faces, process=False)
    mesh.remove_unreferenced_vertices()
    rgb = np.concatenate([c.cpu().numpy() for c in _query(lambda p: field(p)[1], mesh.vertices.astype(np.float32), device)])
    mesh.visual.vertex_colors = np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)
    return mesh


@torch.no_grad()
def keyframe_cloud(keyframes: KeyframeDatabase, max_points: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """World points and measured colours of every stored keyframe pixel, at the refined poses."""
    if len(keyframes) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    rays = keyframes.all_rays()
    valid = rays.depth > 0
    origins, dirs = rays_from_directions(rays.dirs_cam[valid], keyframes.poses[rays.keyframe[valid]])
    points = (origins + dirs * rays.depth[valid, None]).cpu().numpy()
    colors = rays.rgb[valid].cpu().numpy()
    if len(points) > max_points:
        pick = np.random.default_rng(seed).choice(len(points), max_points, replace=False)
        points, colors = points[pick], colors[pick]
    return points, colors
