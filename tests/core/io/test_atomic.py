"""core/io/atomic.py: an output keeps its permissions, a link is written through, a FIFO
is written as a stream, and a failure names the target, not the temporary file."""

from __future__ import annotations

import os
import stat
import threading

import pytest

from core.io.atomic import _umask, atomic_write_text


def test_an_existing_files_permissions_are_kept_and_a_new_one_gets_the_umasks(tmp_path):
    old = tmp_path / "old.csv"
    old.write_text("before\n")
    old.chmod(0o640)
    atomic_write_text(old, "after\n")
    assert old.read_text() == "after\n" and stat.S_IMODE(old.stat().st_mode) == 0o640
    mask = os.umask(0o027)
    try:
        assert _umask() == 0o027  # read, not swapped
        new = tmp_path / "new.csv"
        atomic_write_text(new, "x\n")
        assert stat.S_IMODE(new.stat().st_mode) == 0o640
    finally:
        os.umask(mask)


def test_a_symbolic_link_is_written_through(tmp_path):
    target = tmp_path / "target.json"
    target.write_text("{}")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    atomic_write_text(link, '{"a": 1}')
    assert link.is_symlink() and target.read_text() == '{"a": 1}'


def test_a_fifo_is_written_as_a_stream_and_stays_a_fifo(tmp_path):
    fifo = tmp_path / "out.fifo"
    os.mkfifo(fifo)
    got: list[str] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_text()))
    reader.start()
    atomic_write_text(fifo, "through the pipe\n")
    reader.join(timeout=10)
    assert got == ["through the pipe\n"]
    assert stat.S_ISFIFO(fifo.stat().st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.fifo"]


def test_failures_name_the_target(tmp_path):
    with pytest.raises(IsADirectoryError, match=rf"^{tmp_path}: is a directory$"):
        atomic_write_text(tmp_path, "x")
    with pytest.raises(OSError, match=r"^\[Errno \d+\] /proc/x\.csv: cannot be written") as e:
        atomic_write_text("/proc/x.csv", "x")
    assert ".tmp" not in str(e.value)
