"""The session-priority decisions on /proc and cgroup trees the test writes: each case the kernel
can show, whatever this machine's sessions look like (a CI runner's process sits in the root
autogroup; this machine has no cgroup-v2 cpu controller). An autogroup's niceness reads back in
the kernel's own format, so raising and giving back an autogroup is tested on the real kernel
(test_mapper_node.py); a cgroup's cpu.weight.nice reads back as written, so here."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from hero_slam_ros import cpu_priority
from hero_slam_ros.cpu_priority import lower_session_priority

PARENT = 4242  # the shell that waits for the mapper
SCOPE = "user.slice/user-1000.slice/session-3.scope"
BOOT = "0f3e6a52-0000-4000-8000-000000000001"
KILLED = 999_999  # a mapper's pid that no longer runs


def write_proc(root: Path, groups: dict[int, str], autogroups_on: bool = True, cgroup: str = "") -> None:
    """A /proc with this process (child of PARENT), PARENT (child of init) and any others, each in the
    autogroup named in ``groups`` ("" for the root group, whose file the kernel leaves empty);
    ``cgroup``: the process's /proc/self/cgroup, with cgroup v2 mounted at ``root / "cgroup"``."""
    (root / "sys/kernel").mkdir(parents=True)
    (root / "sys/kernel/sched_autogroup_enabled").write_text("1\n" if autogroups_on else "0\n")
    (root / "sys/kernel/random").mkdir()
    (root / "sys/kernel/random/boot_id").write_text(f"{BOOT}\n")
    parents = {os.getpid(): PARENT, PARENT: 1}
    for pid, group in groups.items():
        (root / str(pid)).mkdir()
        (root / str(pid) / "stat").write_text(f"{pid} (some name) S {parents.get(pid, 1)} {pid} {pid} 0\n")
        (root / str(pid) / "autogroup").write_text(f"{group}\n" if group else "")
    (root / "self").symlink_to(str(os.getpid()))
    if cgroup:
        (root / "self/cgroup").write_text(cgroup)
        (root / "self/mountinfo").write_text(
            f"25 30 0:23 / /dev/shm rw,nosuid,nodev shared:4 - tmpfs tmpfs rw,inode64\n"
            f"26 30 0:24 / {root / 'cgroup'} rw,nosuid,nodev,noexec,relatime shared:9 - cgroup2 cgroup2 rw\n")


def write_cgroup(root: Path, path: str, pids: list[int], cpu: bool, nice: int = 0) -> Path:
    """A cgroup-v2 directory holding ``pids``; with the cpu controller's files where ``cpu``."""
    directory = root / "cgroup" / path
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "cgroup.procs").write_text("".join(f"{pid}\n" for pid in pids))
    if cpu:
        (directory / "cpu.weight").write_text("100\n")
        (directory / "cpu.weight.nice").write_text(f"{nice}\n")
    return directory


@pytest.fixture
def proc(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "run"))
    monkeypatch.setattr(cpu_priority, "_PROC", tmp_path)
    monkeypatch.setattr(cpu_priority, "_AUTOGROUP_SWITCH", tmp_path / "sys/kernel/sched_autogroup_enabled")
    return tmp_path


def test_a_session_holding_another_process_is_left_alone(proc):
    write_proc(proc, {os.getpid(): "/autogroup-8 nice 0", PARENT: "/autogroup-8 nice 0", 77: "/autogroup-8 nice 0"})
    found = lower_session_priority(10)
    assert found is not None and not found.changed and found.others == (77,)
    assert (proc / "self/autogroup").read_text() == "/autogroup-8 nice 0\n"


@pytest.mark.parametrize("case", ["root group", "autogroups off", "already nicer", "cgroup-v1 cpu group"])
def test_nothing_to_do_says_nothing_and_writes_nothing(proc, case):
    group = {"root group": "", "already nicer": "/autogroup-8 nice 12"}.get(case, "/autogroup-8 nice 0")
    cgroup = "4:cpu,cpuacct:/docker/0123abcd\n0::/\n" if case == "cgroup-v1 cpu group" else ""
    write_proc(proc, {os.getpid(): group, PARENT: group}, autogroups_on=case != "autogroups off", cgroup=cgroup)
    assert lower_session_priority(10) is None
    assert (proc / "self/autogroup").read_text() == (f"{group}\n" if group else "")


