"""Frames of a live stream through two worker stages: prepare the next while tracking this one.

A camera delivers frames at its own rate, whatever tracking costs. A prepare stage (decoding,
checks, :meth:`Slam.prepare`: device copy, keypoints) and a track stage (:meth:`Slam.process`
and delivering the result) run on two threads, so the next frame is prepared while this one is
tracked (OpenCV and torch release the GIL), and the producer (a ROS callback) never waits for
either. The queues between them are bounded:

* ``newest_only`` (live cameras): each stage holds one frame, the newest replacing a waiting
  one (counted ``dropped_busy``); where tracking takes many times longer than preparing (the
  slam executable on a CPU) one frame is prepared per tracked frame, just in time
  (:func:`prepare_delay`), instead of throwing most prepared frames away;
* otherwise (bag replay): ``max_backlog`` frames wait in order, the oldest dropped on overflow
  (the producer is told, to warn), and one prepared frame waits for the track stage.

A reset bumps a generation number: both stages forget every frame older than it (counted
``dropped_reset``, as is a frame whose tracking a reset overtook: its result belongs to the old
trajectory), and the track stage applies the reset before its next frame. Frames dropped
before the prepare stage cost nothing (they are still undecoded messages).
"""

from __future__ import annotations

import logging
import statistics
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Generic, TypeVar

from .parallel import named_thread, opencv_on_calling_threads, run_inline_on_this_thread

log = logging.getLogger(__name__)

Raw = TypeVar("Raw")
Prepared = TypeVar("Prepared")
Result = TypeVar("Result")

# Tracking that takes more than this many prepare times is scheduled just in time (prepare_delay).
_LONG_TRACK_PREPARES = 4.0
_STAGE_HISTORY = 32  # recent stage durations kept for prepare_delay
_WAIT_S = 0.5  # longest wait before a stage looks at its stop flag again


def prepare_delay(now: float, tracking_since: float | None, track_s: Sequence[float], prepare_s: Sequence[float],
                  slot_full: bool) -> float | None:
    """Seconds until the prepare stage should prepare the newest waiting frame (None: until the
    track stage takes or finishes a frame), for the ``newest_only`` regime.

    Where tracking takes at most a few prepare times (feature_metric: 2-3) every frame is
    prepared at once, a newer one replacing a prepared frame that waits: the pipeline keeps
    latency down. Where it takes many (the slam executable on a CPU: hundreds of ms against
    15-40), preparing every frame throws most of that work away on the cores that tracking and
    mapping need, so one frame is prepared per tracked frame, just in time: from the current
    frame's start + a short track time - a long prepare time. While the track stage is busy
    with no track time measured yet (the first frame's map fit), nothing is prepared.
    """
    if tracking_since is None:
        return 0.0  # the track stage is idle: it wants a frame now
    if not track_s or not prepare_s:
        return None
    track_q1, track_median, _ = _quartiles(track_s)
    _, prepare_median, prepare_q3 = _quartiles(prepare_s)
    if track_median <= _LONG_TRACK_PREPARES * prepare_median:
        return 0.0
    if slot_full:
        return None
    return max(0.0, tracking_since + track_q1 - prepare_q3 - now)


def _quartiles(values: Sequence[float]) -> list[float]:
    """25th, 50th and 75th percentiles (numpy's linear interpolation), in pure Python: the
    prepare stage asks on every new frame, and numpy's per-call overhead is GIL time the track
    stage waits for."""
    values = list(values)
    return statistics.quantiles(values, n=4, method="inclusive") if len(values) > 1 else values * 3


def run_logged(stage: str, step: Callable[[], None]) -> bool:
    """The default guard: a failing step is logged with its traceback and the stage goes on."""
    try:
        step()
    except Exception:  # noqa: BLE001 - the stage goes on with the next frame
        log.exception("%s failed", stage)
    return True


@dataclass
class _Queued(Generic[Raw]):
    generation: int
    item: Raw


