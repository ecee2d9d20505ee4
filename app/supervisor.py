"""Starts, watches and restarts the loop process; the web side's only door to the loop.

* The loop runs in its own process (``multiprocessing`` **spawn** context; entry
  ``app.loop_process.main``). Commands go in on a pipe and are answered; records come out on
  another pipe (the loop side never blocks, see ``app.loop_process.Outbox``). A reader
  thread here keeps the **latest** telemetry, the latest status and the hit statistics, and
  fans each message out to subscribers (the WebSocket hub, the 3-D scene) with callbacks
  that must not block.
* **Crash -> restart with back-off** (0.5 s, doubling to 10 s; reset after 30 s of healthy
  running). Meanwhile the robot parks on its own: it stops receiving setpoints and
  heartbeats and its watchdog (``robot.watchdog_s``) takes it to the park position. The
  restarted loop comes up idle (parked); a latched e-stop is re-applied before anything
  else.
* ``status()`` aggregates the loop's own ``LoopStatus`` with the process state, restarts,
  channel drops and hit statistics for the API.
* **Planned restart with a new configuration** (``restart_with_config``; for changes the
  running loop cannot take, e.g. a camera, CAN or physical ``robot`` change; the
  product's robot model, ``robot_model``, is applied hot): the loop is set idle and shut down
  (its runtime parks the robot), a new one is spawned with the new configuration (a latched
  e-stop is re-applied), and if it does not come up the previous configuration is restored
  and restarted, with the reason (``RestartFailed``;
  ``status()["process"]["config_restart"]``).
* **A configuration that does not start** (``_revert_unstartable``): a loop process that
  ends before it ever reported is restarted with the same configuration once; after a
  second such end, with the settings of the last loop that came up (or, at the
  appliance's start, the rig file's), keeping the active calibration and robot model. If
  that one comes up it is kept in place of the other (at the start: the kept settings moved
  aside) and the status's ``process.config_reverted`` says so; if it does not either, the
  configuration was not the cause and the other one is put back.
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import json
import multiprocessing as mp
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, TypeAdapter

from app.loop_process import DEFAULT_RUNTIME
from app.loop_process import main as loop_main
from app.preview import FrameRing
from app.priority import Priority, priority_of
from core.config import RigConfig
from core.telemetry import (
    ApplyConfig,
    EStop,
    HitEvent,
    LoopStatus,
    Mode,
    ResetFault,
    SetMode,
    SetTracer,
    Shutdown,
    Telemetry,
)

BACKOFF_START_S = 0.5
BACKOFF_MAX_S = 10.0
HEALTHY_AFTER_S = 30.0
#: Starts in a row that end before the loop reports before its configuration is suspected
#: (``Supervisor._revert_unstartable``): one failure may be the hardware's.
REVERT_AFTER_FAILS = 2
#: the share of a command's timeout kept back for the loop's answer (``command``)
COMMAND_REPLY_MARGIN = 0.25

_STATUS = TypeAdapter(LoopStatus)
_TELEMETRY = TypeAdapter(Telemetry)
_HIT = TypeAdapter(HitEvent)


class LoopUnavailable(RuntimeError):
    """The loop process is not running (starting, restarting or stopped) or did not answer."""


class RestartFailed(RuntimeError):
    """A planned restart with a new configuration failed; the previous one runs again."""


class CommandRefused(ValueError):
    """The loop refused a command; the message is the loop's reason."""


