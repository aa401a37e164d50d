"""What every hero_slam_ros node shares: per-kind throttled warnings, worker threads, the
periodic stats line's and /diagnostics' windows, the core's logging forwarded to rclpy, and the
``main`` that runs nodes until Ctrl-C."""

from __future__ import annotations

import copy
import logging
import math
import os
import signal
import sys
import threading
import time
import traceback
from collections import Counter
from pathlib import Path
from typing import Callable, Sequence

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.signals import SignalHandlerOptions

from hero_slam_core.errors import UserError
from hero_slam_core.heap import keep_freed_buffers
from hero_slam_core.interrupts import hang_up_as_interrupt, interrupts_deferred
from hero_slam_core.parallel import named_thread

from .diagnostics import (
    DIAGNOSTICS_QOS,
    DIAGNOSTICS_TOPIC,
    ERROR,
    Health,
    diagnostic_array,
    first_line,
)
from .parameters import ParameterError
from .transport import use_large_image_transport

QOS_OVERRIDES = "qos_overrides."

WARNING_PERIOD_S = 5.0  # a repeated warning of one kind is logged at most this often (all are counted)


def segment_path(path: str | Path, segment: int) -> Path:
    """Where an output that a reset ended is kept: ``trajectory.txt`` -> ``trajectory.segment2.txt``."""
    path = Path(path).expanduser()
    return path.with_name(f"{path.stem}.segment{segment}{path.suffix}")


def keep_aside(path: Path) -> Path:
    """Rename the file at ``path`` next to it with its modification time in the name
    (``mesh.ply`` -> ``mesh.20261223-171132.ply``, then ``-2``, ``-3`` ... on a clash); the new path."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(path.stat().st_mtime))
    target, n = path.with_name(f"{path.stem}.{stamp}{path.suffix}"), 1
    while target.exists():
        n += 1
        target = path.with_name(f"{path.stem}.{stamp}-{n}{path.suffix}")
    os.replace(path, target)
    return target


class WarningLog:
    """Counts warnings per kind and logs each kind at most once per period.

    Throttled per kind, not with rclpy's ``throttle_duration_sec``: rclpy throttles per call
    site, which would let one kind of problem hide another. ``warnings``, ``last_warnings`` and
    ``last_warning`` let tests and statistics see every warning, logged or not.
    """

    def __init__(self, logger):
        self.logger = logger
        self.warnings: Counter[str] = Counter()
        self.last_warnings: dict[str, str] = {}
        self.last_warning = ""
        self._lock = threading.Lock()
        self._state: dict[str, tuple[float, int]] = {}

    def warn(self, kind: str, text: str, period: float = WARNING_PERIOD_S, error: bool = False) -> None:
        with self._lock:
            self.warnings[kind] += 1
            self.last_warnings[kind] = text
            self.last_warning = text
            now = time.monotonic()
            last, suppressed = self._state.get(kind, (-math.inf, 0))
            if now - last < period:
                self._state[kind] = (last, suppressed + 1)
                return
            self._state[kind] = (now, 0)
        if suppressed:
            text += f" ({suppressed} more like this since the last report)"
        # One severity per call site: rclpy raises ValueError when a line's severity changes.
        if error:
            self.logger.error(text)
        else:
            self.logger.warning(text)


class WarningsMixin:
    """A node's ``_warn`` and the per-kind views of its :class:`WarningLog` (``_warning_log``)."""

    _warning_log: WarningLog

    def _warn(self, kind: str, text: str, period: float = WARNING_PERIOD_S, error: bool = False) -> None:
        self._warning_log.warn(kind, text, period, error)

    @property
    def warnings(self) -> Counter[str]:
        """Warnings counted per kind (logged or throttled)."""
        return self._warning_log.warnings

    @property
    def last_warnings(self) -> dict[str, str]:
        return self._warning_log.last_warnings

    @property
    def last_warning(self) -> str:
        return self._warning_log.last_warning


class CounterWindow:
    """How much a node's counters grew since the previous look: one per periodic report."""

    def __init__(self):
        self._last: tuple[float, Counter] = (time.monotonic(), Counter())

    def advance(self, counts: Counter) -> tuple[float, Counter]:
        """Seconds since the previous call and the growth of ``counts`` (the counters as of now);
        the next call is measured from here."""
        now = time.monotonic()
        since, before = self._last
        self._last = (now, counts)
        return now - since, counts - before


