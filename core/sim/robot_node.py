"""The simulated robot as a CAN node: the robot side of ``configs/robot.dbc`` around a
:class:`core.sim.robot.RobotModel`, with its own watchdog and latched faults.

Two ways to run it (same frame handling, same cycle):

* real time — ``start()`` runs a thread at the 14 ms robot cycle on absolute deadlines.
  Frames are stamped on arrival, as a firmware's receive interrupt does: the sender's stamp
  on a bus that keeps it (the virtual buses ``open_bus`` makes), else ``clock.now()`` when
  received. Before each cycle the frames that arrived are handled in arrival order; a
  thread that fell behind (its host stalled it) plays the frames and the missed cycles in
  time order, so the watchdog judges when the host's frames came, not when this thread got
  to them. More than ``LATE_CYCLES`` late counts an overrun; more than ``MAX_CATCH_UP_S``
  behind, the missed cycles are skipped.
* simulated time — ``run_until(t_s)`` drains the frames on the bus, orders them by the
  sender's timestamp (the virtual buses ``open_bus`` makes preserve it) and plays frames
  and cycles in time order up to t_s, as fast as the CPU allows and deterministically.

Every cycle (t_c = t0 + k cycle_s) it: checks the watchdog, advances the model to t_c,
publishes FEEDBACK every ``robot.feedback_period_s`` (a whole number of cycles, every cycle
on the seed's robot: the planner's intermediate setpoint, counter, stroke flag; timestamp
t_c) and, every ``STATUS_EVERY`` cycles or on a change, STATUS and ROBOT_HEARTBEAT.

State machine (``NodeState``):
    IDLE   holding still; the first valid SETPOINT -> ACTIVE
    ACTIVE setpoints go to the model (latched at the next cycle)
    FAULT  latched ``FaultCode``: controlled stop (hold the current planner position),
           setpoints and hits refused
    ESTOP  as FAULT, code ESTOP
Faults: no host heartbeat with a *new* counter for watchdog_s once armed (the first
heartbeat or setpoint arms it) -> HEARTBEAT_LOSS; ACTIVE and no setpoint for watchdog_s ->
STALE_SETPOINT; a setpoint outside the workspace -> LIMIT_VIOLATION (not applied); a send
that fails -> BUS_ERROR; ESTOP engage -> ESTOP. FAULT_RESET is accepted (-> IDLE) only when
no cause persists (heartbeat fresh, setpoints fresh if the fault was STALE_SETPOINT, last
setpoint inside the workspace, last send succeeded, e-stop released); otherwise REFUSED.
A controlled stop brakes X, Y and Z at the actuator limit and holds; a hit stroke already in
progress completes its pre-programmed 200 ms profile, which ends where it started (cutting
it off would leave the paddle forward); new hit commands are refused while faulted.
"""

from __future__ import annotations

import heapq
import itertools
import math
import threading
from collections import Counter, deque

import can
import numpy as np

from core.clock import Clock, MonotonicClock
from core.config import RigConfig
from core.control.limits import SetpointLimiter
from core.io.can_link import bus_preserves_timestamps, open_bus
from core.io.can_protocol import (
    EstopFrame,
    FaultCode,
    FaultResetFrame,
    FeedbackFrame,
    FrameError,
    HitFrame,
    HostHeartbeatFrame,
    NodeState,
    Protocol,
    ResetResult,
    RobotHeartbeatFrame,
    SetpointFrame,
    StatusFrame,
    load_protocol,
)
from core.sim.robot import RobotModel

#: STATUS and ROBOT_HEARTBEAT period, in robot cycles (plus on every change).
STATUS_EVERY = 5
#: Quantisation tolerance of the workspace check (the protocol has 0.1 mm resolution).
LIMIT_TOL_M = 1e-3
#: Real time: a node thread this many cycles late counts an overrun (it still catches up).
LATE_CYCLES = 3
#: Real time: a node thread this far behind (s; a debugger, a suspended machine) skips the
#: cycles it missed instead of replaying them.
MAX_CATCH_UP_S = 1.0