def test_a_cgroup_with_the_cpu_controller_is_the_group_raised_and_given_back(proc):
    """A terminal's scope with cgroup v2's cpu controller on: Linux schedules by cgroup there and
    ignores autogroups, so the scope's cpu.weight.nice is raised, not the autogroup."""
    write_proc(proc, {os.getpid(): "/autogroup-8 nice 0", PARENT: "/autogroup-8 nice 0", 77: "/autogroup-9 nice 0"},
               cgroup=f"0::/{SCOPE}\n")
    write_cgroup(proc, "user.slice", [], cpu=True)
    scope = write_cgroup(proc, SCOPE, [os.getpid(), PARENT], cpu=True, nice=2)
    write_cgroup(proc, "user.slice/user-1000.slice/session-4.scope", [77], cpu=True)  # another terminal
    found = lower_session_priority(10)
    assert found is not None and found.changed
    assert (found.group, found.before, found.now, found.others) == (f"cgroup /{SCOPE}", 2, 10, ())
    assert (scope / "cpu.weight.nice").read_text() == "10"
    assert (proc / "self/autogroup").read_text() == "/autogroup-8 nice 0\n"
    assert json.loads(record(proc).read_text()) == {"boot": BOOT, "pid": os.getpid(), "before": 2, "now": 10}
    found.restore()
    assert (scope / "cpu.weight.nice").read_text() == "2"
    assert not record(proc).exists()


def record(proc: Path) -> Path:
    return proc / "run/hero_slam/session-priority-cgroup-user-slice-user-1000-slice-session-3-scope.json"


def killed_mappers_scope(proc: Path, others: list[int], nice: int, record_of: dict) -> Path:
    """This process's scope at ``nice``, with a record of an earlier mapper's raise."""
    write_proc(proc, {os.getpid(): "/autogroup-8 nice 0", PARENT: "/autogroup-8 nice 0",
                      **{pid: "/autogroup-8 nice 0" for pid in others}}, cgroup=f"0::/{SCOPE}\n")
    scope = write_cgroup(proc, SCOPE, [os.getpid(), PARENT, *others], cpu=True, nice=nice)
    record(proc).parent.mkdir(parents=True)
    record(proc).write_text(json.dumps({"boot": BOOT, "pid": KILLED, "before": 2, "now": 10, **record_of}))
    return scope


@pytest.mark.parametrize("others", [[], [77]])
def test_a_group_a_killed_mapper_left_raised_gets_its_niceness_back(proc, others):
    """The record of a mapper that no longer runs, the group still at its niceness: given back
    first; then raised again where the mapper is alone in it (and given back on exit), left where not."""
    scope = killed_mappers_scope(proc, others, nice=10, record_of={})
    found = lower_session_priority(10)
    assert found is not None and found.left_by == (KILLED, 10) and found.before == 2
    if others:
        assert found.others == (77,) and not found.changed and (scope / "cpu.weight.nice").read_text() == "2"
        assert not record(proc).exists()
    else:
        assert found.now == 10 and json.loads(record(proc).read_text())["pid"] == os.getpid()
        found.restore()
        assert (scope / "cpu.weight.nice").read_text() == "2" and not record(proc).exists()


@pytest.mark.parametrize("case", ["changed since", "another boot", "still running"])
def test_a_record_that_does_not_hold_gives_nothing_back(proc, case):
    nice, record_of = {"changed since": (5, {}), "another boot": (10, {"boot": "an earlier boot"}),
                       "still running": (10, {"pid": PARENT})}[case]
    scope = killed_mappers_scope(proc, [], nice=nice, record_of=record_of)
    found = lower_session_priority(3)  # below the niceness found: nothing to raise
    assert found is None and (scope / "cpu.weight.nice").read_text() == f"{nice}\n"
    assert record(proc).exists() == (case == "still running")  # a running mapper's record stays


