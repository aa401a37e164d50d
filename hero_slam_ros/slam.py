"""The ``slam`` executable: the tracker and the mapper in one process, sharing one map.

Both nodes spin on one executor (see :func:`.runtime.run_nodes` for why a single-threaded one);
each does its heavy work in threads of its own (prepare, track, bundle adjustment, publishing).

The paper's full method: the tracker's :class:`~hero_slam_core.slam.Slam` runs the ``hybrid``
profile (rendering losses on the neural field + warping losses) and maps as it tracks, bundle
adjustment in a background thread; keyframes never leave the process. The mapper node
publishes and saves that map (``mesh``, ``cloud``, ``map_to_odom``; ``~/save_mesh``,
``~/save_cloud``) and its ``~/reset`` resets tracking and map together.

Parameters: the tracker's (config/tracker.yaml; ``profile`` defaults to ``hybrid``) on node
``tracker``, the mapper's publishing and saving ones (config/mapper.yaml, without the
map-building ones: the tracker's configuration builds the map) on node ``mapper``;
config/slam.yaml has both sections for ``--params-file``. A ``-p name:=value`` reaches both
nodes; each accepts the other's names.
"""

from __future__ import annotations

import sys

from hero_slam_core.config import uses_field

from .mapper import MAP_OUTPUT_SPECS, MapperNode
from .runtime import run_nodes
from .tracker import TrackerNode, tracker_specs

NODE_NAME = "slam"
DEFAULT_PROFILE = "hybrid"
# The process's GIL switch interval (Python's default: 5 ms). The track thread runs thousands of
# short torch calls per frame, each giving the GIL up and waiting to get it back from the
# executor thread (three inputs at 30 Hz) or the mapping thread, for up to the interval: at
# 0.2 ms this executable tracked 17-25 % more frames (bench in the issue notes). The tracker
# alone (a few hundred calls per frame) lost 4-5 % of its rate with it, so it keeps the default.
GIL_SWITCH_INTERVAL_S = 0.0002
TRACKER_PARAMETERS = tuple(spec.name for spec in tracker_specs(DEFAULT_PROFILE))
MAPPER_PARAMETERS = tuple(spec.name for spec in MAP_OUTPUT_SPECS)


class SlamNodes:
    """The two nodes (``tracker``, ``mapper``); ``nodes`` in shutdown order (tracking finishes first).

    Keyword arguments go to both :class:`rclpy.node.Node` constructors (``context``...);
    ``tracker_overrides`` / ``mapper_overrides`` are each node's ``parameter_overrides``.
    """

    def __init__(self, tracker_overrides=None, mapper_overrides=None, **kwargs):
        self.tracker = TrackerNode(profile=DEFAULT_PROFILE, in_process_mapping=True,
                                   sibling_parameters=MAPPER_PARAMETERS,
                                   on_trajectory_end=lambda slam, why: self.mapper.save_ended_map(slam, why),
                                   parameter_overrides=tracker_overrides or [], **kwargs)
        try:
            self.mapper = MapperNode(shared_map=lambda: self.tracker.slam, on_reset=self.tracker.request_reset,
                                     shared_camera=lambda: self.tracker.hardware_id,
                                     sibling_parameters=TRACKER_PARAMETERS,
                                     parameter_overrides=mapper_overrides or [], **kwargs)
        except BaseException:
            self.tracker.destroy_node()
            raise
        if not uses_field(self.tracker.cfg.tracking):
            self.mapper.get_logger().warning(
                "profile feature_metric builds no field: mesh and cloud stay empty (map_to_odom is identity)")

    @property
    def nodes(self) -> list:
        return [self.tracker, self.mapper]

    def close(self) -> None:
        for node in self.nodes:
            node.destroy_node()


def main(args: list[str] | None = None) -> int:
    """``ros2 run hero_slam_ros slam`` / ``hero-slam-slam`` / ``python -m hero_slam_ros.slam``."""
    return run_nodes(lambda: SlamNodes().nodes, NODE_NAME, args, switch_interval_s=GIL_SWITCH_INTERVAL_S)


if __name__ == "__main__":
    sys.exit(main())
