"""The loop process entry point (started by ``app.supervisor`` with the ``spawn`` context).

It builds the real-time runtime (``core.runtime.RigRuntime`` unless the supervisor names
another class with the same contract) and drives it, one ``tick()`` per camera frame. It
never waits for the web side:

* **records out** go into an ``Outbox``: one queue in post order, bounded per kind - a
  few telemetry records (when full the oldest is dropped: "latest wins") and many events
  (hit events, status, command replies) - emptied by a sender thread that does the JSON
  encoding and the pipe writes. The tick thread only appends.
* **commands in** arrive on a pipe; a reader thread puts them in an inbox which the tick
  thread drains *between* ticks (``CommandGate``: the ``stop`` event given to
  ``runtime.run``), so a command takes effect on the next frame and the runtime is only
  ever touched by one thread. Each command is answered (ok / the
  runtime's ``ValueError`` reason) through the outbox. A command carries the moment the
  supervisor stops waiting for it (``deadline``, ``time.monotonic()``: CLOCK_MONOTONIC,
  one clock for both processes); one taken later is refused, not run (the supervisor told
  the operator it did not answer: a loop still starting up, its camera or CAN adapter slow
  to open, would otherwise run a mode change or a calibration the operator was told had
  failed). The e-stop and shutdown are always run.
* **preview frames** (the runtime's newest BGR frame with overlays, handed out by
  ``runtime.run`` every ``1/preview_hz``) are copied into the shared-memory ``FrameRing``
  only while somebody watches
  (the supervisor stamps ``preview_wanted`` with the time of the last request).

Wire format loop -> supervisor: one JSON text per message,
``{"type": <kind>, "t_post": <time.monotonic() at post>, "data": <record>}`` with kind
telemetry | hit | status | experiment (a live identification, pose survey or table watch: its
progress and result) | reply | channel | fault.
"""

from __future__ import annotations

import collections
import importlib
import json
import os
import queue
import signal
import sys
import threading
import time
import traceback
from multiprocessing.connection import Connection
from typing import Any

from pydantic import BaseModel

from app.priority import raise_priority as raise_loop_priority
from app.priority import realtime_thread
from core.config import RigConfig
from core.runtime import rss_mb
from core.telemetry import COMMAND_ADAPTER, EStop, Shutdown

DEFAULT_RUNTIME = "core.runtime:RigRuntime"


class Outbox:
    """Bounded, never-blocking outgoing channel (see module docstring)."""

    def __init__(self, conn: Connection, telemetry_slots: int = 4, event_slots: int = 512):
        self._conn = conn
        self.telemetry_slots = telemetry_slots
        self.event_slots = event_slots
        # one queue, so records leave in the order they were posted (a command's reply never
        # overtakes the telemetry of the frame before it); counts per kind bound it
        self._q: collections.deque = collections.deque()
        self._n_tel = 0
        self._n_ev = 0
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = False
        self.posted = 0
        self.dropped = 0
        self.sent = 0
        self._thread = threading.Thread(target=self._run, name="outbox", daemon=True)
        self._thread.start()

    def post(self, kind: str, payload: BaseModel | dict) -> None:
        """Queue one record; when its kind's share is full the *oldest* record of that kind
        is dropped (counted). Never blocks on the reader."""
        is_tel = kind == "telemetry"
        with self._lock:
            if is_tel and self._n_tel >= self.telemetry_slots:
                self._drop_oldest(True)
            elif not is_tel and self._n_ev >= self.event_slots:
                self._drop_oldest(False)
            self._q.append((kind, time.monotonic(), payload))
            if is_tel:
                self._n_tel += 1
            else:
                self._n_ev += 1
            self.posted += 1
        self._wake.set()

    def _drop_oldest(self, telemetry: bool) -> None:
        for i, item in enumerate(self._q):
            if (item[0] == "telemetry") == telemetry:
                del self._q[i]
                break
        if telemetry:
            self._n_tel -= 1
        else:
            self._n_ev -= 1
        self.dropped += 1

    def _pop(self):
        with self._lock:
            if not self._q:
                return None
            item = self._q.popleft()
            if item[0] == "telemetry":
                self._n_tel -= 1
            else:
                self._n_ev -= 1
            return item

    def _encode(self, kind: str, t_post: float, payload: Any) -> bytes:
        data = payload.model_dump_json() if isinstance(payload, BaseModel) else json.dumps(
            payload, default=str)
        return f'{{"type":"{kind}","t_post":{t_post!r},"data":{data}}}'.encode()

    def _run(self) -> None:
        while not self._stop:
            self._wake.wait(0.1)
            self._wake.clear()
            while True:
                item = self._pop()
                if item is None:
                    break
                try:
                    self._conn.send_bytes(self._encode(*item))
                    self.sent += 1
                except (OSError, EOFError, BrokenPipeError):
                    return  # the supervisor is gone; the tick loop notices via the stop flag

    def flush(self, timeout_s: float = 1.0) -> None:
        end = time.monotonic() + timeout_s
        while self._q and time.monotonic() < end:
            self._wake.set()
            time.sleep(0.005)

    def close(self) -> None:
        self.flush()
        self._stop = True
        self._wake.set()
        self._thread.join(timeout=1.0)