class SimRobotNode:
    """The robot side of the protocol (see the module docstring)."""

    def __init__(self, cfg: RigConfig, bus: can.BusABC | None = None,
                 clock: Clock | None = None, model: RobotModel | None = None,
                 protocol: Protocol | None = None) -> None:
        self.cfg = cfg
        self.clock = clock or MonotonicClock()
        self.protocol = protocol or load_protocol(cfg.can.dbc_file())
        self._own_bus = bus is None
        self.bus = bus if bus is not None else open_bus(cfg.can)
        self._sender_stamps = bus_preserves_timestamps(self.bus)
        t0 = self.clock.now()
        self.model = model if model is not None else RobotModel(cfg, t0_s=t0)
        self.cycle_s = cfg.robot.cycle_s
        self._feedback_every = cfg.robot.feedback_every_cycles()
        self.watchdog_s = cfg.robot.watchdog_s
        self._ws = SetpointLimiter(cfg.workspace)
        self._k = math.ceil((t0 - self.model.t0_s) / self.cycle_s - 1e-9)  # next cycle
        self._t_proc = t0              # frames before this time are handled "now"
        self._inbox: list[tuple[float, int, can.Message]] = []
        self._seq = itertools.count()
        # protocol state
        self.state = NodeState.IDLE
        self.fault_code = FaultCode.NONE
        self.reset_result = ResetResult.NONE
        self.estop_engaged = False
        self._armed = False
        self._last_hb_t = -math.inf
        self._last_hb_counter: int | None = None
        self._last_sp_t = -math.inf
        self._last_sp_outside = False
        self._send_failed = False
        self._fb_counter = 0
        self._robot_hb_counter = 0
        self._last_status: StatusFrame | None = None
        self.bad_frames: Counter = Counter()
        self.refused_setpoints = 0
        self.frames_received = 0
        self.frames_sent = 0
        self.overruns = 0
        self.fault_log: deque[tuple[float, FaultCode]] = deque(maxlen=1000)  # the newest
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.RLock()

    # ------------------------------------------------------------------ time helpers
    def _cycle_time(self, k: int) -> float:
        return self.model.t0_s + k * self.cycle_s

    @property
    def next_cycle_s(self) -> float:
        return self._cycle_time(self._k)

    # ------------------------------------------------------------------ simulated time
    def run_until(self, t_s: float) -> None:
        """Process the frames received so far and every robot cycle up to ``t_s``."""
        with self._lock:
            self._drain()
            self._play(t_s)
            self.model.advance(t_s)

    def _play(self, t_s: float) -> None:
        """Handle the queued frames and run the robot cycles up to ``t_s``, in time order
        (a frame that arrived at a cycle's instant goes first)."""
        while True:
            tc = self._cycle_time(self._k)
            t_frame = self._inbox[0][0] if self._inbox else math.inf
            if t_frame <= min(tc, t_s) + 1e-12:
                t_arr, _, msg = heapq.heappop(self._inbox)
                self._handle(msg, max(t_arr, self._t_proc))
                continue
            if tc <= t_s + 1e-12:
                self._cycle(tc)
                self._k += 1
                continue
            break
        self._t_proc = max(self._t_proc, t_s)

    def _drain(self, now: float | None = None) -> None:
        """Queue every frame waiting on the bus (``now``: real time, see ``_push``)."""
        while True:
            try:
                msg = self.bus.recv(timeout=0.0)
            except can.CanError:
                self._set_fault(FaultCode.BUS_ERROR, self._t_proc)
                return
            if msg is None:
                return
            self._push(msg, now)

    def _push(self, msg: can.Message, now: float | None = None) -> None:
        """Queue a received frame at its arrival: the sender's stamp on a bus that keeps
        it, else ``clock.now()``. In real time (``now`` given) a stamp later than ``now``
        (a sender on another time base) counts as arriving now."""
        t = msg.timestamp if self._sender_stamps else self.clock.now()
        if not math.isfinite(t):  # a sender's broken stamp: received now
            t = self.clock.now()
        if now is not None:
            t = min(t, now)
        heapq.heappush(self._inbox, (max(t, self._t_proc), next(self._seq), msg))

    # ------------------------------------------------------------------ real time
    def start(self) -> SimRobotNode:
        """Run the node in its own thread at the robot cycle (real time)."""
        if self._thread is not None:
            return self
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-robot-node", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def close(self) -> None:
        self.stop()
        if self._own_bus:
            self.bus.shutdown()

    def __enter__(self) -> SimRobotNode:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        with self._lock:   # start on the next cycle boundary from now (no catch-up burst)
            self._k = max(self._k, math.ceil((self.clock.now() - self.model.t0_s)
                                             / self.cycle_s - 1e-9))
        while not self._stop.is_set():
            due = self._cycle_time(self._k)          # absolute deadlines
            now = self.clock.now()
            if now < due:
                try:
                    msg = self.bus.recv(timeout=min(due - now, 0.05))
                except can.CanError:
                    with self._lock:
                        self._set_fault(FaultCode.BUS_ERROR, self.clock.now())
                    self._stop.wait(self.cycle_s)
                    continue
                if msg is not None:
                    with self._lock:
                        self._push(msg, self.clock.now())
                continue
            with self._lock:
                now = self.clock.now()
                if now - due > LATE_CYCLES * self.cycle_s:
                    self.overruns += 1
                if now - due > MAX_CATCH_UP_S:     # far behind: skip the missed cycles
                    self._k = math.floor((now - self.model.t0_s) / self.cycle_s + 1e-9)
                self._drain(now)    # the frames that waited while this thread was late
                self._play(now)

    # ------------------------------------------------------------------ frames
    def _handle(self, msg: can.Message, t: float) -> None:
        try:
            p = self.protocol.decode(msg)
        except FrameError as err:
            self.bad_frames[err.kind] += 1
            return
        try:
            self._act(p, t)
        except ValueError:  # a command the firmware cannot carry out: refused, counted
            self.bad_frames["refused"] += 1
            return
        self.frames_received += 1

    def _act(self, p, t: float) -> None:
        """Carry out one decoded host frame received at ``t``."""
        if isinstance(p, HostHeartbeatFrame):
            if p.counter != self._last_hb_counter:      # a stuck loop does not count
                self._last_hb_counter = p.counter
                self._last_hb_t = t
                self._armed = True
        elif isinstance(p, SetpointFrame):
            self._on_setpoint(p, t)
        elif isinstance(p, HitFrame):
            if self.state in (NodeState.IDLE, NodeState.ACTIVE):
                start = self._cycle_time(math.ceil((t - self.model.t0_s) / self.cycle_s
                                                   - 1e-9)) if p.immediate else t + p.delay_s
                self.model.start_stroke(max(start, self.model.t_s))
        elif isinstance(p, EstopFrame):
            self.estop_engaged = p.engage
            if p.engage:
                self._set_fault(FaultCode.ESTOP, t)
        elif isinstance(p, FaultResetFrame):
            self._on_reset(t)

    def _on_setpoint(self, p: SetpointFrame, t: float) -> None:
        xyz = np.array([p.x_m, p.y_m, p.z_m])
        self._last_sp_t = t
        if not self._armed:
            self._armed, self._last_hb_t = True, t
        self._last_sp_outside = not self._ws.inside(xyz, tol_m=LIMIT_TOL_M)
        if self.state in (NodeState.FAULT, NodeState.ESTOP):
            self.refused_setpoints += 1
            return
        if self._last_sp_outside:
            self.refused_setpoints += 1
            self._set_fault(FaultCode.LIMIT_VIOLATION, t)
            return
        self.model.command(self._ws.clamp_position(xyz), max(t, self.model.t_s))
        self.state = NodeState.ACTIVE

    def _causes(self, t: float) -> list[FaultCode]:
        causes = []
        if self.estop_engaged:
            causes.append(FaultCode.ESTOP)
        if self._armed and t - self._last_hb_t > self.watchdog_s:
            causes.append(FaultCode.HEARTBEAT_LOSS)
        if self.fault_code == FaultCode.STALE_SETPOINT and t - self._last_sp_t > self.watchdog_s:
            causes.append(FaultCode.STALE_SETPOINT)
        if self._last_sp_outside:
            causes.append(FaultCode.LIMIT_VIOLATION)
        if self._send_failed:
            causes.append(FaultCode.BUS_ERROR)
        return causes

    def _on_reset(self, t: float) -> None:
        if self.state not in (NodeState.FAULT, NodeState.ESTOP):
            self.reset_result = ResetResult.ACCEPTED
            return
        if self._causes(t):
            self.reset_result = ResetResult.REFUSED
            return
        self.reset_result = ResetResult.ACCEPTED
        self.state = NodeState.IDLE
        self.fault_code = FaultCode.NONE

    def _set_fault(self, code: FaultCode, t: float) -> None:
        if self.state in (NodeState.FAULT, NodeState.ESTOP):
            if code == FaultCode.ESTOP and self.state != NodeState.ESTOP:
                self.state, self.fault_code = NodeState.ESTOP, code   # e-stop overrides
                self.fault_log.append((t, code))
            return
        self.state = NodeState.ESTOP if code == FaultCode.ESTOP else NodeState.FAULT
        self.fault_code = code
        self.fault_log.append((t, code))
        # Controlled stop: brake at the actuator limit, then hold.
        self.model.stop(t)

    # ------------------------------------------------------------------ the cycle
    def _cycle(self, tc: float) -> None:
        # watchdog
        if self.state in (NodeState.IDLE, NodeState.ACTIVE):
            if self._armed and tc - self._last_hb_t > self.watchdog_s:
                self._set_fault(FaultCode.HEARTBEAT_LOSS, tc)
            elif self.state == NodeState.ACTIVE and tc - self._last_sp_t > self.watchdog_s:
                self._set_fault(FaultCode.STALE_SETPOINT, tc)
        self.model.advance(tc)
        if self._k % self._feedback_every == 0:
            fb = self.model.feedback_at(tc)
            self._fb_counter = (self._fb_counter + 1) & 0xFF
            self._publish(FeedbackFrame(float(fb[0]), float(fb[1]), float(fb[2]),
                                        self._fb_counter, self.model.stroke_active), tc)
        status = StatusFrame(self.state, self.estop_engaged, bool(self._causes(tc)),
                             self.fault_code, self.reset_result,
                             min(sum(self.bad_frames.values()), 255))
        if status != self._last_status or self._k % STATUS_EVERY == 0:
            self._publish(status, tc)
            self._last_status = status
            self._robot_hb_counter = (self._robot_hb_counter + 1) & 0xFF
            self._publish(RobotHeartbeatFrame(self._robot_hb_counter,
                                              self._last_hb_counter or 0), tc)

    def _publish(self, payload, tc: float) -> None:
        try:
            msg = self.protocol.encode(payload, timestamp=tc)
            self.bus.send(msg, timeout=0.01)
        except (can.CanError, OSError) as err:
            self._send_failed = True
            self.last_error = str(err)
            self._set_fault(FaultCode.BUS_ERROR, tc)
            return
        except ValueError:
            # e.g. the feedback out of the protocol's +-2 m range: never on a sane rig
            self.bad_frames["encode_error"] += 1
            return
        self._send_failed = False
        self.frames_sent += 1

    # ------------------------------------------------------------------ test hooks
    def break_bus(self, broken: bool = True) -> None:
        """Fault injection: make the node's sends fail (as on bus-off) until repaired."""
        self._broken = broken
        if broken:
            self._orig_send = self.bus.send

            def failing_send(*_a, **_k):
                raise can.CanOperationError("injected bus-off")

            self.bus.send = failing_send  # type: ignore[method-assign]
        elif hasattr(self, "_orig_send"):
            self.bus.send = self._orig_send  # type: ignore[method-assign]