class LivePipeline(Generic[Raw, Prepared, Result]):
    """The two stages and their queues (see the module docstring).

    ``prepare(raw)`` runs on the prepare thread and returns what the track stage needs, or None
    for a frame it rejected; ``track(prepared)`` and ``deliver(prepared, result)`` run on the
    track thread, as does ``apply_reset()`` (before the first frame after :meth:`reset`).
    ``guard(stage, step)`` runs each step and returns False when the stage should end (a node
    counts and reports failures there). ``counters`` receives ``dropped_busy`` and
    ``dropped_reset`` (a node passes its own, so one set of counts holds every frame's fate).
    ``opencv_on_callers``: from :meth:`start` on, the process's OpenCV calls run on their
    callers' threads (:func:`~.parallel.opencv_on_calling_threads`), for when the two stages keep
    the cores busy. The slam executable passes False: there tracking takes many prepare times
    (one frame prepared per tracked frame, beside mapping), and it tracked 3.0 / 2.9 Hz with the
    setting against 3.2 / 3.1 Hz with OpenCV's pool.
    """

    def __init__(
        self,
        prepare: Callable[[Raw], Prepared | None],
        track: Callable[[Prepared], Result],
        deliver: Callable[[Prepared, Result], None],
        apply_reset: Callable[[], None],
        *,
        newest_only: bool,
        max_backlog: int,
        guard: Callable[[str, Callable[[], None]], bool] = run_logged,
        counters: Counter | None = None,
        opencv_on_callers: bool = True,
    ):
        if max_backlog < 1:
            raise ValueError(f"max_backlog must be at least 1, not {max_backlog}")
        self._prepare, self._track, self._deliver, self._apply_reset = prepare, track, deliver, apply_reset
        self.newest_only, self.max_backlog = newest_only, max_backlog
        self._guard = guard
        self._opencv_on_callers = opencv_on_callers
        self.counters = counters if counters is not None else Counter()
        for key in ("dropped_busy", "dropped_reset"):
            self.counters.setdefault(key, 0)
        self._cond = threading.Condition()
        self._stop = False
        self._pending: deque[_Queued[Raw]] = deque()
        self._prepared: deque[_Queued[Prepared]] = deque()  # at most one
        self._generation = 0
        self._applied_generation = 0  # the track stage's
        # Recent stage durations (s) and when the track stage took its current frame (monotonic
        # s, None while idle), for prepare_delay.
        self._stage_s = {"prepare": deque(maxlen=_STAGE_HISTORY), "track": deque(maxlen=_STAGE_HISTORY)}
        self._tracking_since: float | None = None

    # ------------------------------------------------------------------ producer side (any thread)
    def submit(self, raw: Raw) -> bool:
        """Queue a frame; True when the in-order backlog was full and its oldest frame was dropped."""
        dropped, overflow = 0, False
        with self._cond:
            if self.newest_only:
                dropped = len(self._pending)
                self._pending.clear()
            elif len(self._pending) >= self.max_backlog:
                self._pending.popleft()
                dropped, overflow = 1, True
            self._pending.append(_Queued(self._generation, raw))
            self._cond.notify_all()
        self.counters["dropped_busy"] += dropped
        return overflow

    def reset(self) -> None:
        """Drop every waiting frame; the track stage applies the reset before the next frame."""
        with self._cond:
            self._generation += 1
            waiting = self._clear()
        self.counters["dropped_reset"] += waiting

    def drop_waiting(self) -> int:
        """Drop every waiting frame (a pause); how many there were."""
        with self._cond:
            return self._clear()

    def waiting(self) -> tuple[int, int]:
        """Frames waiting for the prepare stage and prepared frames waiting for the track stage."""
        with self._cond:
            return len(self._pending), len(self._prepared)

    def _clear(self) -> int:
        waiting = len(self._pending) + len(self._prepared)
        self._pending.clear()
        self._prepared.clear()
        self._cond.notify_all()
        return waiting

    # ------------------------------------------------------------------ threads
    def start(self, spawn: Callable[[Callable[[], None], str], None] | None = None) -> None:
        """Start both stages: ``spawn(target, name)`` starts a thread (a node keeps its threads to
        join them on shutdown); by default a daemon thread each."""
        if self._opencv_on_callers:
            opencv_on_calling_threads()
        if spawn is None:
            def spawn(target, name):
                named_thread(target, name).start()
        spawn(self._prepare_loop, "hero-slam-prepare")
        spawn(self._track_loop, "hero-slam-tracker")

    def stop(self) -> None:
        """Ask both stages to end after their current step (idempotent; join them through ``spawn``)."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()

    def _prepare_delay(self) -> float | None:
        """(under _cond) Seconds until the next pending frame is prepared (None: wait to be notified)."""
        if not self._pending:
            return None
        if not self.newest_only:
            return 0.0  # every frame in order: _prepare_one waits for the free slot
        return prepare_delay(time.monotonic(), self._tracking_since, self._stage_s["track"],
                             self._stage_s["prepare"], bool(self._prepared))

    def _prepare_loop(self) -> None:
        # This thread already runs beside the track thread: Slam.prepare's side jobs run inline.
        run_inline_on_this_thread()
        while True:
            with self._cond:
                while not self._stop and (delay := self._prepare_delay()) != 0.0:
                    self._cond.wait(_WAIT_S if delay is None else min(delay, _WAIT_S))
                if self._stop:
                    return
                queued = self._pending.popleft()
            start = time.monotonic()
            if not self._guard("preparing a frame", lambda: self._prepare_one(queued)):
                return
            with self._cond:
                self._stage_s["prepare"].append(time.monotonic() - start)

    def _prepare_one(self, queued: _Queued[Raw]) -> None:
        if queued.generation != self._generation:
            self.counters["dropped_reset"] += 1
            return
        prepared = self._prepare(queued.item)
        if prepared is None:
            return
        dropped = 0
        with self._cond:
            if self.newest_only:
                dropped = len(self._prepared)
                self._prepared.clear()
            else:  # every frame in order: wait for the track stage
                while self._prepared and not self._stop:
                    self._cond.wait(_WAIT_S)
            self._prepared.append(_Queued(queued.generation, prepared))
            self._cond.notify_all()
        self.counters["dropped_busy"] += dropped

    def _track_loop(self) -> None:
        while True:
            with self._cond:
                while not self._stop and not self._prepared and self._applied_generation == self._generation:
                    self._cond.wait(_WAIT_S)
                if self._stop:
                    return
                generation = self._generation
                queued = None if self._applied_generation != generation else self._prepared.popleft()
                start = self._tracking_since = time.monotonic()
                self._cond.notify_all()  # the prepare stage may wait for the free slot
            if queued is None:
                step = lambda: self._reset_to(generation)  # noqa: E731
            else:
                step = lambda: self._track_one(queued)  # noqa: E731
            if not self._guard("tracking", step):
                return
            with self._cond:
                self._tracking_since = None
                if queued is not None:
                    self._stage_s["track"].append(time.monotonic() - start)
                self._cond.notify_all()  # idle: the prepare stage may be waiting for this

    def _reset_to(self, generation: int) -> None:
        self._applied_generation = generation
        self._apply_reset()

    def _track_one(self, queued: _Queued[Prepared]) -> None:
        if queued.generation != self._applied_generation:
            self.counters["dropped_reset"] += 1  # prepared before a reset, queued after it
            return
        result = self._track(queued.item)
        if queued.generation != self._generation:
            self.counters["dropped_reset"] += 1  # reset while tracking: the result belongs to the old trajectory
            return
        self._deliver(queued.item, result)