@dataclass
class HitStats:
    """Hit statistics as SPEC section 2 scores them: the hit rate is over the reachable
    balls (a crossing outside the workspace is kept out, a lucky paddle-edge touch of one
    included), per mode (a Kalman rate and an EKF rate are not one figure; idle is the
    parked robot's), overall and over the last ``window`` reachable balls of the mode. The
    headline figures are the mode of the newest ball played in a mode other than idle
    (``mode``); ``balls`` counts all; ``by_mode`` has every mode seen."""

    window: int = 20
    balls: int = 0
    recent: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))
    # mode -> [balls, reachable, hits]
    per_mode: dict[str, list[int]] = field(default_factory=dict)
    # the reader thread adds while request handlers and the status task summarise: iterating
    # the deque during an append raised "deque mutated during iteration" (it killed the
    # page's status feed after 42 minutes of a soak)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, ev: HitEvent) -> None:
        with self._lock:
            self.balls += 1
            c = self.per_mode.setdefault(Mode(ev.mode).value, [0, 0, 0])
            c[0] += 1
            c[1] += int(ev.reachable)
            c[2] += int(ev.hit and ev.reachable)
            self.recent.append(ev)

    def summary(self) -> dict[str, Any]:
        with self._lock:
            balls = self.balls
            per_mode = {m: list(c) for m, c in self.per_mode.items()}
            recent = list(self.recent)

        def window_rate(mode: str) -> float | None:
            last = [e for e in recent if e.reachable and Mode(e.mode).value == mode]
            last = last[-self.window:]
            return sum(e.hit for e in last) / len(last) if last else None

        by_mode = {m: {"balls": b, "reachable": r, "hits": h,
                       "hit_rate": h / r if r else None, "hit_rate_window": window_rate(m)}
                   for m, (b, r, h) in per_mode.items()}
        played = [Mode(e.mode).value for e in recent if Mode(e.mode) is not Mode.IDLE]
        mode = played[-1] if played else (Mode.IDLE.value if Mode.IDLE.value in by_mode
                                          else None)
        head = by_mode.get(mode, {"reachable": 0, "hits": 0, "hit_rate": None,
                                  "hit_rate_window": None})
        return {
            "balls": balls,
            "mode": mode,
            "hits": head["hits"],
            "reachable": head["reachable"],
            "hit_rate": head["hit_rate"],
            "window": self.window,
            "hit_rate_window": head["hit_rate_window"],
            "by_mode": by_mode,
            "recent": [e.model_dump(mode="json") for e in recent[-50:]],
        }


@dataclass
class ChannelStats:
    telemetry_received: int = 0
    loop_posted: int = 0
    loop_dropped: int = 0
    loop_rss_mb: float | None = None


#: the start of the fault line when the running configuration could not be kept
KEEP_FAULT = "settings not kept"


