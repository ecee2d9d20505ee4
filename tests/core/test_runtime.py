"""RigRuntime: assembly on the simulated rig, simulated time, commands, real time."""

from __future__ import annotations

import gc
import os
import signal
import threading
import time

import numpy as np
import pytest
from app_helpers import proc_stat, wait_for  # tests/app: helpers, nothing of the app

from core.runtime import RigRuntime
from core.sim.launcher import Launcher
from core.sim.world import World
from core.telemetry import (
    EStop,
    HitEvent,
    LoopStatus,
    Mode,
    ResetFault,
    SetMode,
    SetTracer,
    Telemetry,
)


@pytest.fixture(scope="module")
def shot(request):
    from core.config import load_config

    return Launcher(load_config(), 11).tracks(1)[0]


def _world(rig, track):
    w = World(rig, gap_s=0.0)
    w.add_track(track, t_start_s=0.3)
    return w


def _run(rig, track, mode, seed=3):
    world = _world(rig, track)
    rt = RigRuntime(rig, realtime=False, seed=seed, world=world, mode=mode)
    with rt:
        recs = rt.advance(world.balls[0].crossing.t_s + 0.1)
    return rt, recs


def test_sim_time_run_produces_telemetry_hit_and_status(rig, shot):
    rt, recs = _run(rig, shot, Mode.EKF)
    tels = [r for r in recs if isinstance(r, Telemetry)]
    hits = [r for r in recs if isinstance(r, HitEvent)]
    stats = [r for r in recs if isinstance(r, LoopStatus)]
    assert len(tels) >= 30 and stats
    assert len(hits) == 1
    assert any(t.focus for t in tels)
    assert any(t.impact is not None for t in tels)
    # the paddle moved from park toward the predicted impact
    last = tels[-1]
    assert last.robot_xyz is not None
    c = rt.world.balls[0].crossing
    park = np.array(rig.workspace.park_xyz_m)
    moved = np.hypot(last.robot_xyz[0] - park[0], last.robot_xyz[2] - park[2])
    assert moved > 0.5 * np.hypot(c.x_m - park[0], c.z_m - park[2]) - 0.02
    assert rt.sent_hits  # the hit command went out


def test_the_status_says_how_many_images_the_markers_placed(rig, marker_rig, shot):
    """With reference.enabled the status carries the share of the newest images whose lens
    the markers placed (and why the last one they did not was refused); without, none."""
    rt, recs = _run(marker_rig, shot, Mode.EKF)
    st = rt.status().reference
    assert st is not None and st.images > 30 and st.share > 0.95
    tel = [r for r in recs if isinstance(r, Telemetry)]
    placed = [t.lens_source == "reference" for t in tel[-st.images:]]
    assert st.share == pytest.approx(sum(placed) / len(placed), abs=0.05)
    rt, _ = _run(rig, shot, Mode.EKF)
    assert rt.status().reference is None
    # the product looking for markers the hall does not have: 0 %, and why
    cfg = rig.model_copy(deep=True)
    cfg.reference.enabled = True
    rt, _ = _run(cfg, shot, Mode.EKF)
    st = rt.status().reference
    assert st.share == 0.0 and st.last_reject == "no marker in view"


def test_the_controller_learns_what_the_link_sent(rig, shot):
    """The arrival planner's robot-state estimate is driven by the setpoints the robot link
    actually sent (after its limiter), not by what the controller asked for."""
    world = _world(rig, shot)
    rt = RigRuntime(rig, realtime=False, seed=3, world=world, mode=Mode.EKF)
    sent, noted = [], []
    with rt:  # (the link exists once started)
        send = rt.link.send_setpoint

        def spy_send(sp):
            out = send(sp)
            sent.append(out)
            return out

        rt.link.send_setpoint = spy_send
        note = rt.loop.note_sent
        rt.loop.note_sent = lambda sp: (noted.append(sp), note(sp))
        rt.advance(world.balls[0].crossing.t_s + 0.1)
    step_sent = [s for s in sent if any(s is n for n in noted)]
    assert len(noted) > 30 and len(step_sent) == len(noted)
    t_last, xyz_last = rt.loop.controller.arrival._sent[-1]
    assert t_last == pytest.approx(noted[-1].t_s)
    assert np.allclose(xyz_last, noted[-1].as_array())


def test_a_dropout_park_reaches_the_controllers_planner(rig, shot):
    """The runtime parks the robot itself when the camera drops out; the controller's
    robot-state estimate must learn those setpoints too, not only the loop's own."""
    world = _world(rig, shot)
    rt = RigRuntime(rig, realtime=False, seed=3, world=world, mode=Mode.EKF)
    t_cross = world.balls[0].crossing.t_s
    park = np.array(rig.workspace.park_xyz_m)
    sent = []
    with rt:
        rt.advance(t_cross - 0.15)  # the robot is on its way to the ball
        _t, before = rt.loop.controller.arrival._sent[-1]
        assert np.hypot(*(before - park)[[0, 2]]) > 0.01
        send = rt.link.send_setpoint
        rt.link.send_setpoint = lambda sp: (sent.append((sp, send(sp))), sent[-1][1])[1]
        rt.camera.inject_dropout(rt.clock.now() - 0.1, rt.clock.now() + 5.0)
        rt.advance(rt.clock.now() + rig.camera.max_frame_age_s + 0.1)
        assert rt._camera_state == "dropout"
        t_last, xyz_last = rt.loop.controller.arrival._sent[-1]
    asked, out = sent[-1]
    assert np.allclose(asked.as_array(), park)  # the runtime's park command ...
    assert t_last == pytest.approx(out.t_s) and t_last > t_cross - 0.15
    assert np.allclose(xyz_last, out.as_array())  # ... as the link's limiter sent it


