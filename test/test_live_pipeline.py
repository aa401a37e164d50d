"""The live frame pipeline's policies (newest frame, in-order backlog, reset, failures), without ROS."""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter

import pytest

from hero_slam_core.live_pipeline import LivePipeline, prepare_delay

TIMEOUT_S = 10.0


def wait_for(condition, what: str) -> None:
    deadline = time.monotonic() + TIMEOUT_S
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.002)


class Stages:
    """Callbacks that record what each stage saw; tracking frame ``hold`` waits for ``release``."""

    def __init__(self, hold: int | None = 0, fail_prepare=(), fail_track=(), reject=(), prepare_s: float = 0.0):
        self.hold, self.fail_prepare, self.fail_track, self.reject = hold, set(fail_prepare), set(fail_track), set(reject)
        self.prepare_s = prepare_s
        self.entered, self.release = threading.Event(), threading.Event()
        self.prepared: list[int] = []
        self.delivered: list[tuple[int, str]] = []
        self.events: list[str] = []  # "track N" and "reset", in order

    def prepare(self, frame: int):
        if frame in self.fail_prepare:
            raise RuntimeError(f"cannot prepare {frame}")
        time.sleep(self.prepare_s)
        self.prepared.append(frame)
        return None if frame in self.reject else frame

    def track(self, frame: int) -> str:
        self.events.append(f"track {frame}")
        if frame == self.hold:
            self.entered.set()
            assert self.release.wait(TIMEOUT_S)
        if frame in self.fail_track:
            raise RuntimeError(f"cannot track {frame}")
        return f"pose {frame}"

    def deliver(self, frame: int, result: str) -> None:
        self.delivered.append((frame, result))

    def reset(self) -> None:
        self.events.append("reset")


@pytest.fixture
def pipelines():
    made = []

    def make(stages: Stages, **kwargs) -> tuple[LivePipeline, list[threading.Thread]]:
        threads: list[threading.Thread] = []

        def spawn(target, name):
            threads.append(threading.Thread(target=target, name=name, daemon=True))
            threads[-1].start()

        pipeline = LivePipeline(stages.prepare, stages.track, stages.deliver, stages.reset, **kwargs)
        pipeline.start(spawn)
        made.append((pipeline, stages, threads))
        return pipeline, threads

    yield make
    for pipeline, stages, threads in made:
        stages.release.set()
        pipeline.stop()
        for thread in threads:
            thread.join(TIMEOUT_S)
            assert not thread.is_alive(), f"{thread.name} did not stop"


def busy_with_frame_0(pipelines, **kwargs) -> tuple[Stages, LivePipeline]:
    """A pipeline whose track stage holds frame 0 until ``stages.release`` is set."""
    stages = Stages()
    pipeline, _ = pipelines(stages, **kwargs)
    pipeline.submit(0)
    assert stages.entered.wait(TIMEOUT_S)
    return stages, pipeline


def test_newest_only_tracks_the_newest_frame_after_a_busy_one(pipelines):
    stages, pipeline = busy_with_frame_0(pipelines, newest_only=True, max_backlog=1)
    for frame in range(1, 6):
        assert not pipeline.submit(frame)  # never an overflow: the newest replaces a waiting frame
    # No track time known yet: nothing is prepared while frame 0 tracks, the newest waits.
    assert pipeline.waiting() == (1, 0) and pipeline.counters["dropped_busy"] == 4
    stages.release.set()
    wait_for(lambda: len(stages.delivered) == 2, "frames 0 and 5")
    assert stages.delivered == [(0, "pose 0"), (5, "pose 5")]
    assert stages.prepared == [0, 5] and pipeline.counters["dropped_busy"] == 4


def test_newest_only_replaces_a_prepared_frame_that_waits(pipelines):
    """With short tracking measured, every frame is prepared at once; a newer prepared frame
    replaces one still waiting for the busy track stage."""
    stages = Stages(hold=2, prepare_s=0.005)  # tracking (frames 0, 1) far shorter than 4 prepare times
    pipeline, _ = pipelines(stages, newest_only=True, max_backlog=1)
    for frame in (0, 1):
        pipeline.submit(frame)
        wait_for(lambda f=frame: (f, f"pose {f}") in stages.delivered, f"frame {frame}")
    pipeline.submit(2)
    assert stages.entered.wait(TIMEOUT_S)
    pipeline.submit(3)
    wait_for(lambda: 3 in stages.prepared, "frame 3 prepared while 2 tracks")
    pipeline.submit(4)
    wait_for(lambda: 4 in stages.prepared, "frame 4 prepared while 2 tracks")
    assert pipeline.waiting() == (0, 1) and pipeline.counters["dropped_busy"] == 1  # 3 replaced by 4
    stages.release.set()
    wait_for(lambda: len(stages.delivered) == 4, "frame 4 tracked")
    assert [frame for frame, _ in stages.delivered] == [0, 1, 2, 4]


def test_in_order_keeps_every_frame_until_the_backlog_overflows(pipelines):
    stages, pipeline = busy_with_frame_0(pipelines, newest_only=False, max_backlog=2)
    pipeline.submit(1)
    pipeline.submit(2)
    # Frame 1 prepared and waiting; the prepare stage holds 2 until the track stage is free.
    wait_for(lambda: stages.prepared == [0, 1, 2], "frames 1 and 2 prepared")
    assert [pipeline.submit(frame) for frame in (3, 4, 5)] == [False, False, True]  # 3 dropped: the oldest
    assert pipeline.waiting() == (2, 1) and pipeline.counters["dropped_busy"] == 1
    stages.release.set()
    wait_for(lambda: len(stages.delivered) == 5, "every kept frame")
    assert [frame for frame, _ in stages.delivered] == [0, 1, 2, 4, 5]


