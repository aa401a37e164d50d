"""Fixtures shared by the ROS node tests (see rosgraph.py)."""

import random
import signal

import pytest


def pytest_configure(config):
    """The node tests stop the executables they start with Ctrl-C (SIGINT). A launcher that
    ignores SIGINT (a non-interactive shell's background job) hands that on to every child, and
    the nodes would ignore it too and run on: install Python's default handler instead, which
    each child resets to the default action when it starts."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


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