def test_the_cpu_controller_stopping_above_the_scope_makes_that_cgroup_the_group(proc):
    """The cpu controller on only down to user.slice (the scopes below have no cpu files): every
    terminal's processes share user.slice's part, the niceness orders them, nothing is written."""
    write_proc(proc, {os.getpid(): "/autogroup-8 nice 0", PARENT: "/autogroup-8 nice 0"}, cgroup=f"0::/{SCOPE}\n")
    slice_ = write_cgroup(proc, "user.slice", [], cpu=True)
    write_cgroup(proc, SCOPE, [os.getpid(), PARENT], cpu=False)
    write_cgroup(proc, "user.slice/user-1000.slice/session-4.scope", [77, 78], cpu=False)
    found = lower_session_priority(10)
    assert found is not None and (found.group, found.others, found.changed) == ("cgroup /user.slice", (77, 78), False)
    assert (slice_ / "cpu.weight.nice").read_text() == "0\n"


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="the refusing file is Linux's /proc/self/stat")
def test_a_cgroup_that_refuses_the_niceness_is_reported_and_kept(proc):
    """An ssh login's scope belongs to root: the write fails, the mapper names why, nothing to give back.
    The refusing file here: /proc/self/stat, which ends in a number (the exit code, 0) and takes no write."""
    write_proc(proc, {os.getpid(): "/autogroup-8 nice 0", PARENT: "/autogroup-8 nice 0"}, cgroup=f"0::/{SCOPE}\n")
    scope = write_cgroup(proc, SCOPE, [os.getpid(), PARENT], cpu=True)
    (scope / "cpu.weight.nice").unlink()
    (scope / "cpu.weight.nice").symlink_to("/proc/self/stat")
    found = lower_session_priority(10)
    assert found is not None and (found.before, found.now, found.changed) == (0, 0, False)
    assert found.refused == "Invalid argument"
    assert not record(proc).exists()  # written before the try, gone with it


def test_the_record_is_in_place_before_the_niceness_is_raised(proc, monkeypatch):
    """A mapper killed between the two steps must not leave a raised group without a record (the
    next mapper could not give it back): at the moment of the raise the record already names it."""
    write_proc(proc, {os.getpid(): "/autogroup-8 nice 0", PARENT: "/autogroup-8 nice 0"}, cgroup=f"0::/{SCOPE}\n")
    scope = write_cgroup(proc, SCOPE, [os.getpid(), PARENT], cpu=True, nice=2)
    seen_at_raise = []
    write_text = Path.write_text

    def watching(path, text, *args, **kwargs):
        if path == scope / "cpu.weight.nice":
            seen_at_raise.append(json.loads(record(proc).read_text()) if record(proc).exists() else None)
        return write_text(path, text, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", watching)
    found = lower_session_priority(10)
    assert found is not None and found.changed
    assert seen_at_raise == [{"boot": BOOT, "pid": os.getpid(), "before": 2, "now": 10}]
    # Killed just then: the next mapper (another pid, the group still at 2) finds the record does not hold.
    (scope / "cpu.weight.nice").write_text("2")
    record(proc).write_text(json.dumps({"boot": BOOT, "pid": KILLED, "before": 2, "now": 10}))
    assert lower_session_priority(2) is None and not record(proc).exists()


def test_no_cpu_controller_on_the_path_leaves_the_autogroup_in_charge(proc):
    """cgroup v2 mounted without the cpu controller (a hybrid layout, as on this machine): the
    autogroup decides, as without cgroups."""
    write_proc(proc, {os.getpid(): "/autogroup-8 nice 0", PARENT: "/autogroup-8 nice 0", 77: "/autogroup-8 nice 0"},
               cgroup=f"1:cpu:/\n0::/{SCOPE}\n")
    write_cgroup(proc, SCOPE, [os.getpid(), PARENT], cpu=False)
    found = lower_session_priority(10)
    assert found is not None and (found.group, found.others) == ("/autogroup-8", (77,))
