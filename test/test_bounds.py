"""Scene bounds: validated from the configuration, or estimated from the first depth map."""

import numpy as np
import pytest

from hero_slam_core.datasets.base import Frame
from hero_slam_core.errors import ConfigError
from hero_slam_core.geometry import PinholeCamera
from hero_slam_core.mapping.bounds import bounds_from_frames, configured_bounds

CAM = PinholeCamera(50.0, 50.0, 19.5, 14.5, 40, 30)


def test_configured_bounds_are_checked():
    assert configured_bounds([]) is None
    b = configured_bounds([[-1, 1], [-2, 2], [0, 3]])
    assert b.shape == (3, 2) and b[2, 1] == 3
    with pytest.raises(ConfigError, match="scene.bounds"):
        configured_bounds([[1, -1], [0, 1], [0, 1]])
    with pytest.raises(ConfigError, match="scene.bounds"):
        configured_bounds([[0, 1], [0, 1]])


def test_bounds_enclose_the_back_projected_wall_and_camera():
    depth = np.full((30, 40), 2.0, np.float32)
    frame = Frame(0, 0.0, np.zeros((30, 40, 3), np.float32), depth, CAM)
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 0.0, 0.5]
    b = bounds_from_frames([frame], [pose], margin=0.5, max_depth=5.0)
    # The wall z = 2.5 in world (camera at z 0.5), x spans 1 +- 19.5 / 50 * 2, plus 0.5 margin.
    assert b[2, 1] == pytest.approx(2.5 + 0.5, abs=1e-3)
    assert b[2, 0] == pytest.approx(0.5 - 0.5, abs=1e-3)  # the camera centre is inside
    assert b[0, 0] == pytest.approx(1.0 - 19.5 / 50 * 2 - 0.5, abs=0.05)
    assert b[0, 1] == pytest.approx(1.0 + 19.5 / 50 * 2 + 0.5, abs=0.05)


def test_bounds_without_depth_is_a_clear_error():
    frame = Frame(0, 0.0, np.zeros((30, 40, 3), np.float32), np.zeros((30, 40), np.float32), CAM)
    with pytest.raises(ConfigError, match="set scene.bounds"):
        bounds_from_frames([frame], [np.eye(4)], margin=0.5, max_depth=5.0)
