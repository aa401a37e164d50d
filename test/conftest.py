"""Fixtures shared by the ROS node tests (see rosgraph.py)."""

import random

import pytest


@pytest.fixture(scope="module")
def ros_domain():
    """A domain of our own on this host only, set before any rclpy.init (subprocesses inherit it)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("ROS_DOMAIN_ID", str(random.SystemRandom().randint(30, 99)))
        patch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        yield


@pytest.fixture
def context(ros_domain):
    """One rclpy Context per test, in the module's own domain."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    yield ctx
    if ctx.ok():
        rclpy.shutdown(context=ctx)
