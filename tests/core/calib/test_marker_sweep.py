"""The marker sweep on a running simulated rig (``core.calib.marker_sweep``): the robot
sweeps the workspace's middle, the reference markers place the lens in every image, and the
delay from them is the simulated camera path's (its delivery latency plus the motor lag
between the reported and the actual paddle)."""

from __future__ import annotations

import numpy as np
import pytest
from live_rig import experiment_end, started_rig, swept

from core.calib.delay import delay_from_markers
from core.calib.marker_sweep import A_X, A_Z, sweep_from_result
from core.control.limits import SetpointLimiter
from core.sim.world import World
from core.telemetry import StartMarkerSweep


def test_the_sweep_gives_the_delay_of_the_camera_path(marker_rig):
    cfg = marker_rig
    cfg.predictor.camera_robot_delay_s = 0.2  # the product's belief is not used
    rt = started_rig(cfg, World(cfg, gap_s=0.0))
    sent = []
    send = rt._send_setpoint
    rt._send_setpoint = lambda sp, now: (sent.append(sp.as_array()), send(sp, now))[1]
    rt.handle(StartMarkerSweep(run_id=4, duration_s=12.0))
    try:
        end = experiment_end(rt.advance(1.0 + 13.0))
    finally:
        rt.stop()
    assert end.experiment == "marker_sweep" and end.state == "done", end.error
    fixes, reports = sweep_from_result(end.recording)
    assert len(fixes) >= 0.98 * 12.0 * cfg.camera.rate_hz  # the markers in every image
    assert end.samples >= len(fixes)  # images with both markers sighted
    lim = SetpointLimiter(cfg.workspace)
    sent = np.array(sent)
    assert all(lim.inside(p) for p in sent)
    assert np.ptp(sent[:, 0]) == pytest.approx(2 * A_X, abs=0.02)
    assert np.ptp(sent[:, 2]) == pytest.approx(2 * A_Z, abs=0.02)
    res = delay_from_markers(fixes, reports, cfg)
    assert res.accepted, res.reason
    truth = cfg.camera.latency_s + cfg.robot.motor_lag_s  # the simulator's own (judge only)
    assert res.value == pytest.approx(truth, abs=0.003)


def test_a_sweep_without_markers_in_the_hall_gives_no_fixes(rig):
    end = swept(rig, 5.0)
    fixes, reports = sweep_from_result(end.recording)
    assert end.state == "done" and len(fixes) == 0 and len(reports) > 300


def test_a_robot_fault_ends_the_sweep_naming_the_fault(rig):
    """A robot that brakes and holds no longer sweeps: the sweep ends then (not after its
    duration_s), with the fault named and no result to estimate from."""
    from core.io.can_protocol import FaultCode

    rt = started_rig(rig, World(rig, gap_s=0.0))
    rt.handle(StartMarkerSweep(run_id=2, duration_s=30.0))
    rt.advance(3.0)
    rt.node._set_fault(FaultCode.HEARTBEAT_LOSS, 3.0)
    try:
        end = experiment_end(rt.advance(3.5))
    finally:
        rt.stop()
    assert end.state == "failed" and end.recording is None
    assert "HEARTBEAT_LOSS" in end.error and "run the marker sweep again" in end.error


@pytest.mark.parametrize("bad, why", [
    ({"fixes": [[0.0, 1.0]], "reports": []}, "refused"),
    ({"reports": []}, "refused"),
    ({"fixes": [], "reports": [[1.0, 0, 0, 0], [0.5, 0, 0, 0]]}, "not in time order"),
    ({"fixes": [[0.0, 1.0, float("nan"), 0.0]], "reports": []}, "not finite"),
])
def test_a_mangled_sweep_result_is_refused(bad, why):
    with pytest.raises(ValueError, match=why):
        sweep_from_result(bad)