class WorkerNode(WarningsMixin, Node):
    """A node whose heavy work runs on worker threads.

    ``__init__`` runs the subclass's ``_setup`` and destroys the half-built node if it fails;
    workers wait on ``_cond`` and return once ``_stop`` is set; :meth:`close` (idempotent,
    also on ``destroy_node``) stops and joins them, then lets the subclass write its outputs
    (:meth:`_write_outputs`) on a logger that still works after the context shut down.
    """

    node_name = "node"
    worker_role = "worker"  # in the message when the thread does not stop; the diagnostic task's name
    worker_join_s = 30.0
    hardware_id = ""  # the status's hardware_id: what the node's data comes from (a camera's frame, a bag)

    def __init__(self, **kwargs):
        """Keyword arguments go to :class:`rclpy.node.Node` (``context``, ``parameter_overrides``...)."""
        super().__init__(self.node_name, **kwargs)
        self._closed = False
        self._workers: list[threading.Thread] = []
        self._cond = threading.Condition()
        self._stop = False
        self._warning_log = WarningLog(self.get_logger())
        self._stats_window = CounterWindow()  # the stats line's
        self._health_window = CounterWindow()  # /diagnostics'
        self._health_lock = threading.Lock()  # a worker may report too (the replay's last status)
        self._claimed: set[Path] = set()  # the output files this node has written (_claim)
        self._claim_lock = threading.Lock()
        try:
            self._setup()
        except BaseException:
            self._closed = True
            Node.destroy_node(self)
            raise

    def _setup(self) -> None:
        raise NotImplementedError

    def _write_outputs(self) -> None:
        """What the node leaves behind on shutdown (after the worker stopped)."""

    def _claim(self, path: str | Path) -> Path:
        """``path`` (``~`` expanded), for an output this node is about to write: the first time,
        a file an earlier run left there (the same save_dir or trajectory_path again) is renamed
        aside with its modification time, so that a new run never replaces a map or trajectory."""
        path = Path(path).expanduser()
        with self._claim_lock:
            if path in self._claimed:
                return path
            self._claimed.add(path)
            if path.is_file():
                try:
                    kept = keep_aside(path)
                except OSError as exc:
                    self._shutdown_logger().error(f"cannot keep the earlier {path} aside ({exc}): it will be replaced")
                else:
                    self._shutdown_logger().warning(f"{path} is from an earlier run: kept as {kept.name}")
        return path

    def _publisher(self, kind, topic: str, qos):
        """A publisher whose history, depth and reliability ``qos_overrides.<topic>.publisher.<policy>``
        parameters may change at startup, as in rclcpp nodes (``<topic>`` as resolved, remapped)."""
        return self._with_qos_overrides(self.create_publisher, kind, topic, qos)

    def _subscription(self, kind, topic: str, callback, qos):
        """A subscription with ``qos_overrides.<topic>.subscription.<policy>`` parameters (see _publisher)."""
        return self._with_qos_overrides(self.create_subscription, kind, topic, qos, callback)

    def _with_qos_overrides(self, create, kind, topic: str, qos, *callback):
        """``create(kind, topic, [callback,] qos)`` with the override parameters."""
        # rclpy writes the overrides into the profile it is given: a copy keeps shared constants intact.
        try:
            return create(kind, topic, *callback, copy.copy(qos),
                          qos_overriding_options=QoSOverridingOptions.with_default_policies())
        except RuntimeError as exc:  # "Unexpected QoS override for policy ...", or rcl refusing the QoS
            prefix = f"{QOS_OVERRIDES}{self.resolve_topic_name(topic)}"
            given = given_qos_overrides(self, f"{prefix}.")
            if not given:
                raise
            overrides = ", ".join(f"{name} = {value!r}" for name, value in given.items())
            raise ParameterError(prefix, f"{exc} (overridden: {overrides})") from None

    def _start_worker(self, target: Callable[[], None], name: str) -> None:
        worker = named_thread(target, name)
        self._workers.append(worker)
        worker.start()

    def _counts(self) -> Counter:
        """The counters as of now, for the stats line's and the diagnostics' windows."""
        return Counter(self.counters)

    def _start_reports(self, stats_period_s: float, diagnostics_period_s: float) -> None:
        """The stats line (``_log_stats``) and /diagnostics (``health``) on timers of the steady
        clock (they keep running while a bag's simulated time stands still); 0 = none."""
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        if stats_period_s > 0:
            self.create_timer(stats_period_s, self._log_stats, clock=steady)
        if diagnostics_period_s > 0:
            self._diagnostics_pub = self._publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
            self.create_timer(diagnostics_period_s, lambda: self._guarded("diagnostics", self._publish_health),
                              clock=steady)

    def _log_stats(self) -> None:
        raise NotImplementedError

    def health(self, period: float, delta: Counter) -> Health:
        """The node's state over the last ``period`` s, in which the counters grew by ``delta``."""
        raise NotImplementedError

    def _publish_health(self) -> None:
        with self._health_lock:
            health = self.health(*self._health_window.advance(self._counts()))
            health.values.update({"errors": str(self.counters["errors"]),
                                  "warnings": str(sum(self.warnings.values())),
                                  "last warning": first_line(self.last_warning)})
            self._diagnostics_pub.publish(diagnostic_array(self.get_clock().now().to_msg(), [
                health.status(f"{self.get_name()}: {self.worker_role}", self.hardware_id)]))

    def _report_errors(self, health: Health, period: float, delta: Counter) -> None:
        """A worker step that failed in the period (a bug: its traceback is in the log) is an ERROR."""
        if delta["errors"]:
            health.problem(ERROR, f"{delta['errors']} errors in the last {period:.3g} s, the last: "
                           f"{first_line(self.last_warnings.get('error', ''))}")

    def _guarded(self, stage: str, step) -> bool:
        """Run one step of a worker loop; False when the worker should end. An exception is a bug,
        not bad input: counted in the subclass's ``counters["errors"]`` and logged with its traceback."""
        try:
            step()
        except Exception as exc:  # noqa: BLE001 - the node goes on with the next step
            if self._stop or not self.context.ok():
                return False
            self.counters["errors"] += 1
            try:
                self._warn("error", f"{stage} failed: {type(exc).__name__}: {exc}\n{traceback.format_exc()}",
                           error=True)
            except Exception:  # noqa: BLE001 - reporting must not end the worker
                traceback.print_exc()
        return True

    def close(self) -> None:
        """Stop the worker, then write the outputs; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._request_stop()
        for worker in self._workers:
            worker.join(timeout=self.worker_join_s)
            if worker.is_alive():
                self._shutdown_logger().error(
                    f"the {self.worker_role} thread {worker.name} did not stop within {self.worker_join_s:g} s")
                return
        self._write_outputs()

    def _request_stop(self) -> None:
        """Ask the worker threads to return (a subclass whose workers wait elsewhere extends it)."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()

    def _shutdown_logger(self):
        # After the context is shut down (SIGTERM), the node's logger would also try /rosout and
        # print "publisher's context is invalid"; a logger of another name only prints.
        return self.get_logger() if self.context.ok() else rclpy.logging.get_logger(f"{self.get_name()}.shutdown")

    def destroy_node(self):
        self.close()
        return super().destroy_node()