def _command_reader(conn: Connection, inbox: queue.Queue, stop: threading.Event) -> None:
    while not threading.Event.is_set(stop):
        try:
            raw = conn.recv_bytes()
        except (EOFError, OSError):
            # The supervisor went away: park and stop.
            inbox.put((None, Shutdown()))
            return
        try:
            msg = json.loads(raw)
            cmd = COMMAND_ADAPTER.validate_python(msg["cmd"])
            deadline = msg.get("deadline")
            if deadline is not None and not isinstance(cmd, (EStop, Shutdown)):
                cmd = _Expiring(cmd, float(deadline))
            inbox.put((msg.get("id"), cmd))
        except Exception as err:  # a malformed command is refused, never fatal
            inbox.put((None, ValueError(f"malformed command: {err}")))


class _Expiring:
    """A command and the ``time.monotonic()`` after which nobody waits for its answer."""

    __slots__ = ("cmd", "deadline")

    def __init__(self, cmd: BaseModel, deadline: float) -> None:
        self.cmd, self.deadline = cmd, deadline


def load_runtime_class(path: str):
    mod, _, name = path.partition(":")
    return getattr(importlib.import_module(mod), name)


class CommandGate(threading.Event):
    """The ``stop`` event handed to ``runtime.run``, which only calls ``is_set()`` between
    ticks and ``wait(delay)`` to pace. Both apply pending commands *on the loop thread*, so
    a command lands between two ticks, at once, and the pacing is kept (``wait`` returns
    after the full delay unless shutdown is requested)."""

    def __init__(self, runtime, inbox: queue.Queue, outbox: Outbox):
        super().__init__()
        self.runtime = runtime
        self.inbox = inbox
        self.outbox = outbox
        self.channel_period_s = 1.0
        self._next_channel = 0.0

    def _apply(self, cid, cmd) -> None:
        if isinstance(cmd, Exception):
            self.outbox.post("reply", {"id": cid, "ok": False, "error": str(cmd)})
            return
        if isinstance(cmd, _Expiring):
            late = time.monotonic() - cmd.deadline
            if late > 0:
                self.outbox.post("reply", {"id": cid, "ok": False, "error": (
                    f"{cmd.cmd.cmd!r} taken {late:.1f} s after the web process stopped "
                    "waiting for it: not run")})
                return
            cmd = cmd.cmd
        if isinstance(cmd, Shutdown):
            self.set()
            self.outbox.post("reply", {"id": cid, "ok": True, "error": None})
            return
        try:
            self.runtime.handle(cmd)
            self.outbox.post("reply", {"id": cid, "ok": True, "error": None})
        except ValueError as err:
            self.outbox.post("reply", {"id": cid, "ok": False, "error": str(err)})
        except Exception as err:
            # refused, not the loop's end (the robot would stop and the mode be lost): the
            # runtime builds what a command changes before it swaps it in, so the running
            # state stays. E.g. an OSError "File name too long" from a config's path
            traceback.print_exc()
            self.outbox.post("reply", {"id": cid, "ok": False,
                                       "error": f"{type(err).__name__}: {err}"})

    def _drain(self) -> None:
        while True:
            try:
                cid, cmd = self.inbox.get_nowait()
            except queue.Empty:
                break
            self._apply(cid, cmd)
        now = time.monotonic()
        if now >= self._next_channel:
            self._next_channel = now + self.channel_period_s
            ob = self.outbox
            ob.post("channel", {"posted": ob.posted, "dropped": ob.dropped, "sent": ob.sent,
                                "rss_mb": rss_mb()})

    def is_set(self) -> bool:
        self._drain()
        return super().is_set()

    def wait(self, timeout: float | None = None) -> bool:
        end = None if timeout is None else time.monotonic() + timeout
        self._drain()
        while not super().is_set():
            left = None if end is None else end - time.monotonic()
            if left is not None and left <= 0:
                break
            try:
                cid, cmd = self.inbox.get(timeout=left if left is not None else 0.1)
            except queue.Empty:
                continue
            self._apply(cid, cmd)
        return super().is_set()


