"""Neural scene field: tcnn-compatible hash grid, OneBlob encoding and the SDF/colour decoders."""

from .hash_grid import HashGrid, per_level_scale
from .oneblob import OneBlob
from .scene_field import SceneField

__all__ = ["HashGrid", "OneBlob", "SceneField", "per_level_scale"]