class Supervisor:
    """Owns the loop process. Thread-safe; ``start()``/``stop()`` from the app lifespan."""

    def __init__(self, cfg: RigConfig, *, runtime_path: str = DEFAULT_RUNTIME,
                 preview_hz: float = 15.0, command_timeout_s: float = 2.0, seed: int = 0,
                 restart: bool = True, raise_priority: int = 10, rt_priority: int = 0,
                 keep_config: Callable[[RigConfig], None] | None = None,
                 fallback_cfg: RigConfig | None = None,
                 set_aside_kept: Callable[[], str] | None = None):
        self._cfg = cfg
        #: what a loop that never came up with the kept settings restarts with (the rig
        #: file's configuration), and what moves the kept settings aside then
        self.fallback_cfg = fallback_cfg
        self.set_aside_kept = set_aside_kept
        #: the configuration the last loop process that came up was started with
        self._good_cfg: RigConfig | None = None
        self._spawned_cfg: RigConfig | None = None
        self._came_up = False
        #: starts in a row that ended before the loop reported, with this configuration
        self._failed_starts = 0
        #: while a reverted configuration is tried: the one it replaced (put back if the
        #: reverted one does not start either: then the configuration was not the cause)
        self._reverted_from: RigConfig | None = None
        #: a configuration whose revert was tried and did not start either: not reverted
        #: again (until another change or a loop that comes up)
        self._revert_disproved: RigConfig | None = None
        self._revert_to_rig = False  # ... whether it is the rig file's ...
        self._revert_proc = None     # ... and the process started with it
        self._estops = 0  # e-stops asked for (a fault reset in flight must not clear a new one)
        self._reader: threading.Thread | None = None  # the current process's record reader
        #: what ``_revert_unstartable`` did last, in words (the status's
        #: process.config_reverted), until the next configuration change
        self.config_reverted: str | None = None
        #: called with each configuration the loop took (``app.settings_store``: kept
        #: across restarts of the appliance); OSError from it is a fault line, not a refusal
        self.keep_config = keep_config
        self.runtime_path = runtime_path
        self.preview_hz = preview_hz
        self.command_timeout_s = command_timeout_s
        self.seed = seed
        self.restart_enabled = restart
        self.raise_priority = raise_priority
        self.rt_priority = rt_priority
        self._ctx = mp.get_context("spawn")
        self._lock = threading.RLock()
        self._cmd_lock = threading.Lock()
        #: serialises configuration changes (tracer, calibration, config) from the API threads
        self.config_lock = threading.RLock()
        self._ids = itertools.count(1)
        self._pending: dict[int, tuple[threading.Event, list]] = {}
        self._proc = None
        self._cmd_conn = None
        self._out_conn = None
        self._threads: list[threading.Thread] = []
        self._stopping = threading.Event()
        self.ring = FrameRing.create(cfg.camera.height_px, cfg.camera.width_px, n_slots=3)
        self.preview_wanted = self._ctx.Value("d", 0.0, lock=False)
        self.raw_wanted = self._ctx.Value("d", -1e9, lock=False)  # snapshot requests
        self.state = "stopped"  # starting | running | restarting | stopped | failed
        self.restarts = 0
        self.next_backoff_s = BACKOFF_START_S
        self.last_exit: str | None = None
        self.last_fault: str | None = None
        self.loop_error: str | None = None
        self.estop_latched = False
        self.started_at: float | None = None
        self.latest_telemetry: Telemetry | None = None
        self.latest_telemetry_json: str | None = None
        self.latest_status: LoopStatus | None = None
        self.hits = HitStats()
        self.channel = ChannelStats()
        self.mode: Mode = Mode.IDLE
        self._subscribers: list[Callable[[str, str, Any], None]] = []
        #: set while ``restart_with_config`` replaces the process (the watcher stays out)
        self._planned_restart = threading.Event()
        #: the last planned restart: {"reason", "state": restarting|done|failed, "error"}
        self.config_restart: dict[str, Any] | None = None

    # ----------------------------------------------------------------- configuration
    @property
    def config(self) -> RigConfig:
        """The configuration the loop runs (and will be restarted with)."""
        return self._cfg

    def subscribe(self, fn: Callable[[str, str, Any], None]) -> None:
        """``fn(kind, raw_json, record)`` for every message; called on the reader thread."""
        self._subscribers.append(fn)

    def unsubscribe(self, fn: Callable[[str, str, Any], None]) -> None:
        with contextlib.suppress(ValueError):
            self._subscribers.remove(fn)

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> None:
        with self._lock:
            self._stopping.clear()
            self._spawn()
            t = threading.Thread(target=self._watch, name="supervisor-watch", daemon=True)
            t.start()
            self._threads.append(t)

    def _spawn(self) -> None:
        self.state = "starting" if self.restarts == 0 else "restarting"
        self._spawned_cfg, self._came_up = self._cfg, False
        estopped = self.estop_latched
        cmd_parent, cmd_child = self._ctx.Pipe(duplex=False)  # (recv, send)
        out_parent, out_child = self._ctx.Pipe(duplex=False)
        proc = self._ctx.Process(
            target=loop_main, name="pongbot-loop", daemon=True,
            args=(self._cfg.model_dump_json(), cmd_parent, out_child, self.ring.name,
                  self.preview_wanted),
            kwargs={"runtime_path": self.runtime_path, "preview_hz": self.preview_hz,
                    "seed": self.seed, "start_estopped": estopped,
                    "raise_priority": self.raise_priority, "rt_priority": self.rt_priority,
                    "raw_wanted": self.raw_wanted})
        proc.start()
        cmd_parent.close()
        out_child.close()
        self._proc, self._cmd_conn, self._out_conn = proc, cmd_child, out_parent
        if self._reverted_from is not None and self._revert_proc is None:
            self._revert_proc = proc
        if self.estop_latched and not estopped:
            # pressed while this process was being made: ``estop`` found the old one gone
            # (a later press finds this one); the loop takes it as its first command
            with contextlib.suppress(LoopUnavailable, OSError):
                self._send_nowait(EStop())
        self.started_at = time.monotonic()
        self.mode = Mode.IDLE
        t = threading.Thread(target=self._read, args=(out_parent, proc), name="supervisor-read",
                             daemon=True)
        t.start()
        self._threads.append(t)
        self._reader = t

    def _watch(self) -> None:
        backoff = BACKOFF_START_S
        while not self._stopping.is_set():
            proc = self._proc
            if proc is None:
                return
            proc.join(timeout=0.1)
            if (proc.is_alive() or self._stopping.is_set() or self._planned_restart.is_set()
                    or proc is not self._proc):
                if (self.started_at and time.monotonic() - self.started_at > HEALTHY_AFTER_S):
                    backoff = self.next_backoff_s = BACKOFF_START_S
                if self._revert_proc is proc and self._came_up:
                    # here, not on the reader thread: that one must stay free to deliver
                    # the replies of commands sent under the config lock
                    self._confirm_revert()
                continue
            code = proc.exitcode
            self.last_exit = f"loop process exited with code {code}"
            self._fail_pending(LoopUnavailable(self.last_exit))
            # its reports described a loop that is gone: not shown as the current state
            # (once its reader has delivered the last of them)
            self._reader.join(1.0)
            self.latest_status = None
            self.latest_telemetry = self.latest_telemetry_json = None
            if not self.restart_enabled:
                self.state = "failed"
                return
            self.state = "restarting"
            cause = f" ({self.loop_error})" if self.loop_error else ""
            self.loop_error = None
            cause += self._revert_unstartable()
            self.last_fault = (f"{self.last_exit}{cause}; restarting in {backoff:.1f} s "
                               "(the robot's watchdog has stopped it)")
            if self._stopping.wait(backoff):
                return
            backoff = min(backoff * 2, BACKOFF_MAX_S)
            self.next_backoff_s = backoff
            with self._lock:
                if self._stopping.is_set():
                    return
                if self._proc is not proc:  # a planned restart replaced it meanwhile
                    continue
                self.restarts += 1
                self._spawn()

    def _revert_unstartable(self) -> str:
        """A loop process that ended before it ever reported. A setting the running loop
        took can stop a fresh one at start: the simulated world and launcher are built only
        there (a ball radius of 5 cm: "the launcher found 0 of 4 shots"), and every restart
        failed the same way, with the API's changes refused while it did. But a start also
        fails for reasons of its own (a CAN adapter not up yet), so:

        * the first failure retries the same configuration;
        * after REVERT_AFTER_FAILS in a row, the settings of the last loop that came up are
          tried (or, before any came up, the rig file's: ``fallback_cfg``), with the
          calibration and robot model that are active now (the stores say so; a revert
          never changes them);
        * if that one comes up, the revert is kept (``_confirm_revert``: kept settings
          replaced, or at the appliance's start moved aside), and
          ``process.config_reverted`` says so;
        * if it does not start either, the configuration was not the cause: the one it
          replaced is put back and not reverted again.

        What it did, in words (for the restart's fault line)."""
        with self.config_lock:
            if self._came_up:
                self._failed_starts = 0
                return ""
            self._failed_starts += 1
            if self._reverted_from is not None and self._revert_proc is self._proc:
                self._cfg, self._revert_disproved = self._reverted_from, self._reverted_from
                self._reverted_from = self._revert_proc = None
                self._failed_starts = 0
                return ("; the earlier settings did not start either (not the settings' "
                        "doing): back to the ones applied last")
            if self._failed_starts < REVERT_AFTER_FAILS or self._spawned_cfg == \
                    self._revert_disproved:
                return ""
            base = self._good_cfg if self._good_cfg is not None else self.fallback_cfg
            if base is None:
                return ""
            alt = base.model_copy(update={"calibration": self._cfg.calibration,
                                          "robot_model": self._cfg.robot_model})
            if alt == self._spawned_cfg:
                return ""
            self._reverted_from, self._cfg = self._spawned_cfg, alt
            self._revert_to_rig = self._good_cfg is None
            self._failed_starts = 0
            earlier = "the rig file's" if self._revert_to_rig else "the ones it ran before"
            return (f"; it did not start {REVERT_AFTER_FAILS} times with the settings "
                    f"applied last: trying {earlier}")

    def _confirm_revert(self) -> None:
        """The loop came up on a reverted configuration: keep it (``_revert_unstartable``)."""
        with self.config_lock:
            if self._reverted_from is None:
                return
            self._reverted_from = self._revert_proc = None
            if not self._revert_to_rig:
                self._keep()  # (with what the operator changed since it came up, if anything)
                what = ("it did not start with the configuration applied last: restarted "
                        "with the one it ran before, kept instead")
            else:
                where = self.set_aside_kept() if self.set_aside_kept is not None else ""
                if self._cfg is not self._spawned_cfg:
                    self._keep()  # a change made since it came up
                what = ("it did not start with the kept settings: restarted from the rig "
                        f"file's{f' ({where})' if where else ''}")
            self.config_reverted = f"{self.last_exit}: {what}"

    def stop(self, timeout_s: float = 5.0) -> None:
        """Ask the loop to shut down (its runtime parks the robot), then end the process."""
        self._stopping.set()
        with self._lock:
            proc = self._proc
            if proc is not None and proc.is_alive():
                self._shutdown_and_join(proc, timeout_s)
            self._close_conns()
            self.state = "stopped"
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()

    def close(self) -> None:
        self.stop()
        self.ring.close()

    # ----------------------------------------------------------------- records
    def _read(self, conn, proc) -> None:
        while True:
            try:
                raw = conn.recv_bytes()
            except (EOFError, OSError):
                return
            try:
                msg = json.loads(raw)
                self._dispatch(msg, raw.decode())
            except Exception as err:  # a bad record must not kill the reader
                self.last_fault = f"bad record from loop: {err}"

    def _now_running(self) -> None:
        """The loop answers again: a restart's "restarting in ..." banner is over (the exit
        that caused it stays in ``last_exit``, shown with the restart count)."""
        self.state = "running"
        self._came_up, self._good_cfg = True, self._spawned_cfg
        self._revert_disproved = None
        if self.last_fault is not None and self.last_exit is not None \
                and self.last_fault.startswith(self.last_exit):
            self.last_fault = None

    def _dispatch(self, msg: dict, raw: str) -> None:
        kind, data = msg["type"], msg["data"]
        rec: Any = data
        if kind == "telemetry":
            rec = _TELEMETRY.validate_python(data)
            self.latest_telemetry, self.latest_telemetry_json = rec, raw
            self.channel.telemetry_received += 1
            self.mode = rec.mode
            if self.state in ("starting", "restarting"):
                self._now_running()
        elif kind == "status":
            rec = _STATUS.validate_python(data)
            self.latest_status = rec
            self.mode = rec.mode
            if self.state in ("starting", "restarting"):
                self._now_running()
        elif kind == "hit":
            rec = _HIT.validate_python(data)
            self.hits.add(rec)
        elif kind == "reply":
            pending = self._pending.pop(data.get("id"), None)
            if pending is not None:
                pending[1].append(data)
                pending[0].set()
            return
        elif kind == "channel":
            self.channel.loop_posted = data["posted"]
            self.channel.loop_dropped = data["dropped"]
            self.channel.loop_rss_mb = data.get("rss_mb")
        elif kind == "fault":  # the loop's last words before it ends
            self.loop_error = data.get("error")
            self.last_fault = self.loop_error
        for fn in list(self._subscribers):
            try:
                fn(kind, raw, rec)
            except Exception as err:
                self.last_fault = f"subscriber {getattr(fn, '__name__', fn)}: {err}"

    # ----------------------------------------------------------------- commands
    def _send_nowait(self, cmd: BaseModel) -> int:
        cid = next(self._ids)
        conn = self._cmd_conn
        if conn is None:
            raise LoopUnavailable("loop process not started")
        conn.send_bytes(json.dumps({"id": cid, "cmd": cmd.model_dump(mode="json")}).encode())
        return cid

    def command(self, cmd: BaseModel, timeout_s: float | None = None) -> None:
        """Send one command and wait for the loop's answer.

        Raises CommandRefused(reason) when the runtime refuses it, LoopUnavailable when the
        loop is not running or does not answer in time."""
        timeout_s = self.command_timeout_s if timeout_s is None else timeout_s
        if self._proc is None or not self._proc.is_alive():
            raise LoopUnavailable(f"loop process is {self.state}")
        ev: threading.Event = threading.Event()
        box: list = []
        # the loop runs it only before this (``app.loop_process``): a command taken after
        # we stopped waiting is refused there, not run behind the operator's back; the
        # margin leaves the loop time to answer one it took just in time
        deadline = time.monotonic() + timeout_s * (1.0 - COMMAND_REPLY_MARGIN)
        with self._cmd_lock:
            cid = next(self._ids)
            self._pending[cid] = (ev, box)
            try:
                self._cmd_conn.send_bytes(json.dumps({
                    "id": cid, "cmd": cmd.model_dump(mode="json"),
                    "deadline": deadline}).encode())
            except (OSError, AttributeError) as err:
                self._pending.pop(cid, None)
                raise LoopUnavailable(f"loop process is {self.state}: {err}") from None
        if not ev.wait(timeout_s):
            self._pending.pop(cid, None)
            raise LoopUnavailable(f"loop did not answer {cmd.cmd!r} within {timeout_s:.1f} s")
        reply = box[0]
        if isinstance(reply, Exception):
            raise reply
        if not reply["ok"]:
            raise CommandRefused(reply["error"] or "refused")

    def _fail_pending(self, err: Exception) -> None:
        for _cid, (ev, box) in list(self._pending.items()):
            box.append(err)
            ev.set()
        self._pending.clear()

    # High-level operations (the API calls these) ---------------------------------
    def set_mode(self, mode: Mode) -> None:
        self.command(SetMode(mode=mode))
        self.mode = mode

    def set_tracer(self, tracer: dict) -> None:
        with self.config_lock:
            self.command(SetTracer(tracer=tracer))
            self._cfg = self._cfg.model_copy(
                update={"tracer": type(self._cfg.tracer)(**tracer)})
            self._keep()

    def patch_tracer(self, merge: Callable[[dict], dict]) -> None:
        """Read-modify-write of the thresholds under the config lock: ``merge(current)``
        returns the new (validated) thresholds; two sliders moved at once both land."""
        with self.config_lock:
            self.set_tracer(merge(self._cfg.tracer.model_dump()))

    def apply_config(self, cfg: RigConfig) -> None:
        """Replace the running configuration; kept for restarts only once the loop took it."""
        with self.config_lock:
            self.command(ApplyConfig(config=cfg.model_dump(mode="json")))
            self._cfg = cfg
            self.config_reverted = None
            self._failed_starts, self._revert_disproved = 0, None
            self._keep()

    def _keep(self) -> None:
        """Hand the running configuration to ``keep_config``; a failure to keep it is the
        appliance's fault line (the loop runs it all the same)."""
        if self.keep_config is None:
            return
        try:
            self.keep_config(self._cfg)
        except OSError as err:
            self.last_fault = (f"{KEEP_FAULT}: the change runs but will not last a restart "
                               f"of the appliance: {err.strerror or err}")
            return
        if self.last_fault is not None and self.last_fault.startswith(KEEP_FAULT):
            self.last_fault = None

    def restart_with_config(self, cfg: RigConfig, reason: str = "configuration",
                            timeout_s: float = 20.0) -> None:
        """Restart the loop process with ``cfg`` (a change the running loop cannot take):
        idle (parked) first, shut down (the runtime parks the robot), spawn with ``cfg`` (a
        latched e-stop is re-applied at start). If the new loop does not report within
        ``timeout_s`` or ends, the previous configuration is restored and restarted, and
        RestartFailed says why (the new loop's own fault message when it sent one)."""
        with self.config_lock, self._lock:
            if self._stopping.is_set() or self._proc is None:
                raise LoopUnavailable(f"loop process is {self.state}")
            old = self._cfg
            self._reverted_from = self._revert_proc = None  # the operator's choice now
            self._failed_starts, self._revert_disproved = 0, None
            self.config_restart = {"reason": reason, "state": "restarting", "error": None}
            self._planned_restart.set()
            try:
                self._end_process()
                self._cfg = cfg
                err = self._spawn_and_wait(timeout_s)
                if err is None:
                    self.config_restart["state"] = "done"
                    self._keep()
                    return
                self._cfg = old
                self._end_process()
                back = self._spawn_and_wait(timeout_s)
                msg = (f"the loop did not start with the new {reason}: {err}; the previous "
                       "configuration " + ("is running again" if back is None
                                           else f"did not come back either: {back}"))
                self.config_restart.update(state="failed", error=msg)
                raise RestartFailed(msg)
            finally:
                self._planned_restart.clear()

    def _end_process(self, timeout_s: float = 5.0) -> None:
        """Idle (parks), then shut the loop process down; terminate it if it hangs."""
        proc = self._proc
        if proc is not None and proc.is_alive():
            with contextlib.suppress(LoopUnavailable, CommandRefused):
                self.command(SetMode(mode=Mode.IDLE), timeout_s=1.0)
            self._shutdown_and_join(proc, timeout_s)
        self._fail_pending(LoopUnavailable("loop process restarting"))
        self._close_conns()

    def _shutdown_and_join(self, proc, timeout_s: float) -> None:
        """Ask the loop to shut down (its runtime parks the robot); terminate, then kill it
        if it does not end within timeout_s (+2 s, +1 s)."""
        with contextlib.suppress(Exception):
            self._send_nowait(Shutdown())
        proc.join(timeout_s)
        if proc.is_alive():
            proc.terminate()
            proc.join(2.0)
        if proc.is_alive():
            proc.kill()
            proc.join(1.0)

    def _close_conns(self) -> None:
        for conn in (self._cmd_conn, self._out_conn):
            if conn is not None:
                with contextlib.suppress(OSError):
                    conn.close()

    def _spawn_and_wait(self, timeout_s: float) -> str | None:
        """Spawn with the current config; None once it reports, else the reason."""
        self.loop_error = None
        self.latest_status = None
        self.latest_telemetry = None
        self._spawn()
        self.state = "restarting"
        proc = self._proc
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.state == "running":
                return None
            if not proc.is_alive():
                proc.join(0.5)
                time.sleep(0.2)  # the reader thread may still deliver its last words
                why = self.loop_error or f"loop process exited with code {proc.exitcode}"
                self.last_exit = f"loop process exited with code {proc.exitcode}"
                return why
            time.sleep(0.02)
        return f"no status from the loop within {timeout_s:.0f} s"

    def estop(self) -> bool:
        """Latch the e-stop. Returns True if the loop confirmed it; False if the loop is down
        (then the robot's own watchdog has stopped it and the restart re-applies the e-stop).
        """
        self._estops += 1
        self.estop_latched = True
        try:
            self.command(EStop(), timeout_s=1.0)
            self.mode = Mode.IDLE
            return True
        except LoopUnavailable:
            return False

    def reset_fault(self) -> None:
        """Clear the robot's fault and the e-stop latch -- unless an e-stop was pressed
        while the reset was on its way (another page, another operator): the loop may have
        taken the reset after it, so the e-stop is sent again and stays latched. The
        warning that settings are not kept stays: a reset does not keep them."""
        estops = self._estops
        self.command(ResetFault())
        if self._estops != estops:
            with contextlib.suppress(LoopUnavailable, CommandRefused):
                self.command(EStop(), timeout_s=1.0)
            self.mode = Mode.IDLE
            return
        self.estop_latched = False
        if self.last_fault is None or not self.last_fault.startswith(KEEP_FAULT):
            self.last_fault = None

    # ----------------------------------------------------------------- status
    def want_preview(self) -> None:
        self.preview_wanted.value = time.monotonic()

    def snapshot(self, timeout_s: float = 2.0) -> np.ndarray | None:
        """The camera's newest image as it came (BGR, no vision overlays), taken after this
        call; None when the loop delivers none within ``timeout_s`` (no camera frames)."""
        t0 = time.monotonic()
        self.raw_wanted.value = t0
        self.preview_wanted.value = t0
        end = t0 + timeout_s
        while time.monotonic() < end:
            got = self.ring.read_raw(t0)
            if got is not None:
                return got[2]
            time.sleep(0.01)
        return None

    @staticmethod
    def _priority(proc) -> dict[str, int | None]:
        """The loop process's nice value, its session group's and its tick thread's
        real-time priority (``app.priority``)."""
        alive = proc is not None and proc.is_alive()
        got = priority_of(proc.pid) if alive else Priority(None, None)
        return {"nice": got.nice, "group_nice": got.group_nice,
                "rt_priority": got.rt_priority}

    def status(self) -> dict[str, Any]:
        proc = self._proc
        st = self.latest_status
        return {
            "process": {
                "state": self.state,
                "pid": proc.pid if proc is not None else None,
                "alive": bool(proc is not None and proc.is_alive()),
                "restarts": self.restarts,
                "last_exit": self.last_exit,
                "uptime_s": (time.monotonic() - self.started_at) if self.started_at else None,
                **self._priority(proc),
                "config_restart": self.config_restart,
                "config_reverted": self.config_reverted,
            },
            "mode": self.mode.value,
            "estop_latched": self.estop_latched,
            "fault": self.last_fault,
            "loop": st.model_dump(mode="json") if st is not None else None,
            "channel": {
                "telemetry_received": self.channel.telemetry_received,
                "loop_posted": self.channel.loop_posted,
                "loop_dropped": self.channel.loop_dropped,
                "loop_rss_mb": self.channel.loop_rss_mb,
            },
            "hits": {k: v for k, v in self.hits.summary().items() if k != "recent"},
        }