def main(cfg_json: str, cmd_conn: Connection, out_conn: Connection, ring_name: str | None,
         preview_wanted, runtime_path: str = DEFAULT_RUNTIME, preview_hz: float = 15.0,
         seed: int = 0, start_estopped: bool = False, raise_priority: int = 10,
         raw_wanted=None, rt_priority: int = 0) -> int:
    """Process entry. Returns when told to shut down (the runtime's ``stop()`` parks)."""
    # Ctrl-C in a terminal reaches the whole process group: the supervisor decides.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # The control loop goes before the web side, the browser and anything else on the box
    # when allowed (root, or CAP_SYS_NICE in the process's effective set; app.priority);
    # otherwise it runs as is, and says so once (the status's process.nice and
    # process.group_nice show what it got; process.rt_priority the tick thread's policy)
    for note in raise_loop_priority(raise_priority):
        print(f"pongbot loop: priority not raised: {note}", file=sys.stderr, flush=True)
    outbox = Outbox(out_conn)
    inbox: queue.Queue = queue.Queue()
    ring = None
    runtime = None
    gate = None
    try:
        from app.preview import FrameRing

        cfg = RigConfig.model_validate_json(cfg_json)
        if ring_name:
            ring = FrameRing.attach(ring_name)
        runtime = load_runtime_class(runtime_path)(cfg, realtime=True, seed=seed)
        runtime.start()
        if start_estopped:
            runtime.handle(EStop())
        gate = CommandGate(runtime, inbox, outbox)
        # SIGTERM straight to this process (a process-group or cgroup kill, systemd): stop
        # between two ticks like a shutdown command, so the robot is parked on the way out.
        signal.signal(signal.SIGTERM, lambda *_: threading.Event.set(gate))
        threading.Thread(target=_command_reader, args=(cmd_conn, inbox, gate),
                         name="commands", daemon=True).start()

        def on_record(rec: BaseModel) -> None:
            outbox.post(getattr(rec, "kind", "telemetry"), rec)

        def on_preview(img) -> None:
            # only while somebody watches (the supervisor stamps the last request); for a
            # second after a snapshot request the camera's own image, without overlays
            if ring is None:
                return
            now = time.monotonic()
            raw_fn = getattr(runtime, "raw_frame", None)
            if raw_wanted is not None and now - raw_wanted.value < 1.0 and callable(raw_fn):
                raw = raw_fn()
                if raw is not None:
                    ring.write(raw, now, raw=True)
                    return
            if now - preview_wanted.value < 3.0:
                ring.write(img, now)

        # the tick (this thread) alone under SCHED_FIFO when asked and allowed: the
        # threads start() began keep the normal policy at the raised nice value
        for note in realtime_thread(rt_priority):
            print(f"pongbot loop: tick thread not real-time: {note}", file=sys.stderr,
                  flush=True)
        runtime.run(gate, on_record, on_preview, preview_period_s=1.0 / preview_hz)
        return 0
    except Exception as err:
        outbox.post("fault", {"error": f"{type(err).__name__}: {err}",
                              "traceback": traceback.format_exc(limit=8)})
        outbox.flush()
        raise
    finally:
        if gate is not None:
            threading.Event.set(gate)
        if runtime is not None:
            try:
                runtime.stop()  # parks the robot
                why = getattr(runtime, "park_failure", None)
                print(f"pongbot loop (pid {os.getpid()}): stopped, robot "
                      f"{'parked' if why is None else f'NOT parked: {why}'}",
                      file=sys.stderr, flush=True)
            except Exception:
                traceback.print_exc()
        if ring is not None:
            ring.close()
        outbox.close()
