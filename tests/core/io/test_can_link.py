"""RobotLink <-> SimRobotNode back to back on the virtual bus (and on a real vcan0 when
PONGBOT_VCAN=1: ``sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0``).

Simulated-time tests are deterministic (threaded=False link, node.run_until); the real-time
ones run the node thread and the Notifier with generous timeouts.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
import uuid

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.clock import MonotonicClock, SimClock
from core.config import RigConfig
from core.frames import HitCommand, RobotStatus, Setpoint
from core.io.can_link import (
    LinkInitializationError,
    LinkOperationError,
    LinkSendError,
    LinkTimeoutError,
    RobotLink,
    RobotLinkError,
    open_bus,
)
from core.io.can_protocol import (
    FaultCode,
    NodeState,
    ResetResult,
    SetpointFrame,
    load_protocol,
)
from core.sim.robot_node import SimRobotNode

PROTO = load_protocol()
VCAN = os.environ.get("PONGBOT_VCAN") == "1"


def make_cfg(backend: str = "virtual") -> RigConfig:
    cfg = RigConfig()
    if backend == "virtual":
        cfg.can.channel = f"link-{uuid.uuid4().hex[:8]}"
    else:
        cfg.can.interface, cfg.can.channel = "socketcan", backend
    return cfg


BACKENDS = [
    "virtual",
    pytest.param("vcan0", marks=[pytest.mark.vcan, pytest.mark.skipif(
        not VCAN, reason="real vcan0 back-to-back runs only with PONGBOT_VCAN=1 "
                         "(needs a vcan0 interface; CI runs the virtual bus)")]),
]


# ------------------------------------------------------------------ simulated time
@pytest.fixture
def simpair():
    cfg = make_cfg()
    clock = SimClock()
    node = SimRobotNode(cfg, clock=clock)
    link = RobotLink(cfg, clock=clock, threaded=False).connect()
    yield cfg, clock, node, link
    link.disconnect()
    node.close()


def loop(clock, node, link, t_end, target=None, hb=True, dt=0.02):
    """The control loop's CAN side at 50 Hz on simulated time; returns the send errors
    (LinkSendError: frames that did not go out), as the runtime collects them."""
    errors = []
    while clock.now() < t_end - 1e-9:
        clock.advance(dt)
        node.run_until(clock.now())
        link.state()
        try:
            if hb:
                link.heartbeat()
            if target is not None:
                link.send_setpoint(Setpoint(*target, t_s=clock.now()))
        except LinkSendError as err:
            errors.append(str(err))
    return errors


def test_round_trip_on_simulated_time(simpair):
    cfg, clock, node, link = simpair
    assert link.state() is None
    loop(clock, node, link, 1.5, target=(0.3, 0.0, 0.35))
    s = link.state()
    assert s.status == RobotStatus.OK and s.fault_code == 0
    np.testing.assert_allclose(s.xyz_robot, [0.3, 0.0, 0.35], atol=0.005)
    # the state carries the robot's publication time (a cycle boundary) on our clock
    assert s.t_s <= clock.now()
    assert s.t_s / cfg.robot.cycle_s == pytest.approx(round(s.t_s / cfg.robot.cycle_s),
                                                        abs=1e-6)
    assert link.stats.bad_frames == {} and link.stats.frames_received > 100


def test_nan_refused_before_anything_is_sent(simpair):
    _cfg, _clock, _node, link = simpair
    n = link.stats.frames_sent
    with pytest.raises(ValueError, match="setpoint x is NaN"):
        link.send_setpoint(Setpoint(float("nan"), 0.0, 0.0, 0.1))
    with pytest.raises(ValueError, match="infinite"):
        link.send_setpoint(Setpoint(0.0, 0.0, float("inf"), 0.1))
    assert link.stats.frames_sent == n


def test_workspace_clamped_and_rate_limited(simpair):
    cfg, clock, node, link = simpair
    loop(clock, node, link, 0.1, target=(0.0, 0.0, 0.2))
    sent = link.send_setpoint(Setpoint(5.0, 0.0, 0.2, clock.now() + 0.02))
    assert sent.x_m < cfg.workspace.x_max_m                       # rate-limited first step
    assert sent.x_m <= 0.0 + cfg.workspace.v_max_mps * 0.02 + 1e-9
    assert link.stats.setpoints_clamped >= 1


def test_hit_command_timed_through_the_link(simpair):
    cfg, clock, node, link = simpair
    loop(clock, node, link, 0.2, target=(0.0, 0.0, 0.2))
    t_start = clock.now() + 0.1234
    link.send_hit(HitCommand(t_start))
    loop(clock, node, link, 0.8, target=(0.0, 0.0, 0.2))
    t_contact = t_start + cfg.robot.stroke_latency_s
    assert node.model.paddle_at(t_contact)[1] == pytest.approx(0.0, abs=3e-3)
    assert node.model.paddle_at(t_contact + 0.05)[1] > 0.05
    with pytest.raises(ValueError, match="exceeds"):
        link.send_hit(HitCommand(clock.now() + 10.0))


def test_heartbeats_stop_robot_stops_and_latches(simpair):
    cfg, clock, node, link = simpair
    loop(clock, node, link, 0.06, target=(0.7, 0.0, 0.2))
    t_last = clock.now()
    loop(clock, node, link, 0.6, target=(0.7, 0.0, 0.2), hb=False)
    s = link.state()
    assert s.status == RobotStatus.FAULT and s.fault_code == FaultCode.HEARTBEAT_LOSS
    assert node.fault_log[0][0] - t_last <= cfg.robot.watchdog_s + cfg.robot.cycle_s + 1e-9
    assert s.xyz_robot[0] < 0.6                                    # stopped short


def test_estop_during_motion_then_reset(simpair):
    _cfg, clock, node, link = simpair
    loop(clock, node, link, 0.3, target=(-0.6, 0.0, 0.2))
    link.estop()
    loop(clock, node, link, 0.36, target=(-0.6, 0.0, 0.2))
    assert link.state().status == RobotStatus.ESTOP
    x = link.state().xyz_robot[0]
    loop(clock, node, link, 1.0, target=(0.6, 0.0, 0.2))           # refused
    assert link.state().xyz_robot[0] == pytest.approx(x, abs=0.1)
    link.reset_fault()
    loop(clock, node, link, 1.1, target=(0.6, 0.0, 0.2))
    assert link.status().reset_result == ResetResult.REFUSED       # e-stop still engaged
    link.release_estop()
    link.reset_fault()
    loop(clock, node, link, 1.2, target=(0.6, 0.0, 0.2))
    assert link.status().reset_result == ResetResult.ACCEPTED
    loop(clock, node, link, 2.5, target=(0.6, 0.0, 0.2))
    assert link.state().xyz_robot[0] == pytest.approx(0.6, abs=0.01)


def test_corrupted_frames_counted_and_ignored(simpair):
    cfg, clock, node, link = simpair
    loop(clock, node, link, 0.2)
    good = link.state()
    rogue = open_bus(cfg.can)
    fb_id = PROTO.frame_id("FEEDBACK")
    for arb, data in [(fb_id, bytes(3)),                                   # wrong DLC
                      (0x321, bytes(8)),                                   # unknown ID
                      (fb_id, bytes([0xFF, 0x7F, 0, 0, 0, 0, 0, 0]))]:     # x out of range
        rogue.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False,
                               timestamp=clock.now() + 0.001))
    rogue.shutdown()
    assert link.state().t_s == good.t_s                # nothing new accepted
    assert dict(link.stats.bad_frames) == {"wrong_dlc": 1, "unknown_id": 1, "out_of_range": 1}
    loop(clock, node, link, 0.3)
    assert link.state().t_s > good.t_s                 # and good frames still flow


def test_bus_goes_away_and_comes_back(simpair):
    _cfg, clock, node, link = simpair
    loop(clock, node, link, 0.2, target=(0.1, 0.0, 0.2))
    link._bus.shutdown()                               # the adapter vanishes under us
    loop(clock, node, link, 0.3, target=(0.1, 0.0, 0.2))   # the loop keeps running
    assert link.stats.send_errors + link.stats.receive_errors >= 1
    assert link.stats.reconnects >= 1                  # back-off elapsed: reconnected
    assert link.link_state == "ok"
    loop(clock, node, link, 0.5, target=(0.1, 0.0, 0.2))
    assert link.state().t_s > 0.45
    assert link.state().status == RobotStatus.OK


def test_long_outage_faults_robot_and_recovers_with_reset(simpair, monkeypatch):
    _cfg, clock, node, link = simpair
    import core.io.can_link as cl

    loop(clock, node, link, 0.2, target=(0.1, 0.0, 0.2))
    real_open = cl.open_bus

    def adapter_gone(*_a, **_k):
        raise LinkInitializationError("adapter unplugged")

    def dead(*_a, **_k):
        raise can.CanOperationError("bus-off")

    monkeypatch.setattr(cl, "open_bus", adapter_gone)
    link._bus.send = dead
    loop(clock, node, link, 0.6, target=(0.1, 0.0, 0.2))   # loop keeps running, no raise
    assert link.link_state == "fault" and "adapter unplugged" in link.stats.last_error
    assert node.fault_code == FaultCode.HEARTBEAT_LOSS    # the robot's own watchdog
    monkeypatch.setattr(cl, "open_bus", real_open)          # adapter back
    loop(clock, node, link, 3.0, target=(0.1, 0.0, 0.2))   # back-off <= 2 s
    assert link.link_state == "ok" and link.stats.reconnects == 1
    link.reset_fault()
    loop(clock, node, link, 3.1, target=(0.1, 0.0, 0.2))
    assert link.status().reset_result == ResetResult.ACCEPTED
    assert link.status().state == NodeState.ACTIVE


def test_lifecycle_errors():
    cfg = make_cfg()
    link = RobotLink(cfg)
    with pytest.raises(LinkOperationError, match="not connected"):
        link.heartbeat()
    assert link.link_state == "disconnected"
    bad = make_cfg()
    bad.can.interface = "no-such-interface"
    with pytest.raises(LinkInitializationError, match="no-such-interface"):
        RobotLink(bad).connect()
    assert issubclass(LinkTimeoutError, RobotLinkError)
    with RobotLink(cfg) as link2, pytest.raises(LinkTimeoutError):
        link2.wait_for_state(timeout_s=0.1)
    assert not link2.is_connected


# ------------------------------------------------------------------ property
coord = st.floats(min_value=-3.0, max_value=3.0, allow_nan=False)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(coord, coord, coord, st.floats(0.002, 0.08)), min_size=2,
                max_size=40))
def test_property_sent_setpoints_respect_limits(seq):
    cfg = make_cfg()
    clock = SimClock(1.0)
    sniff = open_bus(cfg.can)
    ws = cfg.workspace
    with RobotLink(cfg, clock=clock, threaded=False) as link:
        returned = []
        for x, y, z, dt in seq:
            clock.advance(dt)
            returned.append(link.send_setpoint(Setpoint(x, y, z, t_s=clock.now())))
    frames = []
    while (m := sniff.recv(0.0)) is not None:
        p = PROTO.decode(m)
        if isinstance(p, SetpointFrame):
            frames.append((m.timestamp, np.array([p.x_m, p.y_m, p.z_m])))
    sniff.shutdown()
    assert len(frames) == len(returned)
    lo = np.array([ws.x_min_m, ws.y_min_m, ws.z_min_m])
    hi = np.array([ws.x_max_m, ws.y_max_m, ws.z_max_m])
    v_prev, prev = np.zeros(3), None
    for (_t, xyz), sp in zip(frames, returned, strict=True):
        np.testing.assert_allclose(xyz, sp.as_array(), atol=0.6e-4)   # 0.1 mm quantum
        assert np.all(xyz >= lo - 1e-9) and np.all(xyz <= hi + 1e-9)
        a = sp.as_array()
        if prev is not None:
            dt = sp.t_s - prev.t_s
            v = (a - prev.as_array()) / dt
            assert np.all(np.abs(v) <= ws.v_max_mps + 1e-6)
            assert np.all(np.abs(v - v_prev) / dt <= ws.a_max_mps2 * (1 + 1e-6) + 1e-6)
            v_prev = v
        prev = sp


# ------------------------------------------------------------------ real time
@pytest.fixture(params=BACKENDS)
def rtpair(request):
    cfg = make_cfg(request.param)
    clock = MonotonicClock()
    node = SimRobotNode(cfg, clock=clock).start()
    link = RobotLink(cfg, clock=clock).connect()
    yield cfg, clock, node, link
    link.disconnect()
    node.close()


def rt_loop(link, seconds, target=None, hb=True):
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        with contextlib.suppress(LinkSendError):
            if hb:
                link.heartbeat()
            if target is not None:
                link.send_setpoint(Setpoint(*target))
        time.sleep(0.02)


def test_real_time_back_to_back(rtpair):
    cfg, _clock, node, link = rtpair
    # plumbing test: a busy CI box may stall this thread > 100 ms; that is not under test here
    node.watchdog_s = 1.0
    s0 = link.wait_for_state(timeout_s=2.0)
    n0 = link.stats.frames_received
    t0 = time.monotonic()
    rt_loop(link, 1.0, target=(0.2, 0.0, 0.3))
    rate = (link.stats.frames_received - n0) / (time.monotonic() - t0)
    s = link.state()
    assert s.t_s > s0.t_s and s.status == RobotStatus.OK
    np.testing.assert_allclose(s.xyz_robot, [0.2, 0.0, 0.3], atol=0.03)
    assert rate > 0.5 / cfg.robot.cycle_s             # ~71 feedback/s (+ status); generous


def test_real_time_heartbeat_loss(rtpair):
    cfg, _clock, node, link = rtpair
    link.wait_for_state(timeout_s=2.0)
    rt_loop(link, 0.3, target=(0.1, 0.0, 0.2))
    t_last = time.monotonic()
    rt_loop(link, 0.6, target=(0.1, 0.0, 0.2), hb=False)
    s = link.state()
    assert s.status == RobotStatus.FAULT and s.fault_code == FaultCode.HEARTBEAT_LOSS
    assert node.fault_log[0][0] - t_last <= cfg.robot.watchdog_s + 0.3   # busy machine margin


def test_real_time_receiver_death_reconnects(rtpair):
    cfg, _clock, _node, link = rtpair
    if cfg.can.interface != "virtual":
        pytest.skip("closing the adapter under the link is simulated on the virtual bus")
    link.wait_for_state(timeout_s=2.0)
    link._bus.shutdown()                      # recv in the Notifier thread now raises
    deadline = time.monotonic() + 3.0
    while link.stats.reconnects == 0 and time.monotonic() < deadline:
        with contextlib.suppress(LinkSendError):
            link.heartbeat()
        time.sleep(0.02)
    assert link.stats.receive_errors + link.stats.send_errors >= 1
    assert link.stats.reconnects >= 1 and link.link_state == "ok"
    t = link.state().t_s
    rt_loop(link, 0.2)
    assert link.state().t_s > t
    assert math.isfinite(t)


def test_injected_buses_and_feedback_age():
    # the runtime's way: one bus object each for node and link, simulated time
    cfg = make_cfg()
    clock = SimClock()
    nb, lb = open_bus(cfg.can), open_bus(cfg.can)
    node = SimRobotNode(cfg, bus=nb, clock=clock)
    with RobotLink(cfg, bus=lb, clock=clock, threaded=False) as link:
        assert link.feedback_age_s() == math.inf
        loop(clock, node, link, 0.2)
        assert 0.0 <= link.feedback_age_s() < cfg.robot.cycle_s + 1e-9
        clock.advance(0.5)                       # robot silent (not run)
        assert link.feedback_age_s() > 0.5 and link.link_state == "ok"
    assert not lb._is_shutdown                   # an injected bus is not ours to close
    nb.shutdown()
    lb.shutdown()


def test_limiter_reseeded_from_robot_after_bus_fault(simpair):
    _cfg, clock, node, link = simpair
    loop(clock, node, link, 0.5, target=(0.0, 0.0, 0.2))
    real = link._bus.send

    def dead(*_a, **_k):
        raise can.CanOperationError("bus-off")

    link._bus.send = dead
    # while the bus is down the limiter would walk toward the far target...
    for _ in range(2):
        clock.advance(0.02)
        with pytest.raises(LinkSendError, match=r"not sent: .*bus-off"):
            link.send_setpoint(Setpoint(0.7, 0.0, 0.2, clock.now()))
    assert link.link_state == "fault"
    link._bus.send = real
    clock.advance(0.2)                           # back-off elapses; reconnect on next call
    node.run_until(clock.now())
    sent = link.send_setpoint(Setpoint(0.7, 0.0, 0.2, clock.now()))
    # ...but the first setpoint after recovery starts again from where the robot is
    robot_x = link.state().xyz_robot[0]
    assert abs(sent.x_m - robot_x) <= link.cfg.workspace.v_max_mps * 0.2 + 1e-9


# ------------------------------------------------------------------ feedback plausibility
def _feedback(x: float, y: float, z: float, counter: int, t: float) -> can.Message:
    from core.io.can_protocol import FeedbackFrame

    return PROTO.encode(FeedbackFrame(x, y, z, counter, False), timestamp=t)


def test_feedback_outside_any_reachable_position_is_refused(simpair):
    cfg, clock, node, link = simpair
    loop(clock, node, link, 0.3, target=(0.0, 0.0, 0.2))
    good = link.state()
    n = node._fb_counter
    rogue = open_bus(cfg.can)
    rogue.send(_feedback(1.9, -1.9, 1.9, (n + 1) & 0xFF, clock.now()))  # valid per the DBC
    rogue.shutdown()
    s = link.state()
    np.testing.assert_allclose(s.xyz_robot, good.xyz_robot)
    assert link.stats.bad_frames["implausible"] == 1
    assert "outside the workspace" in link.stats.last_error
    # and the limiter is not reseeded from it: the next setpoint starts where the robot is
    clock.advance(0.3)                                        # silent longer than watchdog_s
    sent = link.send_setpoint(Setpoint(0.0, 0.0, 0.2, clock.now()))
    np.testing.assert_allclose(sent.as_array(), [0.0, 0.0, 0.2], atol=0.01)


def test_repeated_and_older_feedback_is_not_fresh(simpair):
    cfg, clock, node, link = simpair
    loop(clock, node, link, 0.3, target=(0.0, 0.0, 0.2))
    n = node._fb_counter
    rogue = open_bus(cfg.can)
    t0 = clock.now()
    rogue.send(_feedback(0.30, 0.0, 0.3, (n + 1) & 0xFF, t0))
    assert link.state().xyz_robot[0] == pytest.approx(0.30)
    rogue.send(_feedback(0.10, 0.0, 0.3, n, t0 + 0.001))         # overtaken: older counter
    assert link.state().xyz_robot[0] == pytest.approx(0.30)
    clock.advance(0.2)
    rogue.send(_feedback(0.30, 0.0, 0.3, (n + 1) & 0xFF, clock.now()))  # frozen: same again
    s = link.state()
    assert s.t_s == pytest.approx(t0)                          # not taken as news
    assert link.feedback_age_s() == pytest.approx(0.2)
    assert link.stats.bad_frames["stale_feedback"] == 2
    assert "repeated" in link.stats.last_error
    rogue.shutdown()


def test_a_robot_that_restarts_its_counter_is_followed_again(simpair):
    cfg, clock, node, link = simpair
    loop(clock, node, link, 0.3, target=(0.0, 0.0, 0.2))
    n = node._fb_counter
    rogue = open_bus(cfg.can)
    base = (n - 100) & 0xFF                                     # far behind: a restart
    for i in range(5):
        clock.advance(cfg.robot.cycle_s)
        rogue.send(_feedback(0.05 * i, 0.0, 0.3, (base + i) & 0xFF, clock.now()))
        link.state()
    rogue.shutdown()
    assert link.stats.bad_frames["stale_feedback"] == 3         # FEEDBACK_RESYNC refusals
    assert link.state().xyz_robot[0] == pytest.approx(0.20)     # then followed


def test_a_broken_sender_timestamp_is_taken_as_now(simpair):
    cfg, clock, node, link = simpair
    loop(clock, node, link, 0.3, target=(0.0, 0.0, 0.2))
    n = node._fb_counter
    rogue = open_bus(cfg.can)
    rogue.send(_feedback(0.1, 0.0, 0.3, (n + 1) & 0xFF, float("nan")))
    rogue.shutdown()
    assert link.state().t_s == clock.now() and link.feedback_age_s() == 0.0


def test_receive_oserror_in_poll_mode_is_a_link_fault(simpair):
    _cfg, _clock, _node, link = simpair

    def unplugged(*_a, **_k):
        raise OSError(19, "No such device")

    link._bus.recv = unplugged
    assert link.state() is None                        # no exception into the caller
    assert link.link_state == "fault" and "No such device" in link.fault
    assert link.stats.receive_errors == 1


def test_an_earlier_hit_command_replans_the_stroke(simpair):
    cfg, clock, node, link = simpair
    loop(clock, node, link, 0.2, target=(0.0, 0.0, 0.2))
    link.send_hit(HitCommand(clock.now() + 0.5))
    loop(clock, node, link, 0.22, target=(0.0, 0.0, 0.2))
    t_start = clock.now() + 0.1                         # re-planned earlier
    link.send_hit(HitCommand(t_start))
    loop(clock, node, link, 1.2, target=(0.0, 0.0, 0.2))
    assert node.running is False and node.bad_frames == {}      # nothing refused, no crash
    lat = cfg.robot.stroke_latency_s
    assert node.model.paddle_at(t_start + lat)[1] == pytest.approx(0.0, abs=3e-3)
    assert node.model.paddle_at(t_start + lat + 0.05)[1] > 0.05
    # one stroke, not two: the first command's start (0.7 s) passes with the paddle home
    assert node.model.paddle_at(0.2 + 0.5 + lat + 0.05)[1] == pytest.approx(0.0, abs=3e-3)


def test_after_a_fault_reset_the_setpoints_start_from_the_robot(simpair):
    """While the robot held in fault the host's setpoints (refused) walked on toward the
    target; the first one after the reset starts again from where the robot is."""
    cfg, clock, node, link = simpair
    loop(clock, node, link, 0.3, target=(-0.6, 0.0, 0.2))
    link.estop()
    loop(clock, node, link, 0.4, target=(-0.6, 0.0, 0.2))
    x_held = link.state().xyz_robot[0]
    loop(clock, node, link, 1.0, target=(0.7, 0.0, 0.2))            # refused, limiter walks
    assert link._last_sent.x_m > x_held + 0.5
    link.release_estop()
    link.reset_fault()
    clock.advance(0.02)
    node.run_until(clock.now())
    sent = link.send_setpoint(Setpoint(0.7, 0.0, 0.2, clock.now()))
    assert abs(sent.x_m - link.state().xyz_robot[0]) <= cfg.workspace.v_max_mps * 0.02 + 1e-6


# ------------------------------------------------------------------ faults reach the caller
def _enobufs(*_a, **_k):
    import errno

    raise can.CanOperationError("Transmit buffer full", error_code=errno.ENOBUFS)


def test_a_frame_the_adapter_did_not_send_is_not_reported_as_sent(simpair):
    """Bus-off / no ACK on SocketCAN: every send fails with ENOBUFS. send_setpoint used to
    return the setpoint as if sent; now it raises with the cause, and so does every send
    while the link is in fault (the runtime puts the message in the status faults)."""
    _cfg, clock, node, link = simpair
    loop(clock, node, link, 0.2, target=(0.1, 0.0, 0.2))
    n_sent = link.stats.frames_sent
    link._bus.send = _enobufs
    clock.advance(0.02)
    with pytest.raises(LinkSendError, match=r"not sent: send failed: Transmit buffer full"
                                            r".*no node acknowledges.*bus-off"):
        link.send_setpoint(Setpoint(0.1, 0.0, 0.2, clock.now()))
    assert link.link_state == "fault"
    assert "Transmit buffer full" in link.fault_reason
    # during the back-off nothing is tried, and nothing is pretended
    for send in (lambda: link.send_setpoint(Setpoint(0.1, 0.0, 0.2, clock.now())),
                 link.heartbeat, lambda: link.send_hit(HitCommand(clock.now() + 0.1))):
        with pytest.raises(LinkSendError, match="Transmit buffer full"):
            send()
    assert link.estop() is False and link.reset_fault() is False      # bool API kept
    assert link.stats.frames_sent == n_sent and link.stats.send_errors == 1
    assert link.stats.fault_episodes == 1
    del link._bus.send                                   # the adapter sends again
    errors = loop(clock, node, link, 0.6, target=(0.1, 0.0, 0.2))
    assert 0 < len(errors) <= 6                          # until the 50 ms back-off is over
    assert link.link_state == "ok" and link.fault_reason is None
    assert loop(clock, node, link, 0.7, target=(0.1, 0.0, 0.2)) == []


def _error_frame(classes: int) -> can.Message:
    return can.Message(arbitration_id=classes, is_error_frame=True, data=bytes(8),
                       is_extended_id=False)


def test_error_frames_are_counted_by_class_and_bus_off_faults_the_link(simpair):
    cfg, clock, node, link = simpair
    loop(clock, node, link, 0.2, target=(0.0, 0.0, 0.2))
    rogue = open_bus(cfg.can)
    for _ in range(3):
        rogue.send(_error_frame(0x20))                          # CAN_ERR_ACK
    link.state()
    assert dict(link.stats.bad_frames) == {"error_ack": 3}
    assert link.link_state == "ok"                              # ACK errors: not a fault
    assert ("no acknowledgement: robot off, wrong bitrate or missing termination"
            in link.stats.last_by_kind["error_ack"])
    rogue.send(_error_frame(0x40))                              # CAN_ERR_BUSOFF
    link.state()
    assert link.stats.bad_frames["error_busoff"] == 1
    assert link.link_state == "fault" and "bus-off" in link.fault_reason
    assert "error_ack" in link.stats.last_by_kind                # its reason is kept too
    with pytest.raises(LinkSendError, match="not sent: CAN error frame: bus-off"):
        link.heartbeat()
    clock.advance(0.5)                       # no reopening: that does not restart it
    link.state()
    assert link.link_state == "fault" and link.stats.reconnects == 0
    rogue.shutdown()
    clock.advance(0.02)
    node.run_until(clock.now())              # the robot's frames flow again
    link.state()
    assert link.link_state == "ok" and link.fault_reason is None
    assert loop(clock, node, link, clock.now() + 0.2, target=(0.0, 0.0, 0.2)) == []


def test_another_host_on_the_bus_is_two_masters(simpair):
    from core.io.can_protocol import HostHeartbeatFrame

    cfg, clock, node, link = simpair
    loop(clock, node, link, 0.2)
    received, by_type = link.stats.frames_received, dict(link.stats.by_type)
    rogue = open_bus(cfg.can)
    rogue.send(PROTO.encode(SetpointFrame(0.5, 0.0, 0.5, 1), timestamp=clock.now()))
    rogue.send(PROTO.encode(HostHeartbeatFrame(9), timestamp=clock.now()))
    rogue.shutdown()
    link.state()
    assert link.stats.bad_frames == {"other_host": 2}
    assert link.stats.last_by_kind["other_host"].startswith(
        "another host on the bus sends HOST_HEARTBEAT: two masters")
    assert link.stats.frames_received == received and dict(link.stats.by_type) == by_type


def test_our_own_frames_echoed_are_not_another_host():
    cfg = make_cfg()
    cfg.can.receive_own_messages = True
    clock = SimClock()
    node = SimRobotNode(cfg, clock=clock)
    try:
        with RobotLink(cfg, clock=clock, threaded=False) as link:
            assert loop(clock, node, link, 0.3, target=(0.0, 0.0, 0.2)) == []
            link.state()
            assert link.stats.frames_sent > 20 and link.stats.bad_frames == {}
            assert len(link._own) == 0                 # every one came back and was ours
            other = open_bus(cfg.can)
            other.send(PROTO.encode(SetpointFrame(0.5, 0.0, 0.5, 1), timestamp=clock.now()))
            other.shutdown()
            link.state()
            assert link.stats.bad_frames == {"other_host": 1}
    finally:
        node.close()


def test_echoes_taken_far_behind_are_still_ours_within_the_window():
    """A receiver 300 frames behind (0.6 s of heartbeats: the process stalled) still knows
    every echo as ours; it knew only the newest 64. An echo taken after OWN_ECHO_WINDOW_S is
    another host's."""
    from core.io.can_link import OWN_ECHO_WINDOW_S

    cfg = make_cfg()
    cfg.can.receive_own_messages = True
    clock = SimClock()
    with RobotLink(cfg, clock=clock, threaded=False) as link:
        for _ in range(300):  # the counter wraps: the same frame twice in the window
            link.heartbeat()
            clock.advance(0.002)
        link.poll()
        assert link.stats.frames_sent == 300 and link.stats.bad_frames == {}
        assert len(link._own) == 0
        link.heartbeat()
        clock.advance(OWN_ECHO_WINDOW_S + 0.1)
        link.poll()
        assert link.stats.bad_frames == {"other_host": 1}
        assert len(link._own) == 0


