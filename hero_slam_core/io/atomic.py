"""Crash-safe file writes: readers never see a half-written output file.

A run that is interrupted (Ctrl-C, a killed ROS node, a full disk) must leave either the old
file or the complete new one, because users feed these files straight to evo or MeshLab.
Everything is written to a temporary file in the target's folder (so the final rename stays
on one filesystem), flushed to disk, then moved into place with :func:`os.replace`.
"""

from __future__ import annotations

import json
import os
import secrets
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ..errors import UserError


def make_folder(folder: str | os.PathLike) -> Path:
    """``folder`` with its missing parents; a :class:`UserError` naming it when that is impossible
    (a file in the way, no permission), so the user reads a sentence, not a traceback."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create the output folder {folder}: {exc.strerror or exc}") from None
    return folder


@contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it replaces ``path`` atomically.

    The temporary name keeps the target's suffix so that writers which infer the format from
    the file name (trimesh, matplotlib) still work. On an exception the temporary file is
    removed and ``path`` is left untouched.
    """
    target = Path(path)
    make_folder(target.parent)
    tmp = target.with_name(f".{target.stem}.{secrets.token_hex(4)}.tmp{target.suffix}")
    # Create it ourselves (mode 0o666 minus umask), so the final file gets normal permissions.
    os.close(os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_directory(target.parent)


def _fsync_directory(folder: Path) -> None:
    """Persist the rename itself; best effort because not every platform allows it."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_text_atomic(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_write(path) as tmp:
        tmp.write_text(text, encoding=encoding)


def _json_default(value: Any) -> Any:
    """Let numpy scalars/arrays and paths appear in result dictionaries."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"cannot write {type(value).__name__} as JSON")


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int = 2) -> None:
    """Write ``obj`` as JSON (numpy values allowed) to ``path`` atomically."""
    write_text_atomic(path, json.dumps(obj, indent=indent, default=_json_default) + "\n")
