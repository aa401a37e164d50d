"""SIGTERM and SIGHUP handled as Ctrl-C by long jobs and the ROS executables.

``timeout``, a job scheduler's time limit, ``docker stop`` and a plain ``kill`` send SIGTERM, a
terminal that closes or an ssh connection that drops sends SIGHUP; the default action of both
ends the process on the spot: a run would lose the outputs Ctrl-C writes, a conversion would
leave its partial folder behind, a mapper its map. Here they raise KeyboardInterrupt instead,
so all go the Ctrl-C way. A SIGHUP the process was started to ignore (``nohup``) stays ignored.
After a hangup the terminal is gone and every write to it fails (EIO), which would end the
shutdown at its first log line: standard output and error are pointed at /dev/null where they
were that terminal (a log file they were redirected to keeps its lines).
"""

from __future__ import annotations

import errno
import os
import signal
import threading
from collections.abc import Callable
from contextlib import contextmanager
from typing import Iterator

_HANGUP = getattr(signal, "SIGHUP", None)  # not on Windows


def _interrupt(signum, frame):
    if signum == _HANGUP:
        quiet_dead_terminal()
    raise KeyboardInterrupt(f"signal {signum}")


def quiet_dead_terminal() -> None:
    """Point standard output and error at /dev/null where they are a terminal that hung up (a
    write there fails with EIO, even an empty one; on a live terminal, a pipe or a file it
    succeeds, and those stay)."""
    for fd in (1, 2):
        try:
            os.write(fd, b"")
        except OSError as exc:
            if exc.errno != errno.EIO:
                continue
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, fd)
            os.close(devnull)


def hang_up_as_interrupt() -> Callable | int | None:
    """(main thread) From now on SIGHUP raises KeyboardInterrupt, unless it is ignored (started
    under ``nohup``) or the platform has none; returns the handler it replaced (None: unchanged)."""
    if _HANGUP is None or signal.getsignal(_HANGUP) == signal.SIG_IGN:
        return None
    return signal.signal(_HANGUP, _interrupt)


@contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """SIGTERM and SIGHUP raise KeyboardInterrupt until the block ends (the previous handlers
    are restored: a second signal while outputs are written ends the process). Only the main
    thread may set handlers: elsewhere (a library user's thread) they stay as they are."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _interrupt)
    hangup = hang_up_as_interrupt()
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
        if hangup is not None:
            signal.signal(_HANGUP, hangup)


@contextmanager
def interrupts_deferred(second_raises: bool = False) -> Iterator[list[int]]:
    """(main thread) A Ctrl-C or hangup while the block runs is noted and raised as
    KeyboardInterrupt once it ends, so what the block builds is complete and can be shut down.
    Blocking the signals on this thread would not do: the kernel hands a process's signal to
    any thread that does not block it (torch's, rclpy's), and Python raises it here all the same.
    The block gets the list of signals noted so far, to end itself early by; with
    ``second_raises`` a second signal raises at once (a block stuck in a long step)."""
    noted: list[int] = []

    def note(signum, frame):
        if signum == _HANGUP:
            quiet_dead_terminal()
        if noted and second_raises:
            raise KeyboardInterrupt(f"signal {signum}")
        noted.append(signum)

    signals = [signal.SIGINT] + ([_HANGUP] if _HANGUP is not None else [])
    previous = {}
    for signum in signals:
        if signal.getsignal(signum) != signal.SIG_IGN:
            previous[signum] = signal.signal(signum, note)
    try:
        yield noted
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if noted:
        raise KeyboardInterrupt(f"signal {noted[0]}")