def test_sim_time_is_deterministic_for_a_seed(rig, shot):
    _, a = _run(rig, shot, Mode.KALMAN, seed=4)
    _, b = _run(rig, shot, Mode.KALMAN, seed=4)
    pa = [r.ball_xyz_robot for r in a if isinstance(r, Telemetry)]
    pb = [r.ball_xyz_robot for r in b if isinstance(r, Telemetry)]
    assert pa == pb
    ha = [r.model_dump() for r in a if isinstance(r, HitEvent)]
    hb = [r.model_dump() for r in b if isinstance(r, HitEvent)]
    assert ha == hb


def test_commands_and_refusals(rig, shot):
    rt = RigRuntime(rig, realtime=False, world=_world(rig, shot))
    with rt:
        rt.handle(SetMode(mode=Mode.POLY))
        rt.advance(0.05)
        assert rt.status().mode == Mode.POLY
        with pytest.raises(ValueError, match="max_chi2"):
            rt.handle(SetTracer(tracer={"max_chi2": -1}))
        assert rt.loop.vision.tracer_config.max_chi2 == rig.tracer.max_chi2
        with pytest.raises(ValueError, match="mode"):
            rt.handle({"cmd": "set_mode", "mode": "warp"})
        # identification is the experiment's, started by its own command, never a switch
        with pytest.raises(ValueError, match="POST /api/identify"):
            rt.handle(SetMode(mode=Mode.IDENTIFICATION))
        rt.advance(0.07)  # simulated time to advance to
        assert rt.status().mode == Mode.POLY
        rt.handle(EStop())
        with pytest.raises(ValueError, match="emergency stop"):
            rt.handle(SetMode(mode=Mode.KALMAN))
        rt.advance(0.1)
        assert rt.status().mode == Mode.IDLE
        rt.handle(ResetFault())
        rt.handle(SetMode(mode=Mode.KALMAN))
        rt.advance(0.15)
        assert rt.status().mode == Mode.KALMAN


def test_real_time_run_serves_balls_and_stops(rig):
    rt = RigRuntime(rig, realtime=True, seed=1, mode=Mode.EKF)
    rt.start()
    got, frozen = [], []
    stop = threading.Event()
    timer = threading.Timer(1.0, stop.set)
    timer.start()
    try:
        # (gc.get_freeze_count walks the frozen objects: once, not per record)
        rt.run(stop, lambda r: (got.append(r), frozen or frozen.append(gc.get_freeze_count())))
    finally:
        timer.cancel()
        rt.stop()
    # the objects alive at its start are out of the garbage collector's full passes while
    # it runs (a ~30-100 ms pause there stopped the robot on its setpoint watchdog), and
    # back in afterwards
    assert frozen and frozen[0] > 10_000 and gc.get_freeze_count() == 0
    tels = [r for r in got if isinstance(r, Telemetry)]
    assert len(tels) >= 20  # ~50 Hz frames for about a second (slack for a busy machine)
    assert any(isinstance(r, LoopStatus) for r in got)
    # the simulated camera is switched on at start: no dropout "since connecting" for the
    # machine's uptime (the monotonic clock) before its first frame
    faults = [f for r in got if isinstance(r, LoopStatus) for f in r.faults]
    assert not [f for f in faults if "camera" in f], faults
    assert all(r.camera_state == "ok" for r in got if isinstance(r, LoopStatus)), \
        [r.camera_state for r in got if isinstance(r, LoopStatus)]
    assert rt.world is not None and rt.world.balls  # the launcher keeps serving
    assert rt.preview() is not None


def test_lost_robot_feedback_parks_and_is_reported_until_it_returns(rig, shot):
    """A robot that stops reporting its position (the bus is fine) is a fault: the ball's
    robot-frame position needs it. The runtime parks, holds the loop's setpoints back and
    says so; when the reports return, the loop drives again."""
    from core.io.can_protocol import FeedbackFrame

    rig.can.feedback_timeout_s = 0.1  # (fresh per test) the episode ends before the ball
    world = _world(rig, shot)
    rt = RigRuntime(rig, realtime=False, seed=3, world=world, mode=Mode.EKF)
    park = np.array(rig.workspace.park_xyz_m)
    sent = []
    with rt:
        rt.advance(0.6)
        assert rt.status().can_state == "ok"
        publish = rt.node._publish
        rt.node._publish = lambda p, tc: None if isinstance(p, FeedbackFrame) else publish(p, tc)
        send = rt.link.send_setpoint
        rt.link.send_setpoint = lambda sp: (sent.append(sp), send(sp))[1]
        recs = rt.advance(0.6 + rig.can.feedback_timeout_s + 0.2)
        st = rt.status()
        assert st.can_state == "fault"
        lost = [f for f in st.faults if "no position feedback" in f]
        assert len(lost) == 1 and "can.feedback_timeout_s" in lost[0]   # once per episode
        late = [s for s in sent if s.t_s > 0.6 + rig.can.feedback_timeout_s + 0.02]
        assert late and all(np.allclose(s.as_array(), park) for s in late)
        assert any(isinstance(r, Telemetry) for r in recs)        # frames still processed
        rt.node._publish = publish
        rt.advance(rt.clock.now() + 0.1)
        assert rt.status().can_state == "ok"
        assert not np.allclose(sent[-1].as_array(), park)          # the loop drives again