def test_the_own_frames_registry_ages_out_and_forgets_a_frame_not_sent():
    from core.io.can_link import _OwnFrames

    own = _OwnFrames(window_s=1.0)
    a, b = (0x100, b"\x01"), (0x100, b"\x02")
    own.add(a, 0.0)
    own.add(a, 0.5)
    own.add(b, 0.6)
    own.discard(b)                      # the send failed
    assert len(own) == 2 and not own.take(b, 0.7)
    assert own.take(a, 0.7)             # the first a's echo
    assert own.take(a, 1.4)             # the second a's, within 1 s of its send
    assert not own.take(a, 1.4) and len(own) == 0
    own.add(a, 2.0)
    assert not own.take(a, 3.1) and len(own) == 0  # aged out


def test_an_echo_handled_before_the_send_returns_is_still_ours():
    """The threaded link's receiver can take the echo while ``bus.send`` is still
    returning (a busy process): the frame must be known as ours before it goes out. Here
    the bus hands the echo to the link inside ``send``, the race decided the bad way."""
    cfg = make_cfg()
    cfg.can.receive_own_messages = True
    with RobotLink(cfg, clock=SimClock(), threaded=False) as link:
        bus, send = link._bus, link._bus.send

        def send_echo_first(msg, timeout=None):
            link._on_frame(msg)  # the receiver thread, before send returns
            return send(msg, timeout=timeout)

        bus.send = send_echo_first
        for _ in range(5):
            link.heartbeat()
        assert link.stats.bad_frames == {}
        assert len(link._own) == 0  # each key taken by its echo


