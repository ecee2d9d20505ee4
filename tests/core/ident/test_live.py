"""The identification on a running rig (``core.ident.live``): the rig over the runtime's
frames and reports, and the runtime's identification mode on the simulated rig (rendered
images through the vision, the robot over CAN), in simulated time."""

from __future__ import annotations

import numpy as np
import pytest

from core.config import load_config
from core.frames import RobotState
from core.ident.experiment import Recording
from core.ident.live import LiveIdentRig, experiment_limiter
from core.runtime import RigRuntime
from core.sim.world import World
from core.telemetry import (
    EStop,
    ExperimentRecord,
    Mode,
    SetMode,
    StartIdentification,
    StopExperiment,
)


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def test_reports_interpolated_at_a_lag_and_the_newest_by_a_time(cfg):
    rig = LiveIdentRig(cfg, classifier=None)
    for k in range(5):  # reports every 14 ms, x = 10 k mm
        rig.on_state(RobotState(0.014 * k, np.array([0.01 * k, 0.0, 0.2])))
    rig.on_state(RobotState(0.014 * 4, np.array([9.0, 9.0, 9.0])))  # the same report again
    assert rig.feedback(0.030)[0] == pytest.approx(0.02)
    # r(t - lag) between the reports at 28 and 42 ms
    assert rig.feedback_delayed(0.049, 0.014)[0] == pytest.approx(0.02 + 0.01 * 7 / 14)
    assert rig.feedback_delayed(0.2, 0.014)[0] == pytest.approx(0.04)  # nothing newer
    rig.command(np.array([1.0, 0, 0]), 0.10)
    rig.command(np.array([2.0, 0, 0]), 0.11)
    (t_for, xyz), = rig.due_commands(0.105)
    assert t_for == 0.10 and xyz[0] == 1.0 and rig.next_command_s() == 0.11
    assert [(t, c[0]) for t, c in rig.due_commands(0.2)] == [(0.11, 2.0)]


def test_no_feedback_is_an_error_not_a_zero(cfg):
    rig = LiveIdentRig(cfg, classifier=None)
    with pytest.raises(RuntimeError, match="no robot position feedback"):
        rig.feedback(1.0)


def test_the_experiment_limiter_is_tighter_than_the_links(cfg):
    lim = experiment_limiter(cfg, cfg.camera.rate_hz)
    assert lim.a_max == pytest.approx(cfg.workspace.a_max_mps2 * 0.9 * cfg.robot.cycle_s
                                      * cfg.camera.rate_hz)
    assert lim.v_max == cfg.workspace.v_max_mps


def test_a_mangled_recording_is_refused_with_the_reason():
    rec = Recording(rate_hz=50.0, p_gain=0.25, t_s=[0.0, 0.02],
                    signals={"x": {k: [0.0, 0.1] for k in "wzurc"}})
    assert Recording.from_dict(rec.to_dict()).signals == rec.signals
    bad = rec.to_dict()
    bad["signals"]["x"]["r"] = [0.0]
    with pytest.raises(ValueError, match="not 2 samples long"):
        Recording.from_dict(bad)
    bad = rec.to_dict()
    bad["signals"]["x"]["c"] = [0.0, float("nan")]
    with pytest.raises(ValueError, match="not a finite number"):
        Recording.from_dict(bad)
    with pytest.raises(ValueError, match="recording refused"):
        Recording.from_dict({"rate_hz": 50.0})


def _rig(cfg, ball=True):
    lens = np.asarray(cfg.workspace.park_xyz_m) + np.asarray(cfg.calibration.lens_offset_m)
    world = World(cfg, gap_s=0.0)
    if ball:
        world.hang_ball(lens + np.array([0.0, 1.0, 0.0]), 0.0, 60.0)
    rt = RigRuntime(cfg, realtime=False, seed=1, world=world)
    rt.start()
    rt.advance(1.0)
    return rt


def _start(rt, **kw):
    rt.handle(StartIdentification(run_id=3, duration_s=kw.pop("duration_s", 25.0),
                                  axes="xz", noise_sigma_m=0.02, **kw))


def test_the_sends_pass_the_links_limiter_unchanged_and_stop_keeps_the_recording(cfg):
    """The experiment's own limits keep the safety limiter out of the way (else the robot
    would not get the recorded u); a stop ends it with the recording so far; the loop
    takes over again (idle: parked)."""
    rt = _rig(cfg)
    asked, got = [], []
    send = rt._send_setpoint

    def spy(sp, now):
        sent = send(sp, now)
        if rt._exp is not None:
            asked.append((sp.x_m, sp.z_m))
            got.append((sent.x_m, sent.z_m))
        return sent

    rt._send_setpoint = spy
    _start(rt)
    with pytest.raises(ValueError, match="already running"):
        _start(rt)
    with pytest.raises(ValueError, match="the identification is running: stop it first"):
        rt.handle(SetMode(mode=Mode.EKF))
    recs = rt.advance(6.0)
    assert len(asked) > 300
    assert np.abs(np.array(asked) - np.array(got)).max() < 1e-9
    assert np.ptp(np.array(got)[:, 0]) > 0.01  # the robot was excited by centimetres
    tel = [r for r in recs if getattr(r, "kind", "") == "telemetry"]
    assert tel and all(t.mode == Mode.IDENTIFICATION for t in tel)
    assert sum(t.ball_xyz_robot is not None for t in tel) > 0.8 * len(tel)
    progress = [r for r in recs if isinstance(r, ExperimentRecord)]
    assert progress and all(p.state == "running" and p.recording is None for p in progress)
    rt.handle(StopExperiment())
    end = [r for r in rt.advance(6.1) if isinstance(r, ExperimentRecord)]
    assert end[-1].state == "stopped" and end[-1].recording is not None
    rec = Recording.from_dict(end[-1].recording)
    assert len(rec) == end[-1].samples > 100
    assert rec.link_changed == 0 and rec.limited > 0  # the experiment limited, not the link
    with pytest.raises(ValueError, match="no identification, pose survey, table watch or "
                                         "marker sweep"):
        rt.handle(StopExperiment())
    assert rt.status().mode == Mode.IDLE
    rt.stop()


