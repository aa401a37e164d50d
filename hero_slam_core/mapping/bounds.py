"""Scene bounds for the field's normalisation, from the configuration or the first depth maps."""

from __future__ import annotations

import numpy as np

from ..datasets.base import Frame
from ..errors import ConfigError


def configured_bounds(bounds: list[list[float]]) -> np.ndarray | None:
    """Validate ``scene.bounds`` ([[xmin, xmax], [ymin, ymax], [zmin, zmax]]) or None when empty."""
    if not bounds:
        return None
    array = np.asarray(bounds, dtype=np.float64)
    if array.shape != (3, 2) or not np.all(array[:, 1] > array[:, 0]):
        raise ConfigError(f"scene.bounds must be [[xmin, xmax], [ymin, ymax], [zmin, zmax]] with min < max, got {bounds}")
    return array


def bounds_from_frames(frames: list[Frame], poses: list[np.ndarray], margin: float, max_depth: float) -> np.ndarray:
    """Axis-aligned box around the back-projected depth (and camera centres), plus ``margin``.

    A robust percentile box ignores stray far points; the margin leaves room for what the
    camera will see next, and points outside the box are clamped by the field anyway.
    """
    clouds, centres = [], np.stack([pose[:3, 3] for pose in poses])
    for frame, pose in zip(frames, poses):
        cam = frame.camera
        v, u = np.nonzero((frame.depth > 0) & (frame.depth < max_depth))
        if len(u) == 0:
            continue
        step = max(1, len(u) // 20000)
        u, v = u[::step], v[::step]
        z = frame.depth[v, u]
        pts = np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z], axis=-1)
        clouds.append(pts @ pose[:3, :3].T + pose[:3, 3])
    if not clouds:
        raise ConfigError("cannot estimate scene bounds: the first frames have no valid depth; set scene.bounds")
    cloud = np.concatenate(clouds)
    lo = np.minimum(np.percentile(cloud, 0.5, axis=0), centres.min(axis=0)) - margin
    hi = np.maximum(np.percentile(cloud, 99.5, axis=0), centres.max(axis=0)) + margin
    return np.stack([lo, hi], axis=1)
