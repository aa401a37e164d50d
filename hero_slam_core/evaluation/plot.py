"""Trajectory plots for reports: a top view and a side view, estimate against ground truth.

Uses matplotlib's object API on an Agg canvas (no pyplot state, no display needed), so it
works inside ROS nodes and worker threads.
"""

from __future__ import annotations

import os

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..io.atomic import atomic_write

_AXIS_NAMES = "xyz"


def _view_axes(xyz: np.ndarray) -> tuple[tuple[int, int], tuple[int, int]]:
    """Top view: the two axes of largest extent; side view: the largest vs the remaining one."""
    order = np.argsort(-np.ptp(xyz, axis=0), kind="stable")
    largest, second, remaining = (int(i) for i in order)
    return (largest, second), (largest, remaining)


def plot_trajectories(
    path_png: str | os.PathLike, est_xyz: np.ndarray, gt_xyz: np.ndarray | None = None, title: str = ""
) -> None:
    """Write a two-panel PNG of the (already aligned) estimate and, if given, ground truth."""
    est_xyz = np.asarray(est_xyz, dtype=np.float64).reshape(-1, 3)
    curves = [("estimate", est_xyz, "tab:blue")]
    if gt_xyz is not None:
        curves.insert(0, ("ground truth", np.asarray(gt_xyz, dtype=np.float64).reshape(-1, 3), "0.3"))
    if len(est_xyz) == 0:
        raise ValueError("cannot plot an empty trajectory")
    views = _view_axes(np.concatenate([xyz for _, xyz, _ in curves]))

    figure = Figure(figsize=(11, 5), dpi=100)
    FigureCanvasAgg(figure)
    for panel, ((h, v), name) in enumerate(zip(views, ("top view", "side view"))):
        axes = figure.add_subplot(1, 2, panel + 1)
        for label, xyz, color in curves:
            axes.plot(xyz[:, h], xyz[:, v], color=color, linewidth=1.2, label=label)
        axes.plot(est_xyz[0, h], est_xyz[0, v], "o", color="tab:green", label="start")
        axes.set_xlabel(f"{_AXIS_NAMES[h]} [m]")
        axes.set_ylabel(f"{_AXIS_NAMES[v]} [m]")
        axes.set_title(name)
        axes.set_aspect("equal", adjustable="datalim")
        axes.grid(True, linewidth=0.3)
        axes.legend(loc="best", fontsize="small")
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    with atomic_write(path_png) as tmp:
        figure.savefig(tmp, format="png")