class RosLogHandler(logging.Handler):
    """Forwards the core's Python logging to a node's rclpy logger, each message template at
    most once per WARNING_PERIOD_S (the core warns per frame, e.g. for every all-zero depth)."""

    def __init__(self, logger):
        super().__init__(logging.INFO)
        self.logger = logger
        self._last: dict[tuple[str, str], float] = {}

    def emit(self, record: logging.LogRecord) -> None:
        key = (record.name, str(record.msg))
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) < WARNING_PERIOD_S:
            return
        self._last[key] = now
        text = f"[{record.name}] {record.getMessage()}"
        if record.levelno >= logging.ERROR:
            self.logger.error(text)
        elif record.levelno >= logging.WARNING:
            self.logger.warning(text)
        else:
            self.logger.info(text)


def honour_ctrl_c() -> None:
    """(main thread) Ctrl-C raises KeyboardInterrupt even when the process was started with SIGINT
    ignored, as rclpy's own handler would: a shell script's background job (no job control)
    inherits it ignored, and a node then ignored the SIGINT of Ctrl-C, of launch or of a
    benchmark, and never wrote its outputs."""
    signal.signal(signal.SIGINT, signal.default_int_handler)


def given_qos_overrides(node: Node, prefix: str = QOS_OVERRIDES) -> dict:
    """The ``qos_overrides.`` values the node was started with (``--ros-args -p``, a params file)
    whose names start with ``prefix``: rclpy keeps them, declared or not, in ``_parameter_overrides``."""
    return {name: p.value for name, p in getattr(node, "_parameter_overrides", {}).items() if name.startswith(prefix)}


def check_qos_overrides(nodes: Sequence[Node]) -> None:
    """A ``qos_overrides.`` parameter that no node of the process declared (no such topic: a typo,
    or a remapped name) is an error, as an unknown parameter is, instead of being ignored."""
    declared = {QOS_OVERRIDES + name for node in nodes for name in node.get_parameters_by_prefix(QOS_OVERRIDES[:-1])}
    given = {name for node in nodes for name in given_qos_overrides(node)}
    unknown = sorted(given - declared)
    if unknown:
        topics = sorted({name[len(QOS_OVERRIDES):].rsplit(".", 2)[0] for name in declared})
        raise ParameterError(unknown[0], f"no publisher or subscription of this process matches "
                             f"{', '.join(unknown)} (its topics: {', '.join(topics)})")


