"""hero_slam_core: the ROS-free HERO-SLAM engine (neural field, tracking, mapping, datasets, evaluation).

Entry points: :class:`hero_slam_core.slam.Slam` for per-frame use (the ROS nodes), and
:func:`hero_slam_core.runner.run_sequence` / the ``hero-slam`` CLI for offline runs.
"""

__version__ = "0.1.0"
