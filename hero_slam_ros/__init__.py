"""ROS 2 nodes over hero_slam_core: they translate messages and parameters into core calls."""