# ------------------------------------------------------------------ adapter receive stamps
def test_the_adapters_receive_stamp_is_used_when_plausible():
    """A real adapter (socketcan) stamps frames on receipt (time.time() epoch); the link
    used its own arrival time instead (Python's scheduling: up to tens of ms late). Now the
    stamp is moved onto the link's clock -- unless it is implausible."""
    from can.interfaces.virtual import VirtualBus

    cfg = make_cfg()
    clock = MonotonicClock()
    adapter = VirtualBus(channel=cfg.can.channel)                  # receive stamps, like
    robot = VirtualBus(channel=cfg.can.channel, preserve_timestamps=True)   # socketcan
    with RobotLink(cfg, bus=adapter, clock=clock, threaded=False) as link:
        def feed(counter: int, stamp: float) -> tuple[float, float]:
            t_before = clock.now()
            robot.send(_feedback(0.0, 0.0, 0.3, counter, stamp))
            return t_before, link.state().t_s

        t_before, t_s = feed(1, time.time() - 0.3)      # received 0.3 s before we look
        assert t_s == pytest.approx(t_before - 0.3, abs=0.05)
        for counter, stamp in ((2, time.time() + 5.0),    # in the future
                               (3, time.time() - 50.0),   # another time base (boot)
                               (4, 0.0), (5, float("nan"))):
            t_before, t_s = feed(counter, stamp)
            assert t_before <= t_s <= clock.now()         # taken as arrival
    robot.shutdown()
    adapter.shutdown()


