"""Installs hero_slam_core (the ROS-free engine) and hero_slam_ros (the rclpy nodes)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "hero_slam_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    description="HERO-SLAM neural implicit RGB-D SLAM: ROS-free core and ROS 2 Jazzy nodes",
    license="Apache-2.0",
    python_requires=">=3.10",
    packages=find_packages(include=["hero_slam_core", "hero_slam_core.*", "hero_slam_ros", "hero_slam_ros.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml") + glob("config/*.xml"))),
        (f"share/{PACKAGE}/config/profiles", sorted(glob("config/profiles/*.yaml"))),
        (f"share/{PACKAGE}/launch", sorted(glob("hero_slam_ros/launch/*.launch.xml"))),
    ],
    install_requires=[
        "torch>=2.2",
        "numpy>=1.24",
        "opencv-python-headless>=4.8",
        "scipy>=1.10",
        "scikit-image>=0.21",
        "trimesh>=4.0",
        "matplotlib>=3.7",
        "tqdm>=4.60",
        "pyyaml>=6.0",
        "rosbags>=0.10",
        "ros-jazzy-rclpy[fastrtps]",
        "ros-jazzy-common-interfaces",
    ],
    # colcon: test_colcon_workspace.py builds the package in a ROS 2 workspace as a user would.
    extras_require={"test": ["pytest>=7", "colcon-common-extensions>=0.3"]},
    entry_points={
        "console_scripts": [
            "hero-slam = hero_slam_core.cli:main",
            "hero-slam-tracker = hero_slam_ros.tracker:main",
            "hero-slam-mapper = hero_slam_ros.mapper:main",
            "hero-slam-slam = hero_slam_ros.slam:main",
            "hero-slam-replay = hero_slam_ros.replay:main",
            # ROS executable names (`ros2 run hero_slam_ros tracker`).
            "tracker = hero_slam_ros.tracker:main",
            "mapper = hero_slam_ros.mapper:main",
            "slam = hero_slam_ros.slam:main",
            "replay = hero_slam_ros.replay:main",
        ]
    },
)
