"""``RobotLink``: the host side of the robot CAN protocol on python-can.

Lifecycle (lerobot-style): ``connect()`` / ``disconnect()`` / ``is_connected`` / context
manager; calls on a link that is not connected raise :class:`LinkOperationError`.

* The bus comes from ``cfg.can`` (``interface``, ``channel``, ``bitrate``): ``virtual`` by
  default, any other python-can interface (``socketcan``, ``pcan``, ``kvaser``, ...) with no
  code change — or pass a ready ``bus``.
* Receiving: a python-can ``Notifier`` thread feeds ``_Receiver`` (threaded=True, real time),
  or ``poll()`` drains the bus in the caller's thread (threaded=False: deterministic
  simulated time; ``state()`` polls first). Bad frames are counted by kind
  (``stats.bad_frames``; the newest reason in ``stats.last_bad``, each kind's in
  ``stats.last_by_kind``) and ignored. CAN error frames are counted by their class
  (``error_ack``, ``error_busoff``, ... in words: ``can_protocol.describe_error_frame``); a
  bus-off one puts the link in fault until frames flow again. Host -> robot frames from the
  bus are another host driving the robot: ``other_host`` ("two masters").
* Sending: ``send_setpoint`` owns the policy and validates ONCE (``core.control.limits``:
  NaN/inf refused with ValueError, workspace clamp, velocity/acceleration limits with a
  stopping margin), then encodes (``core.io.can_protocol``, cantools, strict).
* Bus errors (send failure, bus-off, the receiver thread dying) put the link in the fault
  state (``fault_reason``, ``link_state == "fault"``), are counted in ``stats`` and the bus
  is reopened with exponential back-off on the next call (owned buses only). A frame that
  was not sent is never reported as sent: ``send_setpoint`` / ``send_hit`` / ``heartbeat``
  raise :class:`LinkSendError` naming the cause (``estop`` / ``reset_fault`` return False).
* Time: ``clock`` (core.clock) stamps everything; with a virtual bus that preserves sender
  timestamps (the buses ``open_bus`` makes) a feedback frame keeps the robot's publication
  time, so simulated time stays exact. On SocketCAN a frame keeps its receive time (the
  kernel's, ``time.time()`` epoch, in ``msg.timestamp``) moved onto our clock when plausible
  (not in the future, at most STAMP_MAX_AGE_S old); else, and on other adapters (their own
  clocks drift against ours), the time it reached the link.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import logging
import math
import queue
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field

import can
import numpy as np
from can.interfaces.virtual import VirtualBus

from core.clock import Clock, MonotonicClock
from core.config import CanConfig, RigConfig
from core.control.limits import SetpointLimiter
from core.frames import HitCommand, RobotState, RobotStatus, Setpoint
from core.io.can_protocol import (
    HOST_PAYLOADS,
    EstopFrame,
    FaultCode,
    FaultResetFrame,
    FeedbackFrame,
    FrameError,
    HitFrame,
    HostHeartbeatFrame,
    NodeState,
    Protocol,
    RobotHeartbeatFrame,
    SetpointFrame,
    StatusFrame,
    load_protocol,
    payload_name,
)


class RobotLinkError(Exception):
    """Base of the link's errors (like python-can's CanError)."""


class LinkInitializationError(RobotLinkError):
    """The bus could not be opened (bad interface/channel, driver missing, ...)."""


class LinkOperationError(RobotLinkError):
    """An operation was refused (e.g. the link is not connected)."""


class LinkTimeoutError(RobotLinkError):
    """Waiting for the robot timed out."""


class LinkSendError(LinkOperationError):
    """A frame was not sent (nothing went on the bus): the link is in fault or the adapter
    refused it; the message names the cause (``not sent: send failed: ...``)."""


#: python-can's bus logger (``BusABC.recv`` logs each received frame there).
_CAN_LOG = logging.getLogger("can.bus")
log = logging.getLogger(__name__)

MAX_HIT_DELAY_S = 6.5535
BACKOFF_START_S = 0.05
BACKOFF_MAX_S = 2.0
#: How far outside the workspace (m) a reported position may lie: the under-damped robot
#: overshoots an edge setpoint (0.14 m measured on the simulated robot for corner-to-corner
#: steps through the limiter); twice that beyond is not a position.
FEEDBACK_MARGIN_M = 0.3
#: Consecutive FEEDBACK frames with a counter behind the newest that are refused as
#: older frames before they are taken as a robot that restarted its counter.
FEEDBACK_RESYNC = 3
#: An adapter's receive stamp is used when it is at most this old at arrival (a stamp on
#: another time base, e.g. seconds since boot, is not) and not in the future by more than
#: STAMP_FUTURE_TOL_S (the two clocks are read a few microseconds apart).
STAMP_MAX_AGE_S = 1.0
STAMP_FUTURE_TOL_S = 0.002
#: With ``can.receive_own_messages``, a frame we sent is known as ours for this long: an
#: echo the receiver takes later (the process stalled that long) is taken as another host's.
OWN_ECHO_WINDOW_S = 2.0

_STATUS_MAP = {
    NodeState.IDLE: RobotStatus.PARKED,
    NodeState.ACTIVE: RobotStatus.OK,
    NodeState.FAULT: RobotStatus.FAULT,
    NodeState.ESTOP: RobotStatus.ESTOP,
}


class SimVirtualBus(VirtualBus):
    """python-can's virtual bus (same channels: interoperates with any ``VirtualBus``),
    sending a plain field copy of each frame instead of ``copy.deepcopy`` (about 10x cheaper;
    the simulated rig sends ~150 frames per simulated second). Sender timestamps are kept."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        ts = msg.timestamp if self.preserve_timestamps else time.time()
        data = bytes(msg.data)
        all_sent = True
        for q in self.channel:
            if q is self.queue and not self.receive_own_messages:
                continue
            m = can.Message(timestamp=ts, arbitration_id=msg.arbitration_id,
                            is_extended_id=msg.is_extended_id,
                            is_remote_frame=msg.is_remote_frame,
                            is_error_frame=msg.is_error_frame, channel=self.channel_id,
                            dlc=msg.dlc, data=data, is_fd=msg.is_fd,
                            is_rx=q is not self.queue, bitrate_switch=msg.bitrate_switch,
                            error_state_indicator=msg.error_state_indicator)
            try:
                q.put(m, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """As ``BusABC.recv``; a poll (``timeout=0``, simulated time) takes the queue's head
        directly (skipping frames the filters reject) without BusABC's timing loop."""
        if timeout != 0:
            return super().recv(timeout)
        self._check_if_open()
        while True:
            try:
                msg = self.queue.get_nowait()
            except queue.Empty:
                return None
            if self._matches_filters(msg):
                if _CAN_LOG.isEnabledFor(self.RECV_LOGGING_LEVEL):
                    _CAN_LOG.log(self.RECV_LOGGING_LEVEL, "Received: %s", msg)
                return msg

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if timeout == 0:                      # polling (simulated time): no Condition wait
            self._check_if_open()
            try:
                return self.queue.get_nowait(), False
            except queue.Empty:
                return None, False
        return super()._recv_internal(timeout)


def open_bus(can_cfg: CanConfig, channel: str | None = None) -> can.BusABC:
    """Open the configured python-can bus; LinkInitializationError naming the problem.
    ``virtual`` gives a :class:`SimVirtualBus` that preserves sender timestamps (simulated
    time survives the bus); anything else goes through ``can.Bus(interface=...)`` with
    ``can.options`` as the adapter's own keyword arguments."""
    kwargs: dict = {"interface": can_cfg.interface, "channel": channel or can_cfg.channel,
                    "receive_own_messages": can_cfg.receive_own_messages}
    try:
        if can_cfg.interface == "virtual":
            kwargs.pop("interface")
            return SimVirtualBus(preserve_timestamps=True, **kwargs)
        kwargs["bitrate"] = can_cfg.bitrate
        return can.Bus(**kwargs, **can_cfg.options)
    except Exception as err:  # a driver can raise anything (NameError, OSError, ...)
        raise LinkInitializationError(
            f"cannot open CAN bus {can_cfg.interface}/{kwargs['channel']}: "
            f"{type(err).__name__}: {err}{_open_hint(err)}") from err


def _open_hint(err: Exception) -> str:
    """A hint for the usual reasons an adapter does not open ("" when none applies)."""
    text = str(err).lower()
    code = getattr(err, "errno", None) or getattr(err, "error_code", None)
    if isinstance(err, (NameError, ImportError, AttributeError)) or "library" in text \
            or "not installed" in text or "no module" in text:
        return (" (the adapter's driver library or Python package is missing: install "
                "the vendor's driver)")
    if code == errno.EAFNOSUPPORT:
        return " (this kernel has no SocketCAN: modprobe can_raw; in Docker: --network host)"
    if code == errno.ENODEV or "no such device" in text:
        return " (no such interface: is the adapter plugged in? `ip link` lists them)"
    if "unknown interface type" in text:
        return " (not a python-can interface name: socketcan, pcan, kvaser, slcan, ...)"
    return ""


def _send_hint(err: Exception) -> str:
    """What a send failure usually means on a real bus ("" when nothing specific)."""
    code = getattr(err, "errno", None) or getattr(err, "error_code", None)
    text = str(err).lower()
    if code == errno.ENOBUFS or "buffer full" in text:
        return (" (transmit queue full: no node acknowledges -- robot off, wrong bitrate, "
                "missing termination -- or the controller is bus-off)")
    if code == errno.ENETDOWN or "network is down" in text:
        return (" (interface down, or bus-off without automatic restart: "
                "`ip -details link show`; set restart-ms)")
    return ""


def bus_preserves_timestamps(bus: can.BusABC) -> bool:
    return bool(getattr(bus, "preserve_timestamps", False))


def bus_stamps_on_host_clock(bus: can.BusABC) -> bool:
    """Whether the bus stamps received frames with this host's ``time.time()``: SocketCAN
    (the kernel's receive time) and python-can's virtual bus. Other adapters stamp with
    their own clock mapped onto epoch when opened, which drifts (crystal tolerance: a
    tenth of a second an hour) -- arrival time is the safer stamp there."""
    return isinstance(bus, VirtualBus) or type(bus).__module__.startswith(
        "can.interfaces.socketcan")


class _OwnFrames:
    """The frames we sent in the last ``window_s``, to recognise their echoes however far
    behind the receiver is (within the window; it used to be the newest 64 frames, 0.3 s
    of traffic): per frame (id, data) its send times, oldest first, and one queue in send
    order that ages them out. Not thread-safe: the link's lock guards it."""

    def __init__(self, window_s: float = OWN_ECHO_WINDOW_S) -> None:
        self.window_s = float(window_s)
        self._by_key: dict[tuple[int, bytes], deque[float]] = {}
        self._order: deque[tuple[float, tuple[int, bytes]]] = deque()

    def __len__(self) -> int:
        return sum(len(q) for q in self._by_key.values())

    def add(self, key: tuple[int, bytes], t_s: float) -> None:
        """``key`` is about to go out at ``t_s``."""
        self._age(t_s)
        self._by_key.setdefault(key, deque()).append(t_s)
        self._order.append((t_s, key))

    def discard(self, key: tuple[int, bytes]) -> None:
        """The newest ``key`` did not go out: no echo will come."""
        q = self._by_key.get(key)
        if q:
            q.pop()
            if not q:
                del self._by_key[key]

    def take(self, key: tuple[int, bytes], now_s: float) -> bool:
        """An echo of ``key`` arrived: True (and one send of it consumed) if it is ours."""
        self._age(now_s)
        q = self._by_key.get(key)
        if not q:
            return False
        q.popleft()
        if not q:
            del self._by_key[key]
        return True

    def _age(self, now_s: float) -> None:
        while self._order and self._order[0][0] < now_s - self.window_s:
            t, key = self._order.popleft()
            q = self._by_key.get(key)
            if q and q[0] <= t:  # not consumed by its echo already
                q.popleft()
                if not q:
                    del self._by_key[key]


@dataclass
class LinkStats:
    """Counters since construction."""

    frames_sent: int = 0
    frames_received: int = 0
    bad_frames: Counter = field(default_factory=Counter)   # kind -> count
    by_type: Counter = field(default_factory=Counter)      # payload type name -> count
    send_errors: int = 0
    receive_errors: int = 0
    reconnects: int = 0
    setpoints_clamped: int = 0
    last_error: str = ""   # the newest problem of any sort (a refused frame, a send failure)
    last_bad: str = ""     # the newest refused frame's reason (the runtime's bad-frame line)
    last_by_kind: dict = field(default_factory=dict)        # bad-frame kind -> newest reason
    fault_episodes: int = 0                                  # times the link went to fault

    def as_dict(self) -> dict:
        return {"frames_sent": self.frames_sent, "frames_received": self.frames_received,
                "bad_frames": dict(self.bad_frames), "by_type": dict(self.by_type),
                "send_errors": self.send_errors,
                "receive_errors": self.receive_errors, "reconnects": self.reconnects,
                "setpoints_clamped": self.setpoints_clamped, "last_error": self.last_error,
                "last_bad": self.last_bad, "last_by_kind": dict(self.last_by_kind),
                "fault_episodes": self.fault_episodes}

    def bad(self, kind: str, text: str) -> None:
        """Count a refused frame (caller holds the link's lock)."""
        self.bad_frames[kind] += 1
        self.last_error = self.last_bad = text
        self.last_by_kind[kind] = text


def _requires_connection(fn):
    @functools.wraps(fn)
    def wrapper(self: RobotLink, *args, **kwargs):
        if not self._connected:
            raise LinkOperationError(f"RobotLink.{fn.__name__}: not connected (call connect())")
        return fn(self, *args, **kwargs)

    return wrapper


class _Receiver(can.Listener):
    """Notifier callback: decode, count, keep the newest of each kind."""

    def __init__(self, link: RobotLink) -> None:
        self.link = link

    def on_message_received(self, msg: can.Message) -> None:
        self.link._on_frame(msg)

    def on_error(self, exc: Exception) -> None:
        self.link._on_receive_error(exc)


class RobotLink:
    """Host side of the robot protocol. See the module docstring."""

    def __init__(self, cfg: RigConfig, bus: can.BusABC | None = None,
                 clock: Clock | None = None, threaded: bool = True,
                 protocol: Protocol | None = None) -> None:
        self.cfg = cfg
        self.clock = clock or MonotonicClock()
        self.threaded = threaded
        self.protocol = protocol or load_protocol(cfg.can.dbc_file())
        self.limiter = SetpointLimiter(cfg.workspace)
        self._injected_bus = bus
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._connected = False
        self._lock = threading.Lock()
        self.stats = LinkStats()
        self.fault: str | None = None       # a fault that reopening the bus may clear
        self._bus_off: str | None = None    # a bus-off error frame; cleared by traffic
        # what we sent, to recognise our own frames when the bus echoes them
        self._own = _OwnFrames() if cfg.can.receive_own_messages else None
        self._backoff_s = BACKOFF_START_S
        self._next_attempt_s = 0.0
        self._last_reconnect_s = -math.inf
        self._reseed = False
        self._sender_stamps = False
        self._host_stamps = False
        self._feedback: tuple[float, FeedbackFrame] | None = None
        self._fb_backwards = 0  # consecutive FEEDBACK frames whose counter went back
        self._status: tuple[float, StatusFrame] | None = None
        self._robot_hb: tuple[float, RobotHeartbeatFrame] | None = None
        self._hb_counter = 0
        self._sp_seq = 0
        self._hit_seq = 0
        self._last_sent: Setpoint | None = None

    # ------------------------------------------------------------------ lifecycle
    def connect(self) -> RobotLink:
        if self._connected:
            return self
        self._open()
        self._connected = True
        return self

    def _open(self) -> None:
        self._bus = self._injected_bus if self._injected_bus is not None else open_bus(self.cfg.can)
        self._sender_stamps = bus_preserves_timestamps(self._bus)
        self._host_stamps = bus_stamps_on_host_clock(self._bus)
        if self.threaded:
            self._notifier = can.Notifier(self._bus, [_Receiver(self)], timeout=0.05)

    def _close(self) -> None:
        self._close_notifier_only()
        if self._bus is not None and self._injected_bus is None:
            with contextlib.suppress(Exception):
                self._bus.shutdown()
        self._bus = None

    def disconnect(self) -> None:
        if not self._connected:
            return
        self._close()
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    def __enter__(self) -> RobotLink:
        return self.connect()

    def __exit__(self, *exc) -> None:
        self.disconnect()

    @property
    def link_state(self) -> str:
        """``ok`` | ``fault`` | ``disconnected`` (telemetry's LoopStatus.can_state)."""
        if not self._connected:
            return "disconnected"
        return "fault" if self.fault_reason else "ok"

    @property
    def fault_reason(self) -> str | None:
        """Why the link is in fault now (None when it is not): a send or receive failure,
        an adapter that cannot be reopened, a bus-off error frame."""
        if not self._connected:
            return None
        return self.fault or self._bus_off

    # ------------------------------------------------------------------ faults
    def _set_fault(self, reason: str) -> None:
        with self._lock:
            if self.fault is None:
                self._note_fault(reason)
                now = self.clock.now()
                if now - self._last_reconnect_s < 1.0:   # flapping: back off further
                    self._backoff_s = min(self._backoff_s * 2, BACKOFF_MAX_S)
                else:
                    self._backoff_s = BACKOFF_START_S
                self._next_attempt_s = now + self._backoff_s
            self.fault = reason
            self.stats.last_error = reason

    def _note_fault(self, reason: str) -> None:
        """A new fault episode (the link was ok): counted and logged once."""
        if self.fault is None and self._bus_off is None:
            self.stats.fault_episodes += 1
            log.warning("CAN link fault: %s", reason)

    def _on_receive_error(self, exc: Exception) -> None:
        self.stats.receive_errors += 1
        self._set_fault(f"receive failed: {exc}")
        # The notifier keeps calling recv on a dead bus; do not spin while we wait.
        threading.Event().wait(0.02)

    def maintain(self) -> None:
        """Detect a dead receiver and reconnect with back-off (called by every operation;
        call it from the loop if it only reads)."""
        if not self._connected:
            return
        if (self.fault is None and self._notifier is not None
                and not all(t.is_alive() for t in self._notifier._readers
                            if isinstance(t, threading.Thread))):
            self._set_fault("receiver thread died")
        if self.fault is None or self.clock.now() < self._next_attempt_s:
            return
        if self._injected_bus is not None and self._bus is not None:
            # Cannot reopen a bus we were given: probe it by restarting the receiver.
            self._close_notifier_only()
        else:
            self._close()
        try:
            self._open()
        except LinkInitializationError as err:
            self._backoff_s = min(self._backoff_s * 2, BACKOFF_MAX_S)
            self._next_attempt_s = self.clock.now() + self._backoff_s
            self.stats.last_error = str(err)
            self.fault = f"reopening failed: {err}"
            return
        self.stats.reconnects += 1
        log.info("CAN link reopened after: %s", self.fault)
        self.fault = None
        self._last_reconnect_s = self.clock.now()

    def _close_notifier_only(self) -> None:
        if self._notifier is not None:
            with contextlib.suppress(Exception):
                self._notifier.stop(timeout=1.0)
            self._notifier = None

    # ------------------------------------------------------------------ receive
    def _on_frame(self, msg: can.Message) -> None:
        if not msg.is_error_frame and self._bus_off is not None:
            with self._lock:   # a frame arrived: the controller is back on the bus
                if self._bus_off is not None:
                    log.info("CAN bus-off over: frames flow again")
                    self._bus_off = None
        try:
            payload = self.protocol.decode(msg)
        except FrameError as err:
            with self._lock:
                self.stats.bad(err.kind, str(err))
                if err.kind == "error_busoff" and self._bus_off is None:
                    self._note_fault(str(err))
                    self._bus_off = str(err)
            return
        t = self._stamp(msg)
        with self._lock:
            if type(payload) in HOST_PAYLOADS:
                self._other_host(msg, payload)
                return
            if isinstance(payload, FeedbackFrame):
                why = self._feedback_problem(payload)
                if why is not None:
                    self.stats.bad(*why)
                    return
            self.stats.frames_received += 1
            self.stats.by_type[type(payload).__name__] += 1
            if isinstance(payload, FeedbackFrame):
                self._feedback = (t, payload)
            elif isinstance(payload, StatusFrame):
                self._status = (t, payload)
            elif isinstance(payload, RobotHeartbeatFrame):
                self._robot_hb = (t, payload)

    def _other_host(self, msg: can.Message, payload) -> None:
        """A host -> robot frame on the bus: ours echoed (``can.receive_own_messages``) or
        another host's -- two masters driving one robot. (Caller holds the lock.)"""
        if self._own is not None and self._own.take((msg.arbitration_id, bytes(msg.data)),
                                                    self.clock.now()):
            return
        self.stats.bad("other_host", f"another host on the bus sends {payload_name(payload)}: "
                       f"two masters (a second pongbot, or a can-check still running?)")

    def _stamp(self, msg: can.Message) -> float:
        """The frame's publication time on our clock. Sender stamps (the simulated rig's
        virtual bus) are kept; a host-clock receive stamp (``time.time()`` epoch: the
        kernel's on SocketCAN) is moved onto our clock when plausible; else arrival."""
        now = self.clock.now()
        ts = msg.timestamp
        if not math.isfinite(ts):   # a sender's broken stamp: the frame is still news now
            return now
        if self._sender_stamps:
            return ts
        if not self._host_stamps:
            return now
        t = ts - time.time() + now
        if now - STAMP_MAX_AGE_S <= t <= now + STAMP_FUTURE_TOL_S:
            return min(t, now)
        return now

    def _feedback_problem(self, f: FeedbackFrame) -> tuple[str, str] | None:
        """Why a decoded FEEDBACK frame is not taken as the robot's position, or None.

        * ``implausible``: a position no robot of this workspace can report (beyond
          FEEDBACK_MARGIN_M outside it; along +y the stroke's depth is added);
        * ``stale_feedback``: the counter (the robot increments it every cycle, mod 256) did
          not advance -- the same frame again (a frozen robot must not look alive) -- or went
          back (an older frame overtaken). FEEDBACK_RESYNC consecutive backward frames are a
          robot that restarted its counter: the next one is taken again.
        (Caller holds the lock.)"""
        ws, m = self.cfg.workspace, FEEDBACK_MARGIN_M
        y_hi = ws.y_max_m + self.cfg.robot.stroke_depth_m
        if not (ws.x_min_m - m <= f.x_m <= ws.x_max_m + m
                and ws.y_min_m - m <= f.y_m <= y_hi + m
                and ws.z_min_m - m <= f.z_m <= ws.z_max_m + m):
            return "implausible", (f"FEEDBACK: position ({f.x_m:.3f}, {f.y_m:.3f}, "
                                   f"{f.z_m:.3f}) m is more than {m} m outside the workspace")
        if self._feedback is None:
            return None
        prev = self._feedback[1].counter
        d = (f.counter - prev) & 0xFF
        if d == 0:
            return "stale_feedback", f"FEEDBACK: counter {f.counter} repeated (robot frozen?)"
        if d >= 128:
            self._fb_backwards += 1
            if self._fb_backwards <= FEEDBACK_RESYNC:
                return "stale_feedback", (f"FEEDBACK: counter {f.counter} is behind "
                                          f"{prev} (an older frame)")
        self._fb_backwards = 0
        return None

    @_requires_connection
    def poll(self) -> int:
        """Drain every frame waiting on the bus in this thread (threaded=False mode)."""
        if self.threaded:
            return 0
        self.maintain()
        n = 0
        while self._bus is not None:
            try:
                msg = self._bus.recv(timeout=0.0)
            except (can.CanError, OSError) as err:  # bus-off, adapter unplugged (ENODEV)
                self.stats.receive_errors += 1
                self._set_fault(f"receive failed: {err}")
                break
            if msg is None:
                break
            self._on_frame(msg)
            n += 1
        return n

    @_requires_connection
    def state(self) -> RobotState | None:
        """The newest robot feedback (t_s = its publication time on our clock) with the
        newest status and fault code; None before the first feedback frame."""
        if not self.threaded:
            self.poll()
        else:
            self.maintain()
        with self._lock:
            fb, st = self._feedback, self._status
        if fb is None:
            return None
        t, f = fb
        status = RobotStatus.PARKED if st is None else _STATUS_MAP[st[1].state]
        code = 0 if st is None else int(st[1].fault_code)
        return RobotState(t_s=t, xyz_robot=np.array([f.x_m, f.y_m, f.z_m]), status=status,
                          fault_code=code, stroke_active=f.stroke)

    def feedback_age_s(self) -> float:
        """Seconds since the newest feedback was published (inf before the first one): a
        silent robot shows here, not as a bus fault."""
        with self._lock:
            fb = self._feedback
        return math.inf if fb is None else self.clock.now() - fb[0]

    def status(self) -> StatusFrame | None:
        """The newest STATUS frame (state, fault code, estop, reset result)."""
        with self._lock:
            return None if self._status is None else self._status[1]

    def robot_heartbeat(self) -> RobotHeartbeatFrame | None:
        with self._lock:
            return None if self._robot_hb is None else self._robot_hb[1]

    def wait_for_state(self, timeout_s: float = 1.0) -> RobotState:
        """Block (real time) until a feedback frame arrived; LinkTimeoutError otherwise."""
        ev = threading.Event()
        deadline = MonotonicClock().now() + timeout_s
        while MonotonicClock().now() < deadline:
            s = self.state()
            if s is not None:
                return s
            ev.wait(0.005)
        raise LinkTimeoutError(f"no robot feedback within {timeout_s} s")

    # ------------------------------------------------------------------ send
    def _send(self, payload) -> None:
        """Put one frame on the bus; LinkSendError (the cause) when it did not go out."""
        self.maintain()
        reason = self.fault_reason
        if reason is not None or self._bus is None:
            raise LinkSendError(f"not sent: {reason or 'no bus'}")
        msg = self.protocol.encode(payload, timestamp=self.clock.now())
        key = (msg.arbitration_id, bytes(msg.data))
        if self._own is not None:
            # before the send: its echo can reach the receiver thread before send returns
            with self._lock:   # the receiver thread looks through it
                self._own.add(key, self.clock.now())
        try:
            self._bus.send(msg, timeout=0.01)
        except (can.CanError, OSError, ValueError) as err:
            if self._own is not None:
                with self._lock:
                    self._own.discard(key)   # no echo will come
            self.stats.send_errors += 1
            reason = f"send failed: {err}{_send_hint(err)}"
            self._set_fault(reason)
            raise LinkSendError(f"not sent: {reason}") from err
        self.stats.frames_sent += 1

    @_requires_connection
    def send_setpoint(self, sp: Setpoint) -> Setpoint:
        """Validate once (NaN/inf -> ValueError; workspace; v/a limits with a stopping
        margin), encode, send. Returns the setpoint that was sent (limited, t_s = now when
        sp.t_s is 0). When it did not go out (the link is in fault, the adapter refused it)
        LinkSendError names the cause, and the next one starts again from the robot."""
        xyz = self.limiter.validate(sp.as_array())
        t = sp.t_s if sp.t_s > 0 else self.clock.now()
        last = self._last_sent
        if (last is None or t - last.t_s > self.cfg.robot.watchdog_s
                or self.limiter.position is None or self._reseed):
            # (Re)start from where the robot is: it held still while we were silent, or it
            # never got what we meant to send while the bus was down.
            self._reseed = False
            st = self.state()
            start = st.xyz_robot if st is not None else xyz
            self.limiter.reset(start, t)
        out = self.limiter.apply(xyz, t)
        if float(np.max(np.abs(out - xyz))) > 1e-9:
            self.stats.setpoints_clamped += 1
        self._sp_seq = (self._sp_seq + 1) & 0xFF
        sent = Setpoint(float(out[0]), float(out[1]), float(out[2]), t)
        try:
            self._send(SetpointFrame(sent.x_m, sent.y_m, sent.z_m, self._sp_seq))
        except LinkSendError:
            self._reseed = True   # the robot never got it: restart from where it is
            raise
        self._last_sent = sent
        return sent

    @_requires_connection
    def send_hit(self, cmd: HitCommand) -> float:
        """Start the stroke at cmd.t_start_s (our clock); in the past or now -> immediate.
        Returns the delay sent (s); LinkSendError when it did not go out."""
        if not math.isfinite(cmd.t_start_s):
            raise ValueError(f"hit start time is not finite ({cmd.t_start_s})")
        delay = cmd.t_start_s - self.clock.now()
        if delay > MAX_HIT_DELAY_S:
            raise ValueError(f"hit start {delay:.3f} s ahead exceeds the protocol's "
                             f"{MAX_HIT_DELAY_S} s")
        self._hit_seq = (self._hit_seq + 1) & 0xFF
        immediate = delay <= 0
        delay = 0.0 if immediate else round(delay, 4)
        self._send(HitFrame(delay, immediate, self._hit_seq))
        return delay

    @_requires_connection
    def heartbeat(self) -> int:
        """Send the next heartbeat counter (call once per control-loop step);
        LinkSendError when it did not go out."""
        self._hb_counter = (self._hb_counter + 1) & 0xFF
        self._send(HostHeartbeatFrame(self._hb_counter))
        return self._hb_counter

    def _try_send(self, payload) -> bool:
        try:
            self._send(payload)
        except LinkSendError as err:
            log.warning("CAN: %s %s", payload_name(payload), err)
            return False
        return True

    @_requires_connection
    def estop(self, engage: bool = True) -> bool:
        """Engage (or release, engage=False) the robot's emergency stop; False when the
        frame did not go out (``fault_reason`` says why)."""
        return self._try_send(EstopFrame(engage))

    def release_estop(self) -> bool:
        return self.estop(False)

    @_requires_connection
    def reset_fault(self) -> bool:
        """Ask the robot to clear its latched fault (it refuses while the cause persists:
        see status().reset_result). The next setpoint starts from where the robot is: it
        braked and held while the setpoints sent meanwhile were refused."""
        self._reseed = True
        return self._try_send(FaultResetFrame())

    # ------------------------------------------------------------------ helpers
    def robot_fault(self) -> FaultCode:
        st = self.status()
        return FaultCode.NONE if st is None else st.fault_code
