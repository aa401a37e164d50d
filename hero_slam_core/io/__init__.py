"""Output files (trajectories, meshes, JSON reports), always written atomically."""

from .atomic import atomic_write, make_folder, write_json_atomic, write_text_atomic
from .ply import read_mesh, write_cloud_ply, write_mesh_ply
from .trajectory_file import (
    TumTrajectoryJournal,
    read_tum_trajectory,
    write_tum_trajectory,
)

__all__ = [
    "TumTrajectoryJournal",
    "atomic_write",
    "make_folder",
    "read_mesh",
    "read_tum_trajectory",
    "write_cloud_ply",
    "write_json_atomic",
    "write_mesh_ply",
    "write_text_atomic",
    "write_tum_trajectory",
]