def test_refused_can_frames_reach_the_status_faults(rig, shot):
    import can

    from core.io.can_link import open_bus

    world = _world(rig, shot)
    rt = RigRuntime(rig, realtime=False, seed=3, world=world, mode=Mode.EKF,
                    status_period_s=0.1)
    with rt:
        rt.advance(0.3)
        assert not any(f.startswith("can:") for f in rt.status().faults)
        rogue = open_bus(rig.can, channel=rt._buses[1].channel_id)
        for _ in range(4):
            rogue.send(can.Message(arbitration_id=0x321, data=bytes(8), is_extended_id=False,
                                   timestamp=rt.clock.now()))
        rogue.shutdown()
        recs = rt.advance(0.45)
    faults = [f for r in recs if isinstance(r, LoopStatus) for f in r.faults]
    assert [f for f in faults if f.startswith("can:")] == [
        "can: 4 bad frame(s) refused (last: unknown frame id=0x321)"]
    # the robot node saw them too, and says so in its STATUS
    assert [f for f in faults if f.startswith("robot:")] == [
        "robot: refused 4 frame(s) (its STATUS bad_frames = 4)"]


def test_a_robot_fault_is_named_and_not_blamed_on_the_bus(rig, shot):
    rt = RigRuntime(rig, realtime=False, seed=3, world=_world(rig, shot), mode=Mode.EKF)
    with rt:
        rt.advance(0.3)
        assert rt.status().robot_fault is None
        rt.link.heartbeat = lambda: None            # the host's heartbeats stop
        rt.advance(0.3 + rig.robot.watchdog_s + 0.1)
        st = rt.status()
    assert st.robot_status == "fault" and st.robot_fault == "HEARTBEAT_LOSS"
    assert st.can_state == "ok"


@pytest.mark.parametrize("auto", [True, False])
def test_a_watchdog_fault_after_a_host_stall_is_reset_automatically(rig, shot, auto):
    """A host stall longer than robot.watchdog_s (here: heartbeats held back 0.2 s) faults
    the robot (HEARTBEAT_LOSS); once the heartbeats flow again the runtime resets it, unless
    can.auto_reset_watchdog_faults is off (then it stays until the operator resets)."""
    rig.can.auto_reset_watchdog_faults = auto
    rt = RigRuntime(rig, realtime=False, seed=3, world=_world(rig, shot), mode=Mode.EKF)
    with rt:
        rt.advance(0.3)
        beat = rt.link.heartbeat
        rt.link.heartbeat = lambda: None
        rt.advance(0.3 + rig.robot.watchdog_s + 0.1)
        assert rt.status().robot_fault == "HEARTBEAT_LOSS"
        rt.link.heartbeat = beat
        rt.advance(rt.clock.now() + 1.2)
        st = rt.status()
        msgs = [f for f in st.faults if "reset automatically" in f]
    if auto:
        assert st.robot_status != "fault" and st.robot_fault is None, st
        assert rt.auto_resets >= 1 and len(msgs) == 1
    else:
        assert st.robot_fault == "HEARTBEAT_LOSS" and rt.auto_resets == 0 and not msgs


def test_no_automatic_reset_of_an_estop(rig, shot):
    rt = RigRuntime(rig, realtime=False, seed=3, world=_world(rig, shot), mode=Mode.EKF)
    with rt:
        rt.advance(0.3)
        rt.handle(EStop())
        rt.advance(1.5)
        st = rt.status()
    assert st.robot_status == "estop" and rt.auto_resets == 0


@pytest.mark.parametrize("gap_s", [0.15, 0.3, 0.45])
def test_a_camera_stall_short_of_a_dropout_holds_the_setpoint(rig, gap_s):
    """Frames missing for longer than robot.watchdog_s but shorter than
    camera.max_frame_age_s (a USB hiccup): the runtime re-sends the newest setpoint, so the
    robot's watchdog never latches STALE_SETPOINT (it did, with every gap above 0.1 s)."""
    assert rig.robot.watchdog_s < gap_s < rig.camera.max_frame_age_s
    rt = RigRuntime(rig, realtime=False, seed=0)
    with rt:
        rt.advance(1.0)
        rt.camera.inject_dropout(1.0, 1.0 + gap_s)
        faults = []
        for t in np.arange(1.05, 2.0, 0.05):
            rt.advance(float(t))
            faults.append(rt.status().robot_fault)
        st = rt.status()
    assert set(faults) == {None}, faults
    assert rt.holds >= 1 and rt.auto_resets == 0
    assert not [f for f in st.faults if "STALE_SETPOINT" in f], st.faults