def test_an_estop_ends_it_and_nothing_more_is_sent(cfg):
    rt = _rig(cfg)
    _start(rt)
    rt.advance(4.0)
    rt.handle(EStop())
    n_sent = rt._last_sent_s
    end = [r for r in rt.advance(5.0) if isinstance(r, ExperimentRecord)]
    assert end[-1].state == "failed" and end[-1].error == "emergency stop"
    assert end[-1].recording is None
    assert rt._last_sent_s == n_sent
    with pytest.raises(ValueError, match="emergency stop active"):
        _start(rt)
    rt.stop()


def test_a_robot_fault_ends_it_with_the_reason_and_no_recording(cfg):
    """A host stall longer than the robot's setpoint watchdog: the robot brakes and holds
    (STALE_SETPOINT), so the rest of the recording would not be what it did."""
    rt = _rig(cfg)
    _start(rt)
    rt.advance(3.0)
    send = rt.link.send_setpoint
    rt.link.send_setpoint = lambda sp: sp  # nothing reaches the bus for a while
    recs = rt.advance(3.0 + 2 * cfg.robot.watchdog_s)
    rt.link.send_setpoint = send
    end = [r for r in recs + rt.advance(4.0) if isinstance(r, ExperimentRecord)]
    assert end[-1].state == "failed" and end[-1].recording is None
    assert "STALE_SETPOINT" in end[-1].error and "host stall" in end[-1].error
    assert "run the identification again" in end[-1].error
    rt.stop()


def test_the_robots_own_emergency_stop_ends_it_too(cfg):
    from core.io.can_protocol import FaultCode

    rt = _rig(cfg)
    _start(rt)
    rt.advance(3.0)
    rt.node._set_fault(FaultCode.ESTOP, 3.0)  # its own button, not our e-stop
    end = [r for r in rt.advance(4.0) if isinstance(r, ExperimentRecord)]
    assert end[-1].state == "failed" and "ESTOP" in end[-1].error
    rt.stop()


def test_no_ball_in_view_fails_with_what_to_do(cfg):
    rt = _rig(cfg, ball=False)
    _start(rt)
    end = [r for r in rt.advance(5.0) if isinstance(r, ExperimentRecord)]
    assert end[-1].state == "failed"
    assert "place it in front of the camera" in end[-1].error
    assert any("identification failed" in f for f in rt.status().faults)
    rt.stop()


def test_it_needs_a_robot_report_and_an_image_first(cfg):
    rt = RigRuntime(cfg, realtime=False, seed=1, world=World(cfg, gap_s=0.0))
    with pytest.raises(ValueError, match="not started"):
        _start(rt)
    rt.start()
    with pytest.raises(ValueError, match="no robot position feedback yet"):
        _start(rt)
    rt.stop()


def test_the_summary_warns_when_the_link_changed_sends():
    from core.ident.report import summary_text

    e = {"samples": 1250, "rate_hz": 50.0, "duration_s": 25.0, "p_gain": 0.25,
         "dropouts": 0, "outliers": 0, "clamped": 0, "held": 0, "robot_clock": True,
         "fit_band_hz": [0.1, 3.0], "limited": 40, "link_changed": 0}
    base = {"experiment": e, "axes": {}, "model": {}, "proposals": {}}
    text = summary_text(base)
    assert "limited before sending: 40 samples" in text and "WARNING" not in text
    text = summary_text({**base, "experiment": {**e, "link_changed": 7}})
    assert "WARNING: the robot link's safety limiter changed 7 sends" in text


def test_the_summary_warns_when_few_averages_make_the_coherence_optimistic():
    """25 s at 50 Hz is 3 Welch averages: coherence 0.73 on average for unrelated signals,
    1 with a single one; the report said nothing and showed 'perfect' coherence."""
    from core.ident.report import summary_text
    from core.ident.spectra import SpectralSettings, n_averages

    k = n_averages(1250, SpectralSettings(fs_hz=50.0))
    assert k == 3
    e = {"samples": 1250, "averages": k, "rate_hz": 50.0, "duration_s": 25.0, "p_gain": 0.25,
         "dropouts": 0, "outliers": 0, "clamped": 0, "held": 0, "robot_clock": True,
         "fit_band_hz": [0.1, 3.0]}
    base = {"experiment": e, "axes": {}, "model": {}, "proposals": {}}
    assert "WARNING: 3 Welch average(s) only" in summary_text(base)
    assert "record at least 39 s" in summary_text(base)
    long = {**e, "samples": 3000, "averages": n_averages(3000, SpectralSettings(fs_hz=50.0))}
    assert "Welch average" not in summary_text({**base, "experiment": long})
