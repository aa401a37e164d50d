"""The nodes' health on ``/diagnostics``, the way ROS drivers report it.

Each node publishes a diagnostic_msgs/DiagnosticArray with one DiagnosticStatus (``"<node>:
<task>"``, as diagnostic_updater names them) every ``diagnostics_period_s``, so
rqt_robot_monitor, diagnostic_aggregator or a fleet monitor shows whether tracking holds and
the map grows without reading logs. The level is the worst problem found in the period (OK,
WARN, ERROR); the message joins the problems, or says what the node is doing when there are none;
the values carry the figures behind it (rates, counts, latency) as strings.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .parameters import Spec

DIAGNOSTICS_TOPIC = "/diagnostics"  # absolute: where every monitor listens
# diagnostic_updater's: reliable, volatile, a short history.
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
OK, WARN, ERROR, STALE = (ord(level) for level in (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR,
                                                    DiagnosticStatus.STALE))
LEVEL_NAMES = ("OK", "WARN", "ERROR", "STALE")  # by level

DIAGNOSTICS_SPEC = Spec("diagnostics_period_s", 1.0, "publish the node's health (diagnostic_msgs/DiagnosticArray) "
                        "on /diagnostics this often (s); 0 = never", minimum=0.0, maximum=3600.0)


@dataclass
class Health:
    """One period's report: the problems found (level and text) and the figures."""

    summary: str  # what the node is doing: the message when nothing is wrong
    problems: list[tuple[int, str]] = field(default_factory=list)
    values: dict[str, str] = field(default_factory=dict)

    def problem(self, level: int, text: str) -> None:
        self.problems.append((level, text))

    @property
    def level(self) -> int:
        return max((level for level, _ in self.problems), default=OK)

    @property
    def message(self) -> str:
        """The worst problems first, then the others; the summary when there are none."""
        ordered = sorted(self.problems, key=lambda p: -p[0])
        return "; ".join(text for _, text in ordered) or self.summary

    def status(self, name: str, hardware_id: str = "") -> DiagnosticStatus:
        return DiagnosticStatus(level=bytes([self.level]), name=name, message=self.message,  # level: a byte
                                hardware_id=hardware_id,
                                values=[KeyValue(key=k, value=v) for k, v in self.values.items()])


def level_of(status: DiagnosticStatus) -> int:
    """A received status's level as a number (the field is a byte)."""
    return ord(status.level)


def diagnostic_array(stamp: Time, statuses: list[DiagnosticStatus]) -> DiagnosticArray:
    array = DiagnosticArray(status=statuses)
    array.header.stamp = stamp
    return array


def first_line(text: str) -> str:
    """A warning's first line (an error's traceback stays in the log)."""
    return text.split("\n", 1)[0]
