"""Processes run as from a terminal (a pty of their own), for what happens when it hangs up."""

from __future__ import annotations

import fcntl
import os
import re
import select
import struct
import subprocess
import sys
import termios
import time


def start_in_terminal(command: list[str], ignore_hangup: bool = False, **kwargs) -> tuple[subprocess.Popen, int]:
    """``command`` as a terminal runs it: in a session of its own whose controlling terminal is a
    new pty; closing the returned master end hangs that terminal up (SIGHUP to the session, as
    when a terminal window closes or an ssh connection drops). ``ignore_hangup``: started with
    SIGHUP ignored, as ``nohup`` does; otherwise with its default action, whatever the test run
    inherited (a suite started under ``nohup`` from a script passes SIGHUP on ignored)."""
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 0, 0))  # a terminal's size (tqdm asks)
    wrapper = ("import fcntl, os, signal, sys, termios; fcntl.ioctl(0, termios.TIOCSCTTY, 0); "
               f"signal.signal(signal.SIGHUP, signal.{'SIG_IGN' if ignore_hangup else 'SIG_DFL'}); "
               "os.execvp(sys.argv[1], sys.argv[1:])")
    try:
        process = subprocess.Popen([sys.executable, "-c", wrapper, *command], stdin=slave, stdout=slave, stderr=slave,
                                   start_new_session=True, **kwargs)
    finally:
        os.close(slave)
    return process, master


def read_terminal_until(master: int, pattern: str, limit_s: float = 90.0) -> str:
    """What the terminal ``master`` shows until it matches the regular expression ``pattern``."""
    seen, deadline = "", time.monotonic() + limit_s
    while not re.search(pattern, seen):
        remaining = deadline - time.monotonic()
        assert remaining > 0, f"no {pattern!r} within {limit_s} s: {seen}"
        if select.select([master], [], [], remaining)[0]:
            try:
                chunk = os.read(master, 4096)
            except OSError:  # the other end closed: the process ended
                chunk = b""
            assert chunk, f"it ended before {pattern!r}: {seen}"
            seen += chunk.decode(errors="replace")
    return seen


def hang_up_after(master: int, pattern: str) -> str:
    """Wait for ``pattern`` on the terminal ``master`` (see read_terminal_until), then hang the
    terminal up (its master end closed, also when the wait failed); what it showed."""
    try:
        return read_terminal_until(master, pattern)
    finally:
        os.close(master)
