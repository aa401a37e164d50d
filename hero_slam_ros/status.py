"""``hero-slam status``: the health the running nodes publish on /diagnostics, in a terminal.

ros2cli (``ros2 topic echo``) and rqt_robot_monitor do not come as wheels, so a plain pip install
had no way to look at /diagnostics. ``--once`` waits for every node's status, prints them and
exits with the worst level as a monitoring plugin does (0 OK, 1 WARN, 2 ERROR, 3 nothing
received: Nagios / Icinga convention), for scripts and container health checks; without it the
statuses are printed as they arrive until Ctrl-C, and a node whose status stops arriving for
``STALE_AFTER_S`` is reported STALE once (the node died, hangs, or its messages are lost), as
diagnostic_aggregator marks it.
"""

from __future__ import annotations

import os
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from .diagnostics import (
    DIAGNOSTICS_QOS,
    DIAGNOSTICS_TOPIC,
    ERROR,
    LEVEL_NAMES,
    STALE,
    level_of,
)
from .runtime import honour_ctrl_c

NOTHING_RECEIVED = 3  # exit status of --once without any status (as a monitoring plugin's UNKNOWN)
STALE_AFTER_S = 5.0  # diagnostic_aggregator's default timeout


def status_lines(status: DiagnosticStatus, with_values: bool = False) -> list[str]:
    """``name  LEVEL  message``, then the hardware id and ``key: value`` lines when asked."""
    lines = [f"{status.name}  {LEVEL_NAMES[level_of(status)]}  {status.message}"]
    if with_values:
        lines += [f"    hardware id: {status.hardware_id}"] if status.hardware_id else []
        lines += [f"    {kv.key}: {kv.value}" for kv in status.values]
    return lines


def worst_level(statuses: dict[str, DiagnosticStatus]) -> int:
    """The exit status of ``--once``: the worst level (STALE counts as ERROR), 3 for none."""
    if not statuses:
        return NOTHING_RECEIVED
    return max(min(level_of(s), ERROR) for s in statuses.values())


def run_status(once: bool, wait_s: float, with_values: bool, args: list[str] | None = None) -> int:
    """Subscribe /diagnostics; ``once``: collect the newest status per name for ``wait_s`` s from
    the discovery of a publisher (given up after ``wait_s`` s without one), print them (sorted by
    name) and return :func:`worst_level`; otherwise print each as it arrives."""
    honour_ctrl_c()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(f"hero_slam_status_{os.getpid()}")
    newest: dict[str, DiagnosticStatus] = {}
    seen: dict[str, float] = {}  # name -> monotonic time of its newest status
    stale: set[str] = set()  # names reported STALE and silent since

    def on_array(msg: DiagnosticArray) -> None:
        for status in msg.status:
            newest[status.name] = status
            seen[status.name] = time.monotonic()
            stale.discard(status.name)
            if not once:
                print("\n".join(status_lines(status, with_values)), flush=True)

    def report_stale() -> None:
        now = time.monotonic()
        for name in sorted(n for n, t in seen.items() if now - t > STALE_AFTER_S and n not in stale):
            stale.add(name)
            print(f"{name}  {LEVEL_NAMES[STALE]}  no status for {now - seen[name]:.0f} s: the node stopped, "
                  "hangs or its messages do not arrive", flush=True)

    node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, on_array, DIAGNOSTICS_QOS)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        end = time.monotonic() + wait_s
        while once and time.monotonic() < end and not node.count_publishers(DIAGNOSTICS_TOPIC):
            executor.spin_once(timeout_sec=0.1)  # discovery: the listening starts with the first publisher
        end = time.monotonic() + wait_s if node.count_publishers(DIAGNOSTICS_TOPIC) else end
        while not once or time.monotonic() < end:
            executor.spin_once(timeout_sec=0.1)
            if not once:
                report_stale()
    except (KeyboardInterrupt, ExternalShutdownException):
        if not once:
            return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    if not newest:
        print(f"no status on {DIAGNOSTICS_TOPIC} within {wait_s:g} s (ROS_DOMAIN_ID "
              f"{os.environ.get('ROS_DOMAIN_ID', '0')}): no node running, or another domain")
    for name in sorted(newest):
        print("\n".join(status_lines(newest[name], with_values)))
    return worst_level(newest)
