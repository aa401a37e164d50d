"""Turning the field into user outputs: a coloured mesh and a coloured point cloud."""

from __future__ import annotations

import copy
import logging
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
import trimesh
from scipy.ndimage import maximum_filter1d
from skimage.measure import marching_cubes

from ..evaluation.mesh_metrics import visible_mask
from ..geometry import PinholeCamera
from ..keyframes import KeyframeDatabase, RaySample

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
    """A copy of the field, the keyframes' culling views and their depth points, taken under the
    map's lock, so that marching cubes (seconds on a CPU) runs without holding it: tracking and
    bundle adjustment in other threads wait only for the copy."""

    field: torch.nn.Module
    bounds: np.ndarray
    cull_poses: np.ndarray | None  # (K, 4, 4) keyframe camera-to-world; None: no culling
    cull_camera: PinholeCamera | None
    cull_depths: list[np.ndarray]
    depth_points: np.ndarray  # (N, 3) world points of the stored keyframe pixels: where depth supervised the field

    @classmethod
    def capture(cls, field: torch.nn.Module, bounds: np.ndarray, keyframes: KeyframeDatabase | None) -> MeshSource:
        """Call under the lock that guards ``field`` and ``keyframes``."""
        field_copy = copy.deepcopy(field)
        if keyframes is None or not len(keyframes):
            return cls(field_copy, np.array(bounds, dtype=np.float64), None, None, [], np.zeros((0, 3), np.float32))
        return cls(
            field_copy, np.array(bounds, dtype=np.float64), keyframes.poses.cpu().numpy().astype(np.float64),
            keyframes.cull_camera(), [d.cpu().numpy() for d in keyframes.cull_depths],
            _stored_depth_points(keyframes, keyframes.all_rays()),
        )


@torch.no_grad()
def _stored_depth_points(keyframes: KeyframeDatabase, rays: RaySample) -> np.ndarray:
    """World points (N, 3, float32) of every stored keyframe pixel with depth (``rays``: its
    ``all_rays()``), keyframe by keyframe (no per-ray pose copies)."""
    per_keyframe = keyframes.pixels_per_keyframe
    chunks = []
    for slot, pose in enumerate(keyframes.poses):
        part = slice(slot * per_keyframe, (slot + 1) * per_keyframe)
        depth = rays.depth[part]
        valid = depth > 0
        chunks.append((rays.dirs_cam[part][valid] * depth[valid, None]) @ pose[:3, :3].T + pose[:3, 3])
    return torch.cat(chunks).cpu().numpy().astype(np.float32)


def observed_points(source: MeshSource, spacing: float) -> list[np.ndarray]:
    """World points (chunks of (N, 3)) where the keyframes measured depth: the stored pixels (which
    supervised the field) and the culling depth maps, each culling pixel's whole footprint sampled
    at most ``spacing`` metres apart (culling judges a vertex by the pixel it projects to)."""
    camera, chunks = source.cull_camera, [source.depth_points]
    for pose, depth in zip(source.cull_poses, source.cull_depths):
        valid = depth > 0
        if not valid.any():
            continue
        v, u = np.nonzero(valid)
        z = depth[valid]
        per_side = max(1, math.ceil(z.max() / min(camera.fx, camera.fy) / spacing))
        offsets = (np.arange(per_side) + 0.5) / per_side - 0.5
        du, dv = (a.reshape(-1) for a in np.meshgrid(offsets, offsets))
        uu, vv = (u[:, None] + du).reshape(-1), (v[:, None] + dv).reshape(-1)
        zz = np.repeat(z, len(du))
        local = np.stack([(uu - camera.cx) / camera.fx * zz, (vv - camera.cy) / camera.fy * zz, zz], axis=-1)
        chunks.append(local @ pose[:3, :3].T + pose[:3, 3])
    return chunks


def grid_shape(bounds: np.ndarray, voxel: float) -> tuple[int, ...]:
    """Grid points per axis of the marching-cubes grid over ``bounds`` (3, 2), both ends included."""
    return tuple(len(np.arange(lo, hi + 0.5 * voxel, voxel)) for lo, hi in bounds)


