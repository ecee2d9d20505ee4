"""The launcher's shots for the real-time rig, worked out in a helper process.

Solving a batch of shots (``core.sim.launcher``: Newton iterations on integrated flights)
is pure-Python and numpy-on-small-arrays work that holds the interpreter lock for 35-70 ms
of CPU per batch. In the loop process that lock is shared with the control tick, and every
time the tick lets go of it (each OpenCV call in the render and the tracer) the feeder kept
it for a whole switch interval: measured on a 2-core machine with the operator page open,
the tick then stalled for 40-130 ms per batch, past the robot's 100 ms setpoint watchdog
(``robot.watchdog_s``), which stopped the robot with STALE_SETPOINT. In a process of its own
the work runs on the other core (or waits for it) without the lock, at the lowest CPU
priority (nice 19: it keeps 8 s ahead and is never urgent).

``ShotFeed(launcher)`` continues ``launcher``'s stream exactly: the helper gets a pickled
copy of it, so the shots it returns are the ones ``launcher.tracks(n)`` would have returned
next. ``feed(n)`` -> the next ``n`` tracks; an error in the launcher comes back as the same
exception type and message, and a helper that died raises ``ShotFeedError`` naming how. The
helper ends when its input closes (``close()``, or this process ending for any reason).

The wire: the parent writes ``pickle((n,))`` frames, the helper answers with
``pickle(("ok", tracks))`` or ``pickle(("error", type_name, message))``; each frame is a
4-byte big-endian length and the pickle. Both ends are this package; nothing else writes to
the pipes.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import struct
import subprocess
import sys
import threading
from pathlib import Path
from typing import BinaryIO

#: The helper's CPU priority (the highest nice value: the control loop goes first).
HELPER_NICE = 19
#: How long ``close()`` waits for the helper to end before it is killed (s): an idle one
#: ends at once; one still starting (its imports take ~1 s at nice 19) holds nothing
#: worth waiting for, and the runtime's stop should not wait for it.
CLOSE_TIMEOUT_S = 0.2
#: Exception types the helper's errors come back as (others as ShotFeedError).
_ERRORS = {"ValueError": ValueError, "RuntimeError": RuntimeError}


class ShotFeedError(RuntimeError):
    """The shot helper process failed (did not start, died, or answered garbage)."""


def _write_frame(out: BinaryIO, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    out.write(struct.pack(">I", len(data)) + data)
    out.flush()


def _read_frame(inp: BinaryIO):
    """The next frame's object, or raise EOFError when the stream ended (between or
    inside a frame)."""
    head = inp.read(4)
    if len(head) < 4:
        raise EOFError("the stream ended")
    (size,) = struct.unpack(">I", head)
    data = inp.read(size)
    if len(data) < size:
        raise EOFError(f"the stream ended inside a frame ({len(data)} of {size} bytes)")
    return pickle.loads(data)


class ShotFeed:
    """``feed(n)`` -> the next n shots of ``launcher``'s stream, solved in a helper process
    (see the module docstring). Thread-safe; one request at a time."""

    def __init__(self, launcher) -> None:
        root = str(Path(__file__).resolve().parents[2])  # this checkout's package root
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "core.sim.shot_feed"], stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, env=env, cwd=root)
        except OSError as err:
            raise ShotFeedError(f"the shot helper process did not start: {err}") from err
        self._lock = threading.Lock()
        try:
            _write_frame(self._proc.stdin, launcher)
        except OSError as err:
            self.close()
            raise ShotFeedError(f"the shot helper process did not take the launcher: "
                                f"{err}") from err

    @property
    def pid(self) -> int:
        return self._proc.pid

    def feed(self, n: int) -> list:
        """The next ``n`` tracks; blocks while the helper works (waiting on the pipe, with
        the interpreter lock released)."""
        with self._lock:
            try:
                _write_frame(self._proc.stdin, (int(n),))
                reply = _read_frame(self._proc.stdout)
            except ValueError as err:  # I/O on a pipe close() closed
                raise ShotFeedError(f"the shot helper process (pid {self._proc.pid}) was "
                                    "closed") from err
            except (OSError, EOFError, pickle.UnpicklingError) as err:
                raise ShotFeedError(self._died(err)) from err
        if not isinstance(reply, tuple) or not reply:
            raise ShotFeedError(f"the shot helper answered {type(reply).__name__}, "
                                "not a reply")
        if reply[0] == "ok":
            return reply[1]
        _, kind, message = reply
        raise _ERRORS.get(kind, ShotFeedError)(message)

    def _died(self, err: BaseException) -> str:
        code = self._proc.poll()
        how = (f"it ended with exit code {code}" if code is not None and code >= 0 else
               f"it was killed by signal {-code}" if code is not None else
               f"{type(err).__name__}: {err}")
        return f"the shot helper process (pid {self._proc.pid}) failed: {how}"

    def close(self) -> None:
        """End the helper: close its input (an idle helper ends by itself), wait up to
        CLOSE_TIMEOUT_S, then kill it. A ``feed`` blocked meanwhile raises ShotFeedError.
        Its output is closed last: a reader blocked on it holds the pipe's lock until the
        helper has gone."""
        proc = self._proc
        with contextlib.suppress(OSError):  # it died with a request half-written
            proc.stdin.close()
        try:
            proc.wait(timeout=CLOSE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stdout.close()

    def __enter__(self) -> ShotFeed:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def serve(inp: BinaryIO, out: BinaryIO) -> int:
    """The helper's side: read the launcher, then answer requests until the input ends."""
    try:
        launcher = _read_frame(inp)
    except EOFError:
        return 0
    while True:
        try:
            (n,) = _read_frame(inp)
        except EOFError:
            return 0
        try:
            reply = ("ok", launcher.tracks(n))
        except Exception as err:  # the parent raises it; the helper serves on
            reply = ("error", type(err).__name__, str(err))
        try:
            _write_frame(out, reply)
        except OSError:  # the parent went away
            return 0


def main() -> int:
    # raising one's own nice value is always allowed; a sandbox may refuse all the same
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, HELPER_NICE)
    # the replies go out on a copy of stdout; anything printed lands on stderr instead of
    # in the middle of a frame
    out = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    return serve(sys.stdin.buffer, out)


if __name__ == "__main__":
    sys.exit(main())
