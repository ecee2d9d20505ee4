"""The simulated robot node on the virtual bus, on simulated time: cycle, watchdog, faults."""

from __future__ import annotations

import itertools
import math
import uuid

import can
import numpy as np
import pytest

from core.clock import MonotonicClock, SimClock
from core.config import RigConfig
from core.io.can_link import open_bus
from core.io.can_protocol import (
    EstopFrame,
    FaultCode,
    FaultResetFrame,
    FeedbackFrame,
    HitFrame,
    HostHeartbeatFrame,
    NodeState,
    ResetResult,
    SetpointFrame,
    StatusFrame,
    load_protocol,
)
from core.sim.robot_node import SimRobotNode

PROTO = load_protocol()


class Host:
    """A bare host on the bus: sends encoded frames stamped with the sim clock."""

    def __init__(self, cfg: RigConfig, clock: SimClock) -> None:
        self.bus = open_bus(cfg.can)
        self.clock = clock
        self.hb = 0

    def send(self, payload) -> None:
        self.bus.send(PROTO.encode(payload, timestamp=self.clock.now()))

    def raw(self, arb_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False,
                                  timestamp=self.clock.now()))

    def heartbeat(self) -> None:
        self.hb = (self.hb + 1) & 0xFF
        self.send(HostHeartbeatFrame(self.hb))

    def frames(self) -> list:
        out = []
        while (m := self.bus.recv(0.0)) is not None:
            out.append((m.timestamp, PROTO.decode(m)))
        return out


@pytest.fixture
def sim():
    cfg = RigConfig()
    cfg.can.channel = f"node-{uuid.uuid4().hex[:8]}"
    clock = SimClock()
    node = SimRobotNode(cfg, clock=clock)
    host = Host(cfg, clock)
    yield cfg, clock, node, host
    node.close()
    host.bus.shutdown()


def drive(clock, node, host, t_end, sp=None, hb=True, dt=0.02):
    """The host's loop at 50 Hz: heartbeat (+ setpoint), node runs to each frame time."""
    while clock.now() < t_end - 1e-9:
        clock.advance(dt)
        node.run_until(clock.now())
        if hb:
            host.heartbeat()
        if sp is not None:
            host.send(SetpointFrame(*sp, sequence=0))


def test_feedback_every_cycle_with_counter(sim):
    cfg, clock, node, host = sim
    drive(clock, node, host, 0.7)
    fbs = [(t, f) for t, f in host.frames() if isinstance(f, FeedbackFrame)]
    ts = np.array([t for t, _ in fbs])
    np.testing.assert_allclose(np.diff(ts), cfg.robot.cycle_s, atol=1e-9)
    counters = [f.counter for _, f in fbs]
    assert all((b - a) % 256 == 1 for a, b in itertools.pairwise(counters))
    assert node.state == NodeState.IDLE


def test_feedback_every_feedback_period():
    """A robot that reports every second cycle (feedback_period_s 28 ms): FEEDBACK 28 ms
    apart, its counter still consecutive, and it still follows a setpoint."""
    cfg = RigConfig()
    cfg.robot.feedback_period_s = 2 * cfg.robot.cycle_s
    cfg.can.channel = f"node-{uuid.uuid4().hex[:8]}"
    clock = SimClock()
    node = SimRobotNode(cfg, clock=clock)
    host = Host(cfg, clock)
    try:
        drive(clock, node, host, 1.5, sp=(0.1, 0.0, 0.2))
        fbs = [(t, f) for t, f in host.frames() if isinstance(f, FeedbackFrame)]
    finally:
        node.close()
        host.bus.shutdown()
    ts = np.array([t for t, _ in fbs])
    np.testing.assert_allclose(np.diff(ts), 2 * cfg.robot.cycle_s, atol=1e-9)
    assert all((b.counter - a.counter) % 256 == 1 for (_, a), (_, b) in itertools.pairwise(fbs))
    assert fbs[-1][1].x_m == pytest.approx(0.1, abs=0.005)


