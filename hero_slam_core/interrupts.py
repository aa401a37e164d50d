"""SIGTERM handled as Ctrl-C by the command line's long jobs.

``timeout``, a job scheduler's time limit, ``docker stop`` and a plain ``kill`` send SIGTERM,
whose default action ends the process on the spot: a run would lose the outputs Ctrl-C writes,
a conversion would leave its partial folder behind. Inside :func:`terminate_as_interrupt`
SIGTERM raises KeyboardInterrupt instead, so both go the Ctrl-C way.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from typing import Iterator


@contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt until the block ends (the previous handler is restored:
    a second signal while outputs are written ends the process). Only the main thread may set
    handlers: elsewhere (a library user's thread) they stay as they are."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
