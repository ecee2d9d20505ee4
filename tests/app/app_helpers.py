"""Helpers shared by the appliance tests (``tests/app`` is on sys.path under pytest, and the
spawned loop process inherits that path, so ``fake_runtime`` imports there too)."""

from __future__ import annotations

import time

from app.settings import Settings
from core.config import load_config

#: a test double of the runtime contract (tests only); see fake_runtime.py
FAKE_RUNTIME = "fake_runtime:FakeRuntime"
STILL_BALL_RUNTIME = "still_ball_runtime:StillBallRuntime"
TOKEN = "test-operator-token-1234"


def wait_for(pred, timeout_s: float = 20.0, period_s: float = 0.02, why=None):
    """Poll ``pred`` until it is truthy; AssertionError after ``timeout_s`` (with ``why()``,
    the state that explains it, when given)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(period_s)
    raise AssertionError(f"condition not met within {timeout_s} s"
                         + (f": {why()}" if why is not None else ""))


def proc_stat(pid: int | str) -> list[str] | None:
    """The fields of ``/proc/<pid>/stat`` after the command name (state, ppid, ...) of a
    live process; None when there is no such process or it has exited (a zombie not reaped
    yet, as when its parent died)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return None if fields[0] in ("Z", "X") else fields


def make_settings(tmp_path, **kw) -> Settings:
    cfg = load_config()
    base = {"operator_token": TOKEN, "data_dir": tmp_path, "scene": False, "dev_mode": True}
    return Settings(**{**base, **kw}).resolved(cfg)


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServedApp:
    """uvicorn serving ``app`` on 127.0.0.1:<free port> in a thread (lifespan included)."""

    def __init__(self, app, port: int | None = None):
        import threading

        import uvicorn

        self.app = app
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port,
                                                    log_level="warning", ws_ping_interval=None))
        self.thread = threading.Thread(target=self.server.run, name="uvicorn", daemon=True)

    def __enter__(self):
        self.thread.start()
        wait_for(lambda: self.server.started, 30)
        return self

    def __exit__(self, *exc):
        self.server.should_exit = True
        self.thread.join(15)


def fifo_allowed() -> bool:
    """Whether a process of ours may run SCHED_FIFO here (root or CAP_SYS_NICE, and a
    real-time budget where the kernel groups real-time tasks by cgroup): a child tries."""
    import subprocess
    import sys

    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True,
                          timeout=30).returncode == 0