def test_setpoint_moves_robot_and_goes_active(sim):
    _cfg, clock, node, host = sim
    drive(clock, node, host, 1.5, sp=(0.3, 0.0, 0.3))
    assert node.state == NodeState.ACTIVE
    np.testing.assert_allclose(node.model.feedback_xyz, [0.3, 0.0, 0.3], atol=0.01)
    last_fb = [f for _, f in host.frames() if isinstance(f, FeedbackFrame)][-1]
    assert last_fb.x_m == pytest.approx(0.3, abs=0.01)


def test_heartbeat_loss_stops_and_latches(sim):
    cfg, clock, node, host = sim
    drive(clock, node, host, 0.06, sp=(0.7, 0.0, 0.2))          # start a long move
    t_last = clock.now()
    drive(clock, node, host, 0.8, sp=(0.7, 0.0, 0.2), hb=False)  # loop alive, heartbeat gone
    assert node.state == NodeState.FAULT and node.fault_code == FaultCode.HEARTBEAT_LOSS
    t_fault = node.fault_log[0][0]
    assert t_fault - t_last <= cfg.robot.watchdog_s + cfg.robot.cycle_s + 1e-9
    # controlled stop: it held near where it was at the fault, far short of the target
    x_fault = node.model.feedback_at(t_fault)[0]
    node.run_until(clock.now() + 0.5)
    assert abs(node.model.velocity_xyz[0]) < 1e-2
    assert node.model.feedback_xyz[0] < 0.5
    assert node.model.feedback_xyz[0] == pytest.approx(x_fault, abs=0.15)


def test_stuck_heartbeat_counter_does_not_count(sim):
    _cfg, clock, node, host = sim
    for _ in range(15):
        clock.advance(0.02)
        node.run_until(clock.now())
        host.send(HostHeartbeatFrame(7))       # same counter every time
    assert node.fault_code == FaultCode.HEARTBEAT_LOSS


def test_stale_setpoints_fault(sim):
    _cfg, clock, node, host = sim
    drive(clock, node, host, 0.2, sp=(0.1, 0.0, 0.2))
    drive(clock, node, host, 0.5)                 # heartbeats continue, setpoints stop
    assert node.fault_code == FaultCode.STALE_SETPOINT


def test_reset_refused_while_cause_persists_then_accepted(sim):
    _cfg, clock, node, host = sim
    drive(clock, node, host, 0.2, sp=(0.1, 0.0, 0.2))
    drive(clock, node, host, 0.5, sp=(0.1, 0.0, 0.2), hb=False)
    assert node.fault_code == FaultCode.HEARTBEAT_LOSS
    host.send(FaultResetFrame())                  # heartbeat still missing
    drive(clock, node, host, 0.54, hb=False)
    assert node.reset_result == ResetResult.REFUSED and node.state == NodeState.FAULT
    drive(clock, node, host, 0.6)                 # heartbeat back
    host.send(FaultResetFrame())
    drive(clock, node, host, 0.64)
    assert node.reset_result == ResetResult.ACCEPTED and node.state == NodeState.IDLE
    status = [f for _, f in host.frames() if isinstance(f, StatusFrame)][-1]
    assert status.reset_result == ResetResult.ACCEPTED and status.fault_code == FaultCode.NONE


def test_setpoints_refused_while_faulted(sim):
    cfg, clock, node, host = sim
    host.send(EstopFrame(True))
    drive(clock, node, host, 0.3, sp=(0.5, 0.0, 0.2))
    assert node.state == NodeState.ESTOP and node.refused_setpoints > 0
    np.testing.assert_allclose(node.model.feedback_xyz, cfg.workspace.park_xyz_m, atol=1e-9)