def test_no_setpoint_is_held_through_an_estop(rig, shot):
    rt = RigRuntime(rig, realtime=False, seed=3, world=_world(rig, shot), mode=Mode.EKF)
    with rt:
        rt.advance(0.3)
        rt.handle(EStop())
        rt.camera.inject_dropout(0.3, 0.45)
        rt.advance(0.45)
        assert rt.holds == 0
        rt.handle(ResetFault())
        rt.advance(0.5)  # the camera is still stalled: nothing from before the stop
        assert rt.holds == 0


def test_the_heartbeat_goes_out_before_the_frames_work(rig, shot):
    """A slow frame (the first one, or a busy host) must not delay the heartbeat past the
    robot's watchdog: within a tick it is sent before the frame is processed."""
    rt = RigRuntime(rig, realtime=False, seed=3, world=_world(rig, shot), mode=Mode.EKF)
    calls: list[list[str]] = []
    with rt:
        beat, step, tick = rt.link.heartbeat, rt.loop.step, rt.tick
        rt.tick = lambda: (calls.append([]), tick())[1]
        rt.link.heartbeat = lambda: (calls[-1].append("heartbeat"), beat())[1]
        rt.loop.step = lambda *a: (calls[-1].append("frame"), step(*a))[1]
        rt.advance(0.5)
    both = [c for c in calls if "heartbeat" in c and "frame" in c]
    assert len(both) >= 3
    assert all(c.index("heartbeat") < c.index("frame") for c in both), both


def _jam_the_bus(rt):
    """The adapter refuses every frame from now on (a bus-off without restart): the link's
    own bus only, not reopened; returns the function that ends the jam."""
    import can

    bus, send, maintain = rt.link._bus, rt.link._bus.send, rt.link.maintain

    def refuse(msg, timeout=None):
        raise can.CanOperationError("Transmit buffer full [Error Code 105]")

    bus.send, rt.link.maintain = refuse, lambda: None

    def end():
        bus.send, rt.link.maintain = send, maintain
        rt.link.fault = None
    return end


def test_a_jammed_bus_is_reported_with_its_reason_once_per_status_period(rig, shot):
    rt = RigRuntime(rig, realtime=False, seed=3, world=_world(rig, shot), mode=Mode.EKF,
                    status_period_s=0.2)
    with rt:
        rt.advance(0.3)
        assert rt.status().can_error is None
        end = _jam_the_bus(rt)
        rt.advance(1.3)  # 50 frames, their setpoints, holds, heartbeats: all refused
        st = rt.status()
        faults = list(rt._faults)
        end()
    assert st.can_state == "fault" and "Transmit buffer full" in st.can_error
    assert "transmit queue full" in st.can_error  # the hint, in words
    same = [f for f in faults if f.startswith("can: setpoint:")]
    assert 1 <= len(same) <= 1.0 / 0.2 + 1, faults  # once per status period, not per frame


def test_an_estop_the_bus_refused_is_said_and_retried(rig, shot):
    rt = RigRuntime(rig, realtime=False, seed=3, world=_world(rig, shot), mode=Mode.EKF)
    with rt:
        rt.advance(0.3)
        end = _jam_the_bus(rt)
        rt.handle(EStop())
        assert any("e-stop NOT sent" in f for f in rt._faults)
        rt.advance(0.4)
        assert rt._estop_pending
        end()
        rt.advance(0.6)
        assert not rt._estop_pending
        assert any("e-stop sent to the robot (on a retry)" in f for f in rt._faults)
        assert rt.link.state().status == "estop"


def test_a_reset_the_bus_refused_is_refused_and_the_robot_stays_stopped(rig, shot):
    """Before, the loop cleared its e-stop and went on with setpoints the still latched
    robot refused, with only a log line; the operator's reset said "faults cleared"."""
    rt = RigRuntime(rig, realtime=False, seed=3, world=_world(rig, shot), mode=Mode.EKF)
    with rt:
        rt.advance(0.3)
        rt.handle(EStop())
        rt.advance(0.4)
        assert rt.link.state().status == "estop"
        end = _jam_the_bus(rt)
        with pytest.raises(ValueError, match="the reset did NOT reach the robot"):
            rt.handle(ResetFault())
        assert rt._estopped
        end()
        rt.advance(0.6)
        rt.handle(ResetFault())  # the bus is back: it goes out
        assert not rt._estopped
        rt.advance(0.8)
        assert rt.link.state().status != "estop"


def test_a_start_that_fails_at_the_camera_closes_the_bus(rig, monkeypatch):
    """A camera that cannot open must not leave the robot link (a real adapter) open: the
    supervisor retries start, and each try would keep another bus."""
    rt = RigRuntime(rig, realtime=False, seed=0)

    def no_camera():
        raise RuntimeError("no camera")

    monkeypatch.setattr(rt, "_open_camera", no_camera)
    with pytest.raises(RuntimeError, match="no camera"):
        rt.start()
    assert rt.link is not None and not rt.link.is_connected
    assert not rt._started