def test_only_host_clock_stamps_are_trusted():
    from can.interfaces.socketcan import SocketcanBus
    from can.interfaces.virtual import VirtualBus

    from core.io.can_link import bus_stamps_on_host_clock

    assert bus_stamps_on_host_clock(SocketcanBus.__new__(SocketcanBus))   # kernel stamps
    assert bus_stamps_on_host_clock(VirtualBus.__new__(VirtualBus))
    # an adapter with its own clock (pcan, kvaser, ...): its stamps drift against ours
    class PcanLike(can.BusABC):
        def __init__(self):   # no adapter behind it
            pass

        def send(self, msg, timeout=None):
            pass

    assert not bus_stamps_on_host_clock(PcanLike())


# ------------------------------------------------------------------ opening the bus
@pytest.mark.parametrize(("exc", "words"), [
    (NameError("name 'canGetNumberOfChannels' is not defined"),
     r"cannot open CAN bus kvaser/0: NameError: name 'canGetNumberOfChannels' is not "
     r"defined \(the adapter's driver library"),
    (OSError(97, "Address family not supported by protocol"),
     r"cannot open CAN bus kvaser/0: OSError: .*Address family.*no SocketCAN"),
    (RuntimeError("something else"), r"cannot open CAN bus kvaser/0: RuntimeError: "
                                     r"something else$"),
])
def test_any_error_opening_the_bus_is_a_clear_initialization_error(monkeypatch, exc, words):
    def broken_driver(**_kw):
        raise exc

    monkeypatch.setattr(can, "Bus", broken_driver)
    cfg = make_cfg()
    cfg.can.interface, cfg.can.channel = "kvaser", "0"
    with pytest.raises(LinkInitializationError, match=words):
        RobotLink(cfg).connect()


def test_adapter_options_reach_the_bus_and_cannot_override_the_keys(monkeypatch):
    """``can.options``: an adapter's own keyword arguments (slcan's tty_baudrate, ...)."""
    from pydantic import ValidationError

    from core.io.can_link import open_bus

    seen = {}

    def bus(**kw):
        seen.update(kw)
        raise OSError("stop here")

    monkeypatch.setattr(can, "Bus", bus)
    cfg = make_cfg()
    cfg.can.interface, cfg.can.channel = "slcan", "/dev/ttyACM0"
    cfg.can.options = {"tty_baudrate": 115200, "sleep_after_open": 0.5}
    with pytest.raises(LinkInitializationError):
        open_bus(cfg.can)
    assert seen["tty_baudrate"] == 115200 and seen["sleep_after_open"] == 0.5
    assert seen["interface"] == "slcan" and seen["bitrate"] == cfg.can.bitrate
    with pytest.raises(ValidationError, match=r"bitrate: set by can\.bitrate"):
        type(cfg.can).model_validate({"interface": "slcan", "options": {"bitrate": 5}})
