"""A process that gives way to others on the same CPU (the mapper beside a tracker).

Niceness orders threads only against the others of their scheduling group, and Linux weighs the
groups alike. Where the cpu controller of cgroup v2 is on for the process's cgroup (a systemd
scope per terminal or login, when delegated so far down), that cgroup is the group; otherwise,
with autogroup scheduling (``/proc/sys/kernel/sched_autogroup_enabled``, on by default in desktop
and Ubuntu kernels), each session, a terminal or an ssh login, is one: a niceness-19 busy loop
started from a second terminal took a whole core of two beside two niceness-0 ones, and 0.5 % of
the CPU in their session. So where the mapper's group holds no other work (only the processes
that wait for it: its shell, ``ros2 run``), the whole group gives way too, until the mapper exits;
where it shares the group (a launch file starting tracker and mapper), niceness already orders
them and the group is left alone.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from hero_slam_core.errors import UserError
from hero_slam_core.io.atomic import write_json_atomic

_PROC = Path("/proc")
_AUTOGROUP_SWITCH = _PROC / "sys/kernel/sched_autogroup_enabled"


def lower_cpu_priority(niceness: int) -> bool:
    """Raise every thread of this process to at least ``niceness`` (never lower: that needs
    privileges); whether any changed. On Linux niceness belongs to each thread (DDS and the
    workers already run) and a new thread inherits its creator's. Where the platform has no
    niceness (Windows) or a sandbox refuses it, nothing changes."""
    if not hasattr(os, "setpriority"):
        return False
    tasks = _PROC / "self/task"
    threads = [int(t) for t in os.listdir(tasks)] if tasks.is_dir() else [0]  # 0: the process elsewhere
    changed = False
    for thread in threads:
        try:
            if os.getpriority(os.PRIO_PROCESS, thread) < niceness:
                os.setpriority(os.PRIO_PROCESS, thread, niceness)
                changed = True
        except (ProcessLookupError, PermissionError):  # a thread that ended meanwhile; a sandbox's refusal
            continue
    return changed


@dataclass
class SessionPriority:
    """What :func:`lower_session_priority` found and did: ``group`` names the scheduling group
    ("/autogroup-8", "cgroup /user.slice/user-1000.slice/session-3.scope"), ``control`` is the file
    holding its niceness, ``others`` the pids in it besides this process and its ancestors (then
    left alone), ``refused`` why the kernel would not take the new niceness; the niceness it had
    and has; ``left_by`` (pid, niceness) when a mapper killed before had left the group at that
    niceness (``before`` is then the niceness given back)."""

    group: str
    control: Path
    before: int
    now: int
    others: tuple[int, ...] = ()
    refused: str = ""
    left_by: tuple[int, int] | None = None

    @property
    def changed(self) -> bool:
        return self.now != self.before

    def restore(self) -> None:
        """Give the group back the niceness it had (on exit). A process killed outright cannot:
        the record it left lets the next mapper in the group give it back."""
        if self.changed and _read_nice(self.control) == self.now:
            try:
                self.control.write_text(str(self.before))
            except OSError:  # lowering niceness again may need privileges the process lacks (RLIMIT_NICE)
                return
        _record_path(self.group).unlink(missing_ok=True)


def lower_session_priority(niceness: int) -> SessionPriority | None:
    """Raise this process's scheduling group (see the module docstring) to at least ``niceness``
    when every other process in it is an ancestor of this one, and record that until
    :meth:`SessionPriority.restore`. A group that a killed mapper's record shows raised is given
    its niceness back first. None where the group is not one of a session's (autogroups off, the
    root autogroup, a cgroup-v1 cpu group: niceness alone orders the processes there) or the
    niceness is already there (nothing to say)."""
    group = _scheduling_group()
    if group is None:
        return None
    name, control, members = group
    before = _read_nice(control)
    if before is None:
        return None
    left_by = _give_back_leftover(name, control, before)
    if left_by is not None:
        before = _read_nice(control)
        if before is None:
            return None
    if before >= niceness:
        return SessionPriority(name, control, before, before, left_by=left_by) if left_by else None
    ancestors = _ancestors(os.getpid())
    others = tuple(sorted(pid for pid in members() if pid != os.getpid() and pid not in ancestors))
    if others:
        return SessionPriority(name, control, before, before, others, left_by=left_by)
    # The record goes first: a mapper killed between the two leaves a record the next one sees
    # does not hold (the group not at its niceness), never a raised group without a record.
    record = {"boot": _boot_id(), "pid": os.getpid(), "before": before, "now": niceness}
    _write_record(name, record)
    try:
        control.write_text(str(niceness))
    except OSError as exc:  # a sandbox's refusal; a cgroup of another owner (an ssh login's scope)
        _record_path(name).unlink(missing_ok=True)
        return SessionPriority(name, control, before, before, refused=exc.strerror or str(exc), left_by=left_by)
    after = _read_nice(control)
    found = SessionPriority(name, control, before, after if after is not None else before, left_by=left_by)
    if not found.changed:
        _record_path(name).unlink(missing_ok=True)
    elif found.now != niceness:  # the kernel took another value (a limit)
        _write_record(name, {**record, "now": found.now})
    return found


def _record_path(group: str) -> Path:
    """Where a raised group's record lives: the user's runtime folder (a tmpfs that ends with the
    login), else the temporary folder; a boot id inside tells records of an earlier boot."""
    folder = Path(os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir()) / "hero_slam"
    return folder / f"session-priority-{re.sub(r'[^A-Za-z0-9]+', '-', group).strip('-')}.json"


def _write_record(group: str, record: dict) -> None:
    path = _record_path(group)
    try:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        write_json_atomic(path, record)
    except (OSError, UserError):  # no writable folder: a killed mapper's raise then stays until the session ends
        pass


def _give_back_leftover(group: str, control: Path, current: int) -> tuple[int, int] | None:
    """Where the group's record names a mapper of this boot that no longer runs and the group is
    still at the niceness it set, write back the niceness it had found; (its pid, the niceness
    it had left) when given back. A record that does not hold any more (the niceness changed since, another
    boot) is removed."""
    path = _record_path(group)
    try:
        record = json.loads(path.read_text())
        pid, before, now, boot = int(record["pid"]), int(record["before"]), int(record["now"]), record["boot"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if _running(pid) and boot == _boot_id():
        return None  # that mapper runs (in this group it counts among the others)
    path.unlink(missing_ok=True)
    if boot != _boot_id() or current != now:
        return None
    try:
        control.write_text(str(before))
    except OSError:
        return None
    return pid, now


def _running(pid: int) -> bool:
    return (_PROC / str(pid)).is_dir()


def _boot_id() -> str:
    try:
        return (_PROC / "sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


def _scheduling_group() -> tuple[str, Path, Callable[[], list[int]]] | None:
    """This process's scheduling group: its name, the file holding its niceness, and a reader of
    its member pids."""
    cgroups = _cgroup_paths()
    if cgroups.get("cpu", "/") != "/":  # a cgroup-v1 cpu group (a container's): not a session's
        return None
    cgroup = _cpu_cgroup_v2(cgroups[""]) if "" in cgroups else None
    if cgroup is not None:  # autogroups apply only to processes in the cpu controller's root group
        directory, name = cgroup
        return f"cgroup {name}", directory / "cpu.weight.nice", lambda: _cgroup_members(directory)
    if not _autogroup_scheduling():
        return None
    found = _autogroup(_PROC / "self")
    if found is None:  # the root autogroup (init's session: a service's, a CI runner's)
        return None
    return found[0], _PROC / "self/autogroup", lambda: _members(found[0])


def _cgroup_paths() -> dict[str, str]:
    """This process's cgroup for each controller, "" naming cgroup v2's ("0::/user.slice/...")."""
    try:
        lines = (_PROC / "self/cgroup").read_text().splitlines()
    except OSError:
        return {}
    paths = {}
    for line in lines:
        _, controllers, path = (line.split(":", 2) + ["", ""])[:3]
        for controller in controllers.split(","):
            paths[controller] = path
    return paths


def _cpu_cgroup_v2(path: str) -> tuple[Path, str] | None:
    """The cgroup-v2 group whose share of the CPU this process's threads get (its directory and
    path): the deepest of the process's cgroup and its ancestors with a ``cpu.weight`` (the cpu
    controller's files appear only where it is on); None where that is the root group."""
    mount = _cgroup2_mount()
    if mount is None:
        return None
    point, root = mount
    root = root.rstrip("/")
    if path != root and not path.startswith(root + "/"):
        return None
    parts = [part for part in path[len(root):].split("/") if part]
    for depth in range(len(parts), -1, -1):
        directory = point.joinpath(*parts[:depth])
        if (directory / "cpu.weight").is_file():
            return directory, "/".join([root, *parts[:depth]]) or "/"
    return None