def test_the_cameras_notices_reach_the_status_faults(rig):
    """The camera's one-off messages (frames flow again after a dropout, a delivered rate
    off camera.rate_hz, a backend error) are status faults."""
    rt = RigRuntime(rig, realtime=False, seed=0)
    with rt:
        rt.advance(0.5)
        rt.camera.inject_dropout(0.5, 0.5 + rig.camera.max_frame_age_s + 0.3)
        rt.advance(2.0)
        faults = list(rt._faults)
    assert any(f.startswith("camera:") and "no fresh frame" in f for f in faults), faults
    assert any(f.startswith("camera:") and "recovered" in f for f in faults), faults


def test_the_stage_worst_is_the_windows_not_all_time():
    """One hiccup (a 1 s stall) must not be the 'worst' for the rest of the day."""
    from core.runtime import _Stats

    st = _Stats(n=50)
    st.add({"total": 1000.0})
    assert st.snapshot()["total"].worst_ms == 1000.0
    for _ in range(50):
        st.add({"total": 2.0})
    assert st.snapshot()["total"].worst_ms == 2.0


def test_the_simulated_camera_with_a_real_robot_is_a_clear_refusal(rig):
    cfg = rig.model_copy(deep=True)
    cfg.can.interface = "socketcan"
    with pytest.raises(ValueError, match=r"can.interface = 'socketcan' \(a real robot\)"):
        RigRuntime(cfg, realtime=False)._open_camera()


def test_a_booth_day_keeps_the_histories_bounded(rig, shot):
    rt = RigRuntime(rig, realtime=False, seed=3, world=_world(rig, shot), mode=Mode.EKF)
    ev = HitEvent(ball_id=1, t_cross_s=1.0, hit=True, dx_m=0.0, dz_m=0.0,
                  hit_timing_error_s=None, reachable=True, mode=Mode.EKF)
    rt.hit_events.extend([ev] * 1000)
    rt.sent_hits.extend([object()] * 1000)
    for _ in range(20):
        rt._trim_history()
    assert len(rt.hit_events) <= 200 and rt.hit_events[-1] is ev


def test_the_hit_timing_error_is_scored_from_when_the_robot_began_the_stroke(rig, shot):
    """A late hit command goes out "immediate" and the robot starts at its next cycle, up
    to robot.cycle_s after the host's plan: t_hit - t* is the robot's, not the plan's."""
    from types import SimpleNamespace

    from core.frames import HitCommand

    rt = RigRuntime(rig, realtime=False, seed=3, world=_world(rig, shot), mode=Mode.EKF)
    lat = rig.robot.stroke_latency_s
    t_star = 5.0
    score = SimpleNamespace(ball_id=1, reachable=True, hit=True, dx_m=0.0, dz_m=0.0,
                            crossing=SimpleNamespace(t_s=t_star))
    with rt:
        rt.sent_hits.append(HitCommand(t_start_s=t_star - lat))  # the plan: on time
        assert rt._hit_event(score).hit_timing_error_s == pytest.approx(0.0, abs=1e-9)
        rt.node.model.strokes_begun.append(t_star - lat + 0.011)  # the robot: 11 ms late
        assert rt._hit_event(score).hit_timing_error_s == pytest.approx(0.011, abs=1e-9)


def test_a_config_apply_keeps_the_table_bounce_learned(rig):
    """ApplyConfig rebuilds the loop: the rebounds seen so far stay (the table did not
    change), re-weighed with the new config's priors."""
    from core.telemetry import ApplyConfig

    rig = rig.model_copy(deep=True)
    rig.calibration.table_bounce = None  # the literature priors (0.90 / 0.20)
    rt = RigRuntime(rig, realtime=False, mode=Mode.EKF)
    tb = rt.status().table_bounce  # the operator sees what the EKF uses
    assert (tb.restitution, tb.friction, tb.rebounds) == (0.90, 0.20, 0)
    learned = rt.loop.bounce_learning
    learned.add(0.84, 0.27)
    new = rig.model_copy(deep=True)
    new.predictor.ekf.bounce_prior_weight = 1.0
    rt.handle(ApplyConfig(config=new.model_dump(mode="json")))
    rt.loop.apply_pending()
    assert rt.loop.bounce_learning is learned
    e_hat, mu_hat, n = rt.loop.predictor.bounce_parameters()
    assert n == 1 and e_hat == pytest.approx((0.90 + 0.84) / 2)
    assert mu_hat == pytest.approx((0.20 + 0.27) / 2)
    tb = rt.status().table_bounce
    assert (tb.restitution, tb.friction, tb.rebounds) == (e_hat, mu_hat, 1)


