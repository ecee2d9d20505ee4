"""Atomic file writes: a crash or a full disk leaves the old file or the new one, never a
torn one.

The content goes to a temporary file in the target's directory, is flushed and fsync'ed,
then renamed over the target (``os.replace`` is atomic on POSIX) and the directory entry
is fsync'ed too. The new file gets the old one's permissions (a new one the umask's),
not the temporary file's 0600. A symbolic link is written through (its target is replaced,
the link stays); a target that is not a regular file (a device, a FIFO) is written to
directly, as a stream, never renamed over. A name of one of the process's open files
(``/dev/stdout``, ``/dev/stderr``, ``/dev/fd/N``, ``/proc/self/fd/N``: ``--json
/dev/stdout``) is written to that open file itself, whatever it is (a pipe, a terminal, a
file the shell opened with ``>>``), never resolved: resolving it named a pipe that does not
exist, or a redirected file that was then renamed over (``>>`` lost what it held).
``check_writable`` tells a long run up front that its output cannot be written, instead of
after the work is done.
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any


def _umask() -> int:
    """The process's umask, read without setting it (``os.umask`` can only swap it, which
    would open a window for other threads' files)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o022


def _mode_for(p: Path) -> int:
    """The permissions the written file gets: the existing file's, else 0666 less the
    umask (what ``open`` would have given it)."""
    try:
        return p.stat().st_mode & 0o7777
    except FileNotFoundError:
        return 0o666 & ~_umask()


_STD_FDS = {"/dev/stdin": 0, "/dev/stdout": 1, "/dev/stderr": 2}


def _open_fd(path: str | Path) -> int | None:
    """The descriptor ``path`` names among the process's open files (module docstring),
    else None."""
    s = os.path.abspath(os.fspath(path))
    if s in _STD_FDS:
        return _STD_FDS[s]
    m = re.fullmatch(rf"/(?:dev/fd|proc/self/fd|proc/{os.getpid()}/fd)/(\d+)", s)
    return int(m.group(1)) if m else None


def _check_fd(fd: int, p: Path, what: str = "") -> None:
    """OSError naming ``p`` unless descriptor ``fd`` is open for writing."""
    import fcntl

    try:
        flags = fcntl.fcntl(fd, fcntl.F_GETFL)
    except OSError as err:
        raise OSError(err.errno, f"{what}{p}: cannot be written (not open: "
                                 f"{err.strerror or err})") from None
    if flags & os.O_ACCMODE == os.O_RDONLY:
        raise OSError(f"{what}{p}: cannot be written (open for reading only)")


def _write_stream(p: Path, open_fh: Callable[[], IO[Any]],
                  write: Callable[[IO[Any]], None]) -> Path:
    """``write`` to a stream (nothing to rename); OSError naming ``p`` when it fails (a
    closed pipe; /dev/full: ENOSPC at the flush)."""
    try:
        with open_fh() as fh:
            write(fh)
    except OSError as err:
        raise OSError(err.errno, f"{p}: cannot be written ({err.strerror or err})") from None
    return p


def atomic_write(path: str | Path, write: Callable[[IO[Any]], None], *,
                 binary: bool = False) -> Path:
    """Write ``path`` atomically with ``write(fh)`` (text UTF-8 with \\n, or binary);
    the directory is created if needed (module docstring: links, devices, open files,
    permissions). Returns the path written."""
    p = Path(path)
    mode = "wb" if binary else "w"
    kw = {} if binary else {"encoding": "utf-8", "newline": "\n"}
    fd = _open_fd(p)
    if fd is not None:  # the open file itself: its position and append mode hold
        _check_fd(fd, p)
        return _write_stream(p, lambda: os.fdopen(os.dup(fd), mode, **kw), write)
    if p.is_symlink():
        p = p.resolve()
    if p.is_dir():
        raise IsADirectoryError(f"{p}: is a directory")
    if p.exists() and not p.is_file():  # a device or a FIFO: a stream, nothing to rename
        return _write_stream(p, lambda: open(p, mode, **kw), write)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
    except OSError as err:
        raise OSError(err.errno, f"{p}: cannot be written ({err.strerror or err})") from None
    try:
        with os.fdopen(fd, mode, **kw) as fh:
            os.fchmod(fh.fileno(), _mode_for(p))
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
    exists or can be made, and is writable), or it names one of the process's open files
    and that is open for writing: checked before a long run, not after it."""
    p = Path(path)
    fd = _open_fd(p)
    if fd is not None:
        _check_fd(fd, p, f"{what} ")
        return
    if p.is_dir():
        raise IsADirectoryError(f"{what} {p}: is a directory")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".probe")
    except OSError as err:
        raise OSError(f"{what} {p}: cannot be written ({err.strerror or err})") from None
    os.close(fd)
    os.unlink(tmp)