def test_estop_during_motion_and_reset_needs_release(sim):
    cfg, clock, node, host = sim
    drive(clock, node, host, 0.08, sp=(-0.7, 0.0, 0.2))
    v = node.model.velocity_xyz[0]
    assert v < -0.5                                             # moving fast
    host.send(EstopFrame(True))
    x_cmd = node.model.feedback_xyz[0]
    drive(clock, node, host, 0.1, sp=(-0.7, 0.0, 0.2))
    assert node.state == NodeState.ESTOP and node.fault_code == FaultCode.ESTOP
    drive(clock, node, host, 1.0, sp=(-0.7, 0.0, 0.2))
    assert abs(node.model.velocity_xyz[0]) < 1e-9
    assert node.model.feedback_xyz[0] > -0.5                    # stopped well short
    # braking distance from the e-stop: at most v^2 / (2 a) plus one cycle of travel
    a = cfg.robot.actuator_a_max_mps2
    assert abs(node.model.feedback_xyz[0] - x_cmd) < (4 * v * v / (2 * a)) + abs(v) * 0.03
    host.send(FaultResetFrame())
    drive(clock, node, host, 1.04, sp=(-0.7, 0.0, 0.2))
    assert node.reset_result == ResetResult.REFUSED              # still engaged
    host.send(EstopFrame(False))
    host.send(FaultResetFrame())
    drive(clock, node, host, 1.08, sp=(-0.7, 0.0, 0.2))
    assert node.reset_result == ResetResult.ACCEPTED


def test_limit_violation_latches(sim):
    _cfg, clock, node, host = sim
    drive(clock, node, host, 0.1, sp=(0.1, 0.0, 0.2))
    drive(clock, node, host, 0.14, sp=(1.5, 0.0, 0.2))    # inside the DBC range, outside ws
    assert node.fault_code == FaultCode.LIMIT_VIOLATION
    host.send(FaultResetFrame())
    drive(clock, node, host, 0.18, sp=(1.5, 0.0, 0.2))
    assert node.reset_result == ResetResult.REFUSED
    drive(clock, node, host, 0.22, sp=(0.1, 0.0, 0.2))
    host.send(FaultResetFrame())
    drive(clock, node, host, 0.26, sp=(0.1, 0.0, 0.2))
    assert node.reset_result == ResetResult.ACCEPTED


def test_corrupted_frames_counted_and_ignored(sim):
    cfg, clock, node, host = sim
    sp_id = PROTO.frame_id("SETPOINT")
    host.raw(sp_id, bytes(5))                               # wrong DLC
    host.raw(0x555, bytes(8))                               # unknown ID
    host.raw(sp_id, bytes([0xFF, 0x7F, 0, 0, 0, 0, 0, 0]))  # x = 3.2767 m > 2 m
    drive(clock, node, host, 0.1)
    assert node.bad_frames == {"wrong_dlc": 1, "unknown_id": 1, "out_of_range": 1}
    assert node.state == NodeState.IDLE                     # nothing applied
    np.testing.assert_allclose(node.model.feedback_xyz, cfg.workspace.park_xyz_m, atol=1e-9)


def test_scheduled_hit_starts_at_requested_time(sim):
    cfg, clock, node, host = sim
    drive(clock, node, host, 0.1, sp=(0.0, 0.0, 0.2))
    t_send = clock.now()
    host.send(HitFrame(0.0831, False, 1))
    drive(clock, node, host, 0.5, sp=(0.0, 0.0, 0.2))
    t_contact = t_send + 0.0831 + cfg.robot.stroke_latency_s
    assert node.model.paddle_at(t_contact)[1] == pytest.approx(0.0, abs=3e-3)
    assert node.model.paddle_at(t_contact - 0.02)[1] < -0.01


def test_an_immediate_hit_starts_at_the_next_cycle_and_is_recorded(sim):
    """(The evaluation scores t_hit - t* from ``strokes_begun``, not from the host's plan.)"""
    _cfg, clock, node, host = sim
    drive(clock, node, host, 0.1, sp=(0.0, 0.0, 0.2))
    clock.advance(node.next_cycle_s - clock.now() - 0.005)  # 5 ms before a cycle
    t_send = clock.now()
    node.run_until(t_send)
    host.send(HitFrame(0.0, True, 1))
    drive(clock, node, host, 0.5, sp=(0.0, 0.0, 0.2))
    assert list(node.model.strokes_begun) == [pytest.approx(t_send + 0.005, abs=1e-9)]


def test_bus_error_latches_and_clears(sim):
    _cfg, clock, node, host = sim
    drive(clock, node, host, 0.1)
    node.break_bus(True)
    drive(clock, node, host, 0.2)
    assert node.fault_code == FaultCode.BUS_ERROR
    host.send(FaultResetFrame())
    drive(clock, node, host, 0.24)
    assert node.reset_result == ResetResult.REFUSED
    node.break_bus(False)
    drive(clock, node, host, 0.3)
    host.send(FaultResetFrame())
    drive(clock, node, host, 0.34)
    assert node.reset_result == ResetResult.ACCEPTED