EXECUTOR_VARIABLE = "HERO_SLAM_EXECUTOR"
EXECUTORS = ("events", "single_threaded")


def make_executor():
    """rclpy's EventsExecutor (C++, from rclpy 7.1's ``rclpy.experimental``), or its
    SingleThreadedExecutor with ``HERO_SLAM_EXECUTOR=single_threaded``. The single-threaded one
    rebuilds its wait set in Python for every message: live at 30 Hz the tracker process used
    1.09 cores on average with the events executor against 1.16, with a lower p90 latency in
    5 of 6 alternating runs (RESULTS.md). A UserError names an unknown value."""
    kind = os.environ.get(EXECUTOR_VARIABLE) or EXECUTORS[0]
    if kind not in EXECUTORS:
        raise UserError(f"{EXECUTOR_VARIABLE}={kind!r} is not one of {', '.join(EXECUTORS)}")
    if kind == "single_threaded":
        return SingleThreadedExecutor()
    from rclpy.experimental import EventsExecutor

    # Its factory turns on faulthandler for sys.stderr, which needs a file descriptor: a caller
    # that replaced sys.stderr (a test capturing output) lends it the process's own meanwhile.
    replaced = sys.stderr
    try:
        replaced.fileno()
    except (AttributeError, OSError, ValueError):
        sys.stderr = sys.__stderr__
    try:
        return EventsExecutor()
    finally:
        sys.stderr = replaced


def run_nodes(make_nodes: Callable[[], Sequence[Node]], name: str, args: list[str] | None = None,
              until: Callable[[], bool] | None = None, switch_interval_s: float | None = None) -> int:
    """Spin the nodes until Ctrl-C (or ``until()`` holds); exit status 2 (one fatal line) for a bad
    parameter or config. ``switch_interval_s``: the process's GIL switch interval, when given.

    All nodes share one single-threaded executor (:func:`make_executor`): their callbacks only queue work for the
    nodes' own worker threads, so they never wait for each other's heavy work. rclpy's
    MultiThreadedExecutor busy-waits while a callback group is busy and starves those worker
    threads (the slam executable tracked 0.4 instead of 1.2 frames/s live with it). Nodes are
    destroyed in the order given (the tracker before the mapper that publishes its map). The
    core's logging goes to the first node's logger.

    Ctrl-C ends the spinning with the context still valid, so shutting down (joining
    workers, writing outputs, logging to /rosout) happens on a live context; SIGTERM (launch's
    escalation) keeps rclpy's handler, which shuts the context down first. Ctrl-C is honoured
    even when the process was started with SIGINT ignored (:func:`honour_ctrl_c`); a hangup (the
    terminal closed, the ssh connection dropped) goes the Ctrl-C way unless ignored (``nohup``).
    """
    honour_ctrl_c()
    hang_up_as_interrupt()
    keep_freed_buffers()  # each frame's image buffers reuse the last one's pages
    transport_messages = use_large_image_transport()
    if switch_interval_s is not None:
        sys.setswitchinterval(switch_interval_s)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.SIGTERM)
    for level, message in transport_messages:
        getattr(rclpy.logging.get_logger(name), level)(message)
    nodes: Sequence[Node] = ()
    status = 0
    core_log = logging.getLogger("hero_slam_core")
    handler = None
    try:
        # Ctrl-C (or a hangup) waits until the nodes are built and spinning: the nodes log "ready"
        # lines, and an interrupt landing between a node's construction and its assignment to
        # ``nodes`` would skip its shutdown (outputs unwritten), one inside rclpy's executor
        # constructor makes it complain from a half-built __del__.
        with interrupts_deferred():
            executor = make_executor()
            nodes = make_nodes()
            check_qos_overrides(nodes)
            handler = RosLogHandler(nodes[0].get_logger())
            core_log.addHandler(handler)
            core_log.setLevel(logging.INFO)
            for node in nodes:
                executor.add_node(node)
        # spin_once returns to Python at least every 0.1 s: Ctrl-C is seen there (the events
        # executor's own spin() waits in C++), and a context shut down by SIGTERM ends the loop.
        # Ctrl-C is noted, not raised inside the callback it interrupts: the events executor
        # logs an exception escaping a callback as FATAL with its traceback (a second Ctrl-C
        # still raises at once, for a callback that does not return).
        with interrupts_deferred(second_raises=True) as interrupted:
            while rclpy.ok() and not interrupted and not (until is not None and until()):
                executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ParameterException, UserError) as exc:
        rclpy.logging.get_logger(name).fatal(str(exc))
        status = 2
    finally:
        for node in nodes:
            node.destroy_node()
        if handler is not None:
            core_log.removeHandler(handler)
        rclpy.try_shutdown()
    return status