def test_reset_drops_waiting_and_overtaken_frames_and_resets_before_the_next(pipelines):
    stages, pipeline = busy_with_frame_0(pipelines, newest_only=False, max_backlog=5)
    pipeline.submit(1)
    wait_for(lambda: pipeline.waiting() == (0, 1), "frame 1 prepared")
    pipeline.reset()  # frame 1 waits (dropped at once), frame 0 is overtaken while it tracks
    assert pipeline.waiting() == (0, 0) and pipeline.counters["dropped_reset"] == 1
    pipeline.submit(2)
    stages.release.set()
    wait_for(lambda: len(stages.delivered) == 1, "frame 2")
    assert stages.delivered == [(2, "pose 2")]  # frame 0's result belonged to the old trajectory
    assert stages.events == ["track 0", "reset", "track 2"]
    assert pipeline.counters["dropped_reset"] == 2 and pipeline.counters["dropped_busy"] == 0


def test_drop_waiting_says_how_many_frames_it_dropped(pipelines):
    stages, pipeline = busy_with_frame_0(pipelines, newest_only=False, max_backlog=5)
    for frame in (1, 2, 3):
        pipeline.submit(frame)
    wait_for(lambda: stages.prepared[-1:] == [2], "frame 2 held by the prepare stage")
    assert pipeline.drop_waiting() == 2  # 1 prepared, 3 pending; 2 is in the prepare stage's hands
    stages.release.set()
    wait_for(lambda: len(stages.delivered) == 2, "frames 0 and 2")
    assert [frame for frame, _ in stages.delivered] == [0, 2]


def test_a_failing_or_rejected_frame_is_logged_and_the_next_goes_through(pipelines, caplog):
    stages = Stages(hold=None, fail_prepare=[1], fail_track=[2], reject=[3])
    counters = Counter({"dropped_busy": 0, "dropped_reset": 0})
    pipeline, _ = pipelines(stages, newest_only=False, max_backlog=10, counters=counters)
    with caplog.at_level(logging.ERROR, logger="hero_slam_core.live_pipeline"):
        for frame in range(5):
            pipeline.submit(frame)
        wait_for(lambda: len(stages.delivered) == 2, "frames 0 and 4")
    assert [frame for frame, _ in stages.delivered] == [0, 4]
    failures = [r.getMessage() for r in caplog.records]
    assert failures == ["preparing a frame failed", "tracking failed"], failures
    assert [str(r.exc_info[1]) for r in caplog.records] == ["cannot prepare 1", "cannot track 2"]
    assert pipeline.counters is counters  # a node's own counters receive the drops


def test_a_guard_that_says_stop_ends_the_stage(pipelines):
    stages = Stages(hold=None, fail_track=[1])
    guarded: list[str] = []

    def guard(stage, step):
        try:
            step()
        except RuntimeError:
            guarded.append(stage)
            return False
        return True

    pipeline, threads = pipelines(stages, newest_only=False, max_backlog=10, guard=guard)
    for frame in range(3):
        pipeline.submit(frame)
    wait_for(lambda: not threads[1].is_alive(), "the track stage to end")
    assert guarded == ["tracking"] and stages.delivered == [(0, "pose 0")]


def test_max_backlog_must_be_positive():
    stages = Stages()
    with pytest.raises(ValueError, match="max_backlog must be at least 1"):
        LivePipeline(stages.prepare, stages.track, stages.deliver, stages.reset, newest_only=False, max_backlog=0)


def test_prepare_delay_pipelines_short_tracking_and_prepares_just_in_time_for_long():
    now = 100.0
    assert prepare_delay(now, None, [], [], slot_full=False) == 0.0  # the track stage is idle
    assert prepare_delay(now, now - 1.0, [], [], slot_full=False) is None  # first frame: unknown length
    short, long, prep = [0.045] * 8, [0.2] * 8, [0.02] * 8
    # feature_metric-like (2-3 prepare times): every frame at once, a newer one replacing a prepared one
    assert prepare_delay(now, now - 0.01, short, prep, slot_full=True) == 0.0
    # slam-like (10 prepare times): from start + short track - long prepare, one per tracked frame
    assert prepare_delay(now, now - 0.05, long, prep, slot_full=False) == pytest.approx(0.2 - 0.02 - 0.05)
    assert prepare_delay(now, now - 0.5, long, prep, slot_full=False) == 0.0  # overdue
    assert prepare_delay(now, now - 0.5, long, prep, slot_full=True) is None  # already prepared
    spread = [0.1, 0.2, 0.3, 0.4]  # the 25th percentile of track times, the 75th of prepare times
    assert prepare_delay(now, now, spread, [0.01, 0.02, 0.03, 0.05], slot_full=False) == pytest.approx(0.175 - 0.035)
    assert prepare_delay(now, now, [0.3], [0.02], slot_full=False) == pytest.approx(0.28)  # one of each so far


def test_starting_the_stages_keeps_opencv_on_the_calling_threads(pipelines):
    import cv2

    cv2.setNumThreads(2)
    pipelines(Stages(hold=None), newest_only=True, max_backlog=1, opencv_on_callers=False)
    assert cv2.getNumThreads() == 2  # as asked (the slam executable)
    pipelines(Stages(hold=None), newest_only=True, max_backlog=1)
    assert cv2.getNumThreads() == 1  # the two stages keep the cores busy: no OpenCV pool beside them