def test_deterministic_replay(sim):
    def run(channel):
        cfg = RigConfig()
        cfg.can.channel = channel
        clock = SimClock()
        node = SimRobotNode(cfg, clock=clock)
        host = Host(cfg, clock)
        for k in range(60):
            clock.advance(0.02)
            node.run_until(clock.now())
            host.heartbeat()
            host.send(SetpointFrame(0.3 * np.sin(k / 9), 0.0, 0.2, sequence=k))
        out = node.model.paddle_xyz
        node.close()
        host.bus.shutdown()
        return out

    a = run(f"det-{uuid.uuid4().hex[:6]}")
    b = run(f"det-{uuid.uuid4().hex[:6]}")
    np.testing.assert_array_equal(a, b)


def test_real_time_thread_publishes_at_cycle():
    cfg = RigConfig()
    cfg.can.channel = f"rt-{uuid.uuid4().hex[:8]}"
    clock = MonotonicClock()
    host_bus = open_bus(cfg.can)
    with SimRobotNode(cfg, clock=clock) as node:
        node.start()
        t_end = clock.now() + 0.5
        n = 0
        while clock.now() < t_end:
            m = host_bus.recv(0.1)
            if m is not None and isinstance(PROTO.decode(m), FeedbackFrame):
                n += 1
        assert node.running
    host_bus.shutdown()
    # 0.5 s / 14 ms = 35.7 cycles; generous bounds for a busy machine
    assert 20 <= n <= 40


def test_a_late_real_time_node_plays_the_frames_at_their_arrival():
    """Real time, the node's own thread held up for 0.3 s (its host stalled it) while the
    host went on sending: the frames are played at their arrival (the sender's stamps, as a
    firmware's receive interrupt has them), before the cycles they preceded. The watchdog
    judges the setpoints' real spacing, and a hit's delay counts from when it came, not from
    when the thread got to it (it used to be both: stamped 0.31 s, stroke 60 ms late)."""
    from app_helpers import wait_for

    cfg = RigConfig()
    cfg.can.channel = f"late-{uuid.uuid4().hex[:8]}"
    clock = SimClock()   # moved by hand; the node's thread runs on it in real time
    host = Host(cfg, clock)
    sp = (0.0, 0.0, 0.2)
    try:
        with SimRobotNode(cfg, clock=clock) as node:
            host.heartbeat()
            host.send(SetpointFrame(*sp, sequence=0))
            node.start()
            wait_for(lambda: node.state == NodeState.ACTIVE, 5)
            with node._lock:   # the node's thread cannot run meanwhile
                for i in range(1, 31):
                    clock.set(i * 0.01)
                    host.heartbeat()
                    host.send(SetpointFrame(*sp, sequence=0))
                    if i == 20:
                        host.send(HitFrame(0.05, False, 1))
                clock.set(0.31)
            wait_for(lambda: node.frames_received >= 63 and node.model.t_s >= 0.308, 5)
            assert node.overruns >= 1 and node.state == NodeState.ACTIVE, node.fault_log
            assert node._last_sp_t == pytest.approx(0.30)
            clock.set(0.6)     # the host goes quiet: the stroke plays out, the robot faults
            wait_for(lambda: node.model.t_s >= 0.58, 5)
            # the first cycle more than watchdog_s after the last frames' arrival (0.30 s)
            (t_fault, code), = node.fault_log
            first = math.floor((0.30 + cfg.robot.watchdog_s) / cfg.robot.cycle_s + 1) \
                * cfg.robot.cycle_s
            assert code == FaultCode.HEARTBEAT_LOSS and t_fault == pytest.approx(first)
            t_contact = 0.20 + 0.05 + cfg.robot.stroke_latency_s
            assert node.model.paddle_at(t_contact)[1] == pytest.approx(0.0, abs=3e-3)
    finally:
        host.bus.shutdown()