def test_a_calibrated_table_bounce_is_where_the_ekf_starts_and_the_status_shows_the_rebounds(
        rig):
    """A stored table bounce (calibration.table_bounce) is the EKF's prior; the status also
    carries the rebounds alone (what the table-bounce procedure stores)."""
    from core.telemetry import ApplyConfig

    rt = RigRuntime(rig, realtime=False, mode=Mode.EKF)
    rt.loop.bounce_learning.add(0.84, 0.27)
    rt.loop.bounce_learning.add(0.86, None)
    new = rig.model_copy(deep=True)
    new.calibration.table_bounce = (0.87, 0.26)
    rt.handle(ApplyConfig(config=new.model_dump(mode="json")))
    rt.loop.apply_pending()
    e_hat, mu_hat, n = rt.loop.predictor.bounce_parameters()
    assert n == 2 and e_hat == pytest.approx((3 * 0.87 + 0.84 + 0.86) / 5)
    assert mu_hat == pytest.approx((3 * 0.26 + 0.27) / 4)
    tb = rt.status().table_bounce
    assert (tb.restitution, tb.friction) == pytest.approx((e_hat, mu_hat))
    assert tb.observed.rebounds == 2 and tb.observed.slipping == 1
    assert tb.observed.restitution_median == pytest.approx(0.85)
    assert tb.observed.friction == pytest.approx(0.27)
    # it crosses to the web process as JSON and back (the supervisor's status)
    again = type(rt.status()).model_validate_json(rt.status().model_dump_json())
    assert again.table_bounce.observed == tb.observed


def test_the_bad_frame_line_quotes_the_refused_frame_not_a_later_send_failure():
    """The link's ``last_error`` also takes send failures: quoted, a foreign device's
    wrong-DLC frames were reported as 'Transmit buffer full ... wrong bitrate'."""
    import uuid

    import can

    from core.clock import SimClock
    from core.config import RigConfig
    from core.io.can_link import LinkSendError, RobotLink, open_bus

    cfg = RigConfig()
    cfg.can.channel = f"bf-{uuid.uuid4().hex[:8]}"
    clock = SimClock()
    link_bus, other = open_bus(cfg.can), open_bus(cfg.can)
    link = RobotLink(cfg, bus=link_bus, clock=clock, threaded=False).connect()
    try:
        for _ in range(3):  # FEEDBACK with 5 bytes instead of 8
            other.send(can.Message(arbitration_id=0x180, data=bytes(5), is_extended_id=False))
        link.poll()
        send = link_bus.send

        def full(msg, timeout=None):
            raise can.CanOperationError("Transmit buffer full [Error Code 105]", 105)

        link_bus.send = full
        with pytest.raises(LinkSendError):
            link.heartbeat()
        link_bus.send = send
        assert "Transmit buffer full" in link.stats.last_error
        rt = RigRuntime(cfg, realtime=False, clock=clock)
        rt.link = link
        rt._report_bad_frames()
        line = next(f for f in rt._faults if "bad frame(s) refused" in f)
        assert "3 bad frame(s)" in line and "DLC 5" in line and "Transmit" not in line
    finally:
        link.disconnect()
        link_bus.shutdown()
        other.shutdown()


def test_observations_are_stamped_at_their_capture_not_at_the_lens_report(rig, shot):
    """The simulated camera captures on the k / rate grid; the calibrated delay (140 ms)
    places the lens from the report published that long before the delivery, 135 ms of
    camera latency plus the reports' lead over the paddle. The observations (the track log's
    times) are stamped report time + report_lead_s: within 2.5 ms of the capture (2 ms late
    with these numbers). They were stamped at the report time, 5 ms early."""
    rt, _recs = _run(rig, shot, Mode.EKF)
    period = rig.camera.frame_period_s
    stamps = [t for tr in rt.loop.track_log.tracks() for t in tr.t_s]
    assert len(stamps) >= 10
    off = [t - round(t / period) * period for t in stamps]
    assert max(abs(o) for o in off) <= 0.0025
    expected = rig.camera.latency_s - rig.predictor.camera_robot_delay_s + \
        rig.predictor.report_lead_s
    assert np.median(off) == pytest.approx(expected, abs=1e-6)


@pytest.fixture
def feeding_fast(monkeypatch):
    """The real-time feeder asks for shots on every wake-up (0.5 s), not 8 s ahead."""
    import core.runtime

    monkeypatch.setattr(core.runtime, "FEED_AHEAD_S", 1e6)


def test_real_time_shots_come_from_a_helper_process_that_ends_with_the_runtime(
        rig, feeding_fast):
    """Solving shots held the loop process's interpreter lock against the tick for
    40-130 ms a batch (past the robot's setpoint watchdog): in real time they are solved in
    a helper process at the lowest CPU priority, which ends when the runtime stops."""
    rt = RigRuntime(rig, realtime=True, seed=1)
    rt.start()
    try:
        feed = wait_for(lambda: rt._shot_feed)
        n0 = len(rt.world.balls)
        wait_for(lambda: len(rt.world.balls) >= n0 + 6)
        assert feed.pid != os.getpid()
        assert os.getpriority(os.PRIO_PROCESS, feed.pid) == 19
    finally:
        rt.stop()
    assert feed._proc.poll() is not None  # ended with the runtime
    assert rt._shot_feed is None
    assert not [f for f in rt.status().faults if "launcher" in f]


def test_a_dead_shot_helper_is_a_fault_line_and_the_shots_go_on(rig, feeding_fast):
    rt = RigRuntime(rig, realtime=True, seed=1)
    rt.start()
    try:
        feed = wait_for(lambda: rt._shot_feed)
        wait_for(lambda: len(rt.world.balls) >= 7)  # it served
        os.kill(feed.pid, signal.SIGKILL)
        line = wait_for(lambda: [f for f in rt.status().faults if "shot helper" in f])[0]
        assert (f"(pid {feed.pid}) failed: it was killed by signal 9; the shots are solved "
                "in the loop process from now on") in line
        n1 = len(rt.world.balls)
        wait_for(lambda: len(rt.world.balls) >= n1 + 3)  # from this process now
    finally:
        rt.stop()