def _cgroup2_mount() -> tuple[Path, str] | None:
    """Where cgroup v2 is mounted and which of its cgroups that mount's root is (/proc/self/mountinfo)."""
    try:
        lines = (_PROC / "self/mountinfo").read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        mount, _, filesystem = line.partition(" - ")
        fields = mount.split()
        if filesystem.split()[:1] == ["cgroup2"] and len(fields) >= 5:
            return Path(fields[4]), fields[3]
    return None


def _cgroup_members(directory: Path) -> list[int]:
    """The pids in a cgroup and the cgroups below it (which share its part of the CPU)."""
    pids = []
    for procs in directory.rglob("cgroup.procs"):
        try:
            pids += [int(pid) for pid in procs.read_text().split()]
        except (OSError, ValueError):  # removed meanwhile
            continue
    return pids


def _read_nice(control: Path) -> int | None:
    """The niceness in ``control``: "/autogroup-8 nice 0" or a cgroup's "0"."""
    try:
        return int(control.read_text().split()[-1])
    except (OSError, ValueError, IndexError):  # gone, unreadable, or the root autogroup's empty file
        return None
def _autogroup_scheduling() -> bool:
    try:
        return _AUTOGROUP_SWITCH.read_text().strip() == "1"
    except OSError:  # not Linux, or a kernel without autogroups
        return False


def _autogroup(process: Path) -> tuple[str, int] | None:
    """The autogroup of ``process`` (a /proc entry) and its niceness: "/autogroup-8 nice 0"."""
    try:
        name, _, nice = (process / "autogroup").read_text().split()
        return name, int(nice)
    except (OSError, ValueError):  # ended meanwhile, or not readable
        return None


def _parent(pid: int) -> int:
    try:
        stat = (_PROC / str(pid) / "stat").read_text()
    except OSError:
        return 0
    return int(stat.rsplit(")", 1)[1].split()[1])  # after the command name, which may hold spaces


def _ancestors(pid: int) -> set[int]:
    found: set[int] = set()
    parent = _parent(pid)
    while parent > 0 and parent not in found:
        found.add(parent)
        parent = _parent(parent)
    return found


def _members(group: str) -> list[int]:
    pids = [int(entry.name) for entry in _PROC.iterdir() if entry.name.isdigit()]
    return [pid for pid in pids if (_autogroup(_PROC / str(pid)) or ("",))[0] == group]