def band_reach(voxel: float, distance: float) -> int:
    """Cubes on each side of a measured point that the surface band takes: ``distance``, at least one."""
    return max(1, math.ceil(distance / voxel - 1e-9))


def surface_band(points: Sequence[np.ndarray], lower: np.ndarray, shape: tuple[int, ...], voxel: float,
                 reach: int) -> np.ndarray:
    """The grid cubes (a boolean array of ``shape``, indexed by a cube's lowest corner) within
    ``reach`` cubes on each axis of a cube that holds one of the ``points`` (chunks of (N, 3))."""
    marked = np.zeros(shape, dtype=np.uint8)
    for chunk in points:
        for start in range(0, len(chunk), _CHUNK):  # bounded temporaries: a long run stores millions
            index = np.floor((chunk[start : start + _CHUNK] - lower) / voxel).astype(np.int64)
            index = index[((index >= 0) & (index < shape)).all(axis=1)]
            marked[tuple(index.T)] = 1
    for axis in range(3):  # a box of 2 reach + 1 cubes a side around each marked cube, one axis at a time
        marked = maximum_filter1d(marked, 2 * reach + 1, axis=axis, mode="constant")
    return marked.view(bool)


def extract_mesh(source: MeshSource, voxel: float, device: torch.device, cull_tolerance: float = 0.1,
                 band_distance: float = 0.05) -> trimesh.Trimesh:
    """Marching cubes of the SDF over the bounds, coloured by the colour decoder.

    Faces with a vertex that no keyframe observed (outside every frustum, or more than
    ``cull_tolerance`` behind the observed surface) are removed: the field is unconstrained
    there and its zero level set is noise, not geometry. For the same reason the field is only
    queried in the cubes within ``band_distance`` (on each axis, at least one cube) of a point
    where a keyframe measured depth (:func:`surface_band`; the SDF's truncation distance, the
    reach of the losses that fit the surface to the depth): a zero crossing farther from every
    measurement is a floater or an extrapolation (against Replica's mesh, leaving those out
    made the accuracy 1.58 cm instead of 1.71, the completion the same). A 5.4 x 4.9 x 3.4 m
    room at 2 cm took 21 s dense on a CPU, 2.3 s in 10-cm blocks around the depth, 1.3 s in
    the truncation band.
    """
    field, bounds = source.field, source.bounds
    lower = bounds[:, 0]
    shape = grid_shape(bounds, voxel)
    cubes = None
    if source.cull_poses is not None:
        cubes = surface_band(observed_points(source, voxel), lower, shape, voxel, band_reach(voxel, band_distance))
        corners = cubes.copy()  # a grid point is a corner of the cubes below it on each axis
        corners[1:] |= corners[:-1]
        corners[:, 1:] |= corners[:, :-1]
        corners[:, :, 1:] |= corners[:, :, :-1]
        where = np.nonzero(corners)
    else:
        where = tuple(a.reshape(-1) for a in np.indices(shape))
    grid = (np.stack(where, axis=-1) * voxel + lower).astype(np.float32)
    if not len(grid):
        log.warning("no keyframe measured depth inside the bounds yet; the mesh is empty")
        return trimesh.Trimesh()
    values = np.concatenate([s.cpu().numpy() for s in _query(field.sdf, grid, device)])
    if not values.min() < 0 < values.max():
        log.warning("the field has no surface inside the bounds yet; the mesh is empty")
        return trimesh.Trimesh()
    sdf = np.ones(shape, dtype=np.float32)  # positive (free) where not queried: no cube there is meshed
    sdf[where] = values
    mask = None
    if cubes is not None:  # scikit-image meshes the cube that ends at a True element
        mask = np.zeros(shape, dtype=bool)
        mask[1:, 1:, 1:] = cubes[:-1, :-1, :-1]
    verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(voxel,) * 3, mask=mask)
    verts = verts + lower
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
    points = _stored_depth_points(keyframes, rays)  # in the order of the stored rays with depth
    colors = rays.rgb[rays.depth > 0].cpu().numpy()
    if len(points) > max_points:
        pick = np.random.default_rng(seed).choice(len(points), max_points, replace=False)
        points, colors = points[pick], colors[pick]
    return points, colors
