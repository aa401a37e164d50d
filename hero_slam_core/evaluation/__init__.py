"""Benchmark metrics (TUM ATE/RPE, mesh accuracy/completion, depth L1) and report plots."""

from .mesh_metrics import (
    MeshMetrics,
    depth_l1,
    mesh_metrics,
    sample_surface,
    visible_mask,
)
from .plot import plot_trajectories
from .trajectory import (
    FAILED_ATE_M,
    AteResult,
    RpeResult,
    align_rigid,
    associate,
    ate,
    evaluate_files,
    rpe,
)

__all__ = [
    "FAILED_ATE_M",
    "AteResult",
    "MeshMetrics",
    "RpeResult",
    "align_rigid",
    "associate",
    "ate",
    "depth_l1",
    "evaluate_files",
    "mesh_metrics",
    "plot_trajectories",
    "rpe",
    "sample_surface",
    "visible_mask",
]