def _shot_helpers() -> list[int]:
    """This process's live children running ``core.sim.shot_feed``."""
    from pathlib import Path

    out = []
    for d in Path("/proc").glob("[0-9]*"):
        stat = proc_stat(d.name)
        if stat is None or int(stat[1]) != os.getpid():
            continue
        try:
            if b"core.sim.shot_feed" in (d / "cmdline").read_bytes():
                out.append(int(d.name))
        except OSError:  # ended meanwhile
            continue
    return out


def test_a_runtime_stopped_at_once_leaves_no_shot_helper(rig, monkeypatch):
    """The feeder starts its helper in the background: a stop before it is up must still
    end it (it is closed as soon as the feeder sees the stop)."""
    from core.sim import shot_feed

    started = threading.Event()
    real_init = shot_feed.ShotFeed.__init__

    def slow_init(self, launcher):  # the stop comes while the helper is being started
        real_init(self, launcher)
        started.set()
        time.sleep(0.3)

    monkeypatch.setattr(shot_feed.ShotFeed, "__init__", slow_init)
    assert not _shot_helpers()
    rt = RigRuntime(rig, realtime=True, seed=1)
    rt.start()
    assert started.wait(10) and _shot_helpers()
    rt.stop()
    wait_for(lambda: not _shot_helpers(), 10)
    assert rt._shot_feed is None


#: Run in a fresh interpreter: start a runtime, then switch through every mode, apply the
#: config, start and stop each procedure and draw the overlay; print the modules imported
#: after start().
_FIRST_USE = """
import json, sys
from core.config import CONFIG_DIR, load_config
from core.runtime import RigRuntime
from core.telemetry import (ApplyConfig, Mode, SetMode, StartIdentification,
                            StartMarkerSweep, StartPoseSurvey, StartTableWatch,
                            StopExperiment)

cfg = load_config(CONFIG_DIR / "rig_reference.toml")  # with markers: the sweep runs
rt = RigRuntime(cfg, realtime=False, seed=1)
rt.start()
rt.advance(rt.clock.now() + 0.3)
before = set(sys.modules)
exp = [StartMarkerSweep(run_id=1), StartTableWatch(run_id=2),
       StartPoseSurvey(run_id=3, poses=[list(cfg.workspace.park_xyz_m)]),
       StartIdentification(run_id=4, duration_s=25, noise_sigma_m=0.01)]
cmds = [SetMode(mode=m) for m in Mode if m != Mode.IDENTIFICATION]
cmds += [SetMode(mode=Mode.IDLE), ApplyConfig(config=cfg.model_dump(mode="json"))]
for cmd in cmds + [c for e in exp for c in (e, StopExperiment())]:
    rt.handle(cmd)
    rt.loop.request_overlay()
    rt.advance(rt.clock.now() + 0.3)
    assert rt.preview() is not None
    if isinstance(cmd, SetMode):
        assert rt.loop.mode == cmd.mode
    if hasattr(cmd, "run_id"):
        assert rt._exp is not None and rt._exp.running, cmd
rt.stop()
print(json.dumps(sorted(set(sys.modules) - before)))
"""


def test_the_tick_imports_nothing_after_start():
    """A module imported in the tick at first use stalls the real-time loop while the robot
    runs: the predictors' (filterpy, scipy.stats) took 300-400 ms at the first switch to a
    predicting mode, past the robot's 100 ms setpoint watchdog. ``start`` imports them
    (``TICK_IMPORTS``); modes, a config apply, every procedure's start and the overlay then
    import nothing."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", _FIRST_USE], cwd=root, check=True,
                         capture_output=True, text=True, timeout=120)
    assert json.loads(out.stdout.splitlines()[-1]) == []


_BLAS_THREADS = """
import json
import numpy, cv2, scipy.linalg  # every OpenBLAS the runtime's start will have loaded
from core.config import load_config
from core.numeric_threads import openblas_libs
from core.runtime import RigRuntime

before = [get() for get, _ in openblas_libs()]
sim = RigRuntime(load_config(), realtime=False, seed=1)
sim.start()
on_sim = [get() for get, _ in openblas_libs()]
sim.stop()
rt = RigRuntime(load_config(), realtime=True, seed=1)
rt.start()
after = [get() for get, _ in openblas_libs()]
rt.stop()
print(json.dumps([before, on_sim, after]))
"""


def test_a_real_time_start_keeps_the_numerics_on_the_calling_thread():
    """OpenBLAS workers stalled real-time ticks 70-130 ms in the rod filter's ``expm``
    (``core.numeric_threads``): a real-time start sets every loaded OpenBLAS to one thread;
    simulated time leaves them (the evaluation sets its own, ``one_core``). In a fresh
    interpreter, where the libraries start with one thread per core."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", _BLAS_THREADS], cwd=root, check=True,
                         capture_output=True, text=True, timeout=120)
    before, on_sim, after = json.loads(out.stdout.splitlines()[-1])
    assert len(before) >= 2  # numpy's and scipy's own copies at least
    if (os.cpu_count() or 1) > 1 and "OPENBLAS_NUM_THREADS" not in os.environ:
        assert max(before) > 1
    assert on_sim == before
    assert after == [1] * len(before)


