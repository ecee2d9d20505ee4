"""Atomic file writes: a crash or a full disk leaves the old file or the new one, never a
torn one.

The content goes to a temporary file in the target's directory, is flushed and fsync'ed,
then renamed over the target (``os.replace`` is atomic on POSIX) and the directory entry
is fsync'ed too. ``check_writable`` tells a long run up front that its output cannot be
written, instead of after the work is done.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any


def atomic_write(path: str | Path, write: Callable[[IO[Any]], None], *,
                 binary: bool = False) -> Path:
    """Write ``path`` atomically with ``write(fh)`` (text UTF-8 with \\n, or binary);
    the directory is created if needed. Returns the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    try:
        mode = "wb" if binary else "w"
        kw = {} if binary else {"encoding": "utf-8", "newline": "\n"}
        with os.fdopen(fd, mode, **kw) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    dfd = os.open(p.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)
    return p


def atomic_write_text(path: str | Path, text: str) -> Path:
    """``atomic_write`` of one string."""
    return atomic_write(path, lambda fh: fh.write(text))


def check_writable(path: str | Path, what: str = "output") -> None:
    """OSError naming ``path`` unless a file can be created next to it (its directory
    exists or can be made, and is writable): checked before a long run, not after it."""
    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(f"{what} {p}: is a directory")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".probe")
    except OSError as err:
        raise OSError(f"{what} {p}: cannot be written ({err.strerror or err})") from None
    os.close(fd)
    os.unlink(tmp)
