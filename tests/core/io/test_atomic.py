"""core/io/atomic.py: an output keeps its permissions, a link is written through, a FIFO
is written as a stream, and a failure names the target, not the temporary file."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import threading
from pathlib import Path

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


_WRITE_STDOUT = ("import sys; from core.io.atomic import atomic_write_text, check_writable; "
                 "check_writable(sys.argv[1], '--json'); "
                 "atomic_write_text(sys.argv[1], '{\"ok\": 1}\\n')")
_REPO = Path(__file__).resolve().parents[3]


def _run_writer(target: str, stdout, **kw) -> subprocess.CompletedProcess:
    """A process writing one line to ``target`` with its stdout on ``stdout``."""
    return subprocess.run([sys.executable, "-c", _WRITE_STDOUT, target], stdout=stdout,
                          stderr=subprocess.PIPE, text=True, cwd=_REPO, **kw)


@pytest.mark.parametrize("target", ["/dev/stdout", "/dev/fd/1", "/proc/self/fd/1"])
def test_the_processs_stdout_is_written_as_it_is_open_into_a_pipe(target):
    """Resolved, the name was a pipe that does not exist: the run failed at its end."""
    r = _run_writer(target, subprocess.PIPE)
    assert r.returncode == 0, r.stderr
    assert r.stdout == '{"ok": 1}\n'


def test_stdout_appended_to_a_file_keeps_what_the_file_held(tmp_path):
    """``--json /dev/stdout >> results.log``: resolved, the file was renamed over."""
    log = tmp_path / "results.log"
    log.write_text("run 1\nrun 2\n")
    with open(log, "a") as fh:
        r = _run_writer("/dev/stdout", fh)
    assert r.returncode == 0, r.stderr
    assert log.read_text() == 'run 1\nrun 2\n{"ok": 1}\n'


def test_a_closed_stdout_is_named_before_the_work():
    r = _run_writer("/dev/stdout", subprocess.DEVNULL, preexec_fn=lambda: os.close(1))
    assert r.returncode != 0
    assert "--json /dev/stdout: cannot be written (not open" in r.stderr