def test_a_real_time_stop_takes_the_robot_to_park_before_the_host_goes_quiet(rig,
                                                                            monkeypatch):
    """In real time the robot's watchdogs stop it where it is (a controlled stop)
    ``robot.watchdog_s`` after the host's last heartbeat or setpoint: ``stop`` keeps both
    going until the robot reports itself at park. Before, it sent the park setpoint once and
    the robot braked ~0.1 s into the move; and the shot helper's end (a slow one here),
    waited for first, had the watchdog fault it before the park setpoint went out."""
    from core.runtime import PARK_TOL_M
    from core.sim import shot_feed

    real_close = shot_feed.ShotFeed.close

    def slow_close(self):  # as slow as a helper that does not end by itself
        time.sleep(2 * rig.robot.watchdog_s)
        real_close(self)

    monkeypatch.setattr(shot_feed.ShotFeed, "close", slow_close)
    park = np.asarray(rig.workspace.park_xyz_m)
    away = park + np.array([0.4, 0.0, 0.2])
    rt = RigRuntime(rig, realtime=True, seed=1)
    rt.start()
    wait_for(lambda: rt._shot_feed)
    stop = threading.Event()
    loop = threading.Thread(target=rt.run, args=(stop, lambda rec: None), daemon=True)
    loop.start()
    try:
        rt.loop.controller.set_park(away)  # idle holds the robot there
        wait_for(lambda: np.linalg.norm(rt.node.model.feedback_xyz - away) < 0.01, 10,
                 why=lambda: rt.link.status())
    finally:
        stop.set()
        loop.join(10)
    rt.stop()
    assert rt.park_failure is None
    assert np.linalg.norm(rt.node.model.feedback_xyz - park) <= PARK_TOL_M + 1e-3


def _away_from_park_then_ended(rig, offset_m, beyond_m):
    """A real-time runtime whose loop held the robot at park + ``offset_m`` until it was
    ``beyond_m`` from park, then ended (not stopped: the robot still out there). The move
    out runs with the robot's watchdog relaxed to 1 s: a host stall during it (a busy
    machine) would latch the fault this set-up is for before the robot got there; the
    rig's own watchdog is back before the loop ends."""
    park = np.asarray(rig.workspace.park_xyz_m)
    rt = RigRuntime(rig, realtime=True, seed=1)
    stop = threading.Event()
    loop = threading.Thread(target=rt.run, args=(stop, lambda rec: None), daemon=True)
    loop.start()
    try:
        wait_for(lambda: rt._started)
        rt.node.watchdog_s = 1.0
        rt.loop.controller.set_park(park + np.array(offset_m))
        wait_for(lambda: np.linalg.norm(rt.node.model.feedback_xyz - park) > beyond_m, 20,
                 why=lambda: f"{rt.link.status()}; at {rt.node.model.feedback_xyz}")
        rt.node.watchdog_s = rig.robot.watchdog_s
    finally:
        stop.set()
        loop.join(10)
    return rt, park


@pytest.mark.parametrize("auto", [True, False])
def test_a_real_time_stop_after_a_host_stall_resets_the_watchdog_fault_and_parks(rig, auto):
    """The loop stalls past robot.watchdog_s just before the stop (here: it has ended and
    nothing heartbeats): the robot is in a watchdog fault when the stop begins. The stop
    resets it as the loop would and parks, unless can.auto_reset_watchdog_faults is off."""
    from core.runtime import PARK_TOL_M

    rig.can.auto_reset_watchdog_faults = auto
    rt, park = _away_from_park_then_ended(rig, [0.3, 0.0, 0.1], 0.25)
    # (whichever of its two watchdogs trips first: the setpoints stopped with the heartbeats)
    fault = wait_for(lambda: rt.link.robot_fault().name in ("HEARTBEAT_LOSS", "STALE_SETPOINT")
                     and rt.link.robot_fault().name, 5, why=lambda: rt.link.status())
    rt.stop()
    if auto:
        assert rt.park_failure is None
        assert np.linalg.norm(rt.node.model.feedback_xyz - park) <= PARK_TOL_M + 1e-3
        assert f"stop: robot in {fault}: reset to park it" in rt.status().faults
    else:
        assert rt.park_failure == f"the robot is in fault ({fault})"
        assert np.linalg.norm(rt.node.model.feedback_xyz - park) > 0.25


def test_a_real_time_stop_that_cannot_park_in_time_says_so(rig, monkeypatch):
    import core.runtime

    monkeypatch.setattr(core.runtime, "PARK_WAIT_S", 0.05)  # shorter than the move
    rt, _ = _away_from_park_then_ended(rig, [0.4, 0.0, 0.2], 0.3)
    rt.stop()
    assert rt.park_failure.startswith("not there within 0.05 s (at [")
    assert f"stop: robot not parked: {rt.park_failure}" in rt.status().faults
