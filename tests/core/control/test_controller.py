"""Mode-dependent controller: park, tracking, impact setpoints, hit command, clamping."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.config import RigConfig
from core.control.controller import (
    ControlInput,
    Controller,
    clamp_to_workspace,
    in_workspace_xz,
)
from core.frames import Impact
from core.telemetry import Mode


def test_idle_parks(rig):
    c = Controller(rig)
    out = c.step(ControlInput(now_s=0.0, impact=Impact(0.5, 0.3, 1.0)))
    assert np.allclose(out.target_xyz, rig.workspace.park_xyz_m)
    assert out.hit is None


def test_prediction_goes_to_the_clamped_impact_and_fires_once(rig):
    c = Controller(rig)
    c.set_mode(Mode.KALMAN)
    out = c.step(ControlInput(now_s=0.2, impact=Impact(0.3, 0.1, 1.0)))
    assert np.allclose(out.target_xyz, [0.3, 0.0, 0.1])
    out = c.step(ControlInput(now_s=0.4, impact=Impact(1.3, -0.5, 1.0)))  # outside
    assert np.allclose(out.target_xyz, [rig.workspace.x_max_m, 0.0, rig.workspace.z_min_m])
    # no new estimate: hold the last one
    out = c.step(ControlInput(now_s=0.5))
    assert out.target_xyz[0] == rig.workspace.x_max_m
    hits = [c.step(ControlInput(now_s=t)).hit for t in np.arange(0.6, 1.0, 0.02)]
    fired = [h for h in hits if h is not None]
    assert len(fired) == 1
    assert fired[0].t_start_s == pytest.approx(1.0 - rig.robot.stroke_latency_s)
    # after the impact has passed: back to park
    out = c.step(ControlInput(now_s=1.5))
    assert np.allclose(out.target_xyz, rig.workspace.park_xyz_m)


def test_tracking_holds_then_parks_when_the_ball_is_lost(rig):
    c = Controller(rig)
    c.set_mode(Mode.TRACKING)
    r = np.array([0.0, 0.0, 0.2])
    out = c.step(ControlInput(now_s=0.0, robot_xyz=r, camera_err_xz_m=np.array([0.1, 0.0]),
                              t_capture_s=0.0, ball_seen=True))
    x1 = rig.control.tracking_scale * 0.57 * 0.1
    assert out.target_xyz[0] == pytest.approx(x1)
    held = c.step(ControlInput(now_s=0.1, robot_xyz=r))
    assert held.target_xyz[0] == pytest.approx(x1)
    parked = c.step(ControlInput(now_s=1.0, robot_xyz=r))
    assert np.allclose(parked.target_xyz, rig.workspace.park_xyz_m)


def test_identification_parks(rig):
    """The experiment drives the robot itself (core.ident.live); the controller parks."""
    c = Controller(rig)
    c.set_mode(Mode.TRACKING)
    c.step(ControlInput(now_s=0, robot_xyz=np.array([0.2, 0.0, 0.3]),
                        camera_err_xz_m=np.array([0.1, 0.1]), ball_seen=True))
    c.set_mode(Mode.IDENTIFICATION)
    assert np.allclose(c.step(ControlInput(now_s=0.02)).target_xyz, rig.workspace.park_xyz_m)


def test_nan_target_is_refused(rig):
    with pytest.raises(ValueError, match="x is NaN"):
        clamp_to_workspace(np.array([np.nan, 0, 0]), rig.workspace)
    with pytest.raises(ValueError, match="z is infinite"):
        clamp_to_workspace(np.array([0, 0, np.inf]), rig.workspace)
    with pytest.raises(ValueError, match="3 components"):
        clamp_to_workspace(np.array([0, 0]), rig.workspace)


finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
_WS = RigConfig().workspace


@settings(max_examples=200, deadline=None)
@given(x=finite, z=finite, t=st.floats(0.1, 5.0))
def test_clamped_setpoint_never_leaves_the_workspace(x, z, t):
    c = Controller(RigConfig())
    c.set_mode(Mode.EKF)
    out = c.step(ControlInput(now_s=0.0, impact=Impact(x, z, t)))
    for p in (out.target_xyz, out.setpoint_xyz):
        assert _WS.x_min_m <= p[0] <= _WS.x_max_m
        assert _WS.y_min_m <= p[1] <= _WS.y_max_m
        assert _WS.z_min_m <= p[2] <= _WS.z_max_m
    assert in_workspace_xz(out.target_xyz[0], out.target_xyz[2], _WS)


def test_impact_is_the_setpoint_or_goes_through_the_robot_pid(rig):
    rig.control.arrival_shaping = False  # (the arrival lead: tests/core/control/test_arrival)
    c = Controller(rig)
    c.set_mode(Mode.EKF)
    r = np.array(rig.workspace.park_xyz_m)
    out = c.step(ControlInput(now_s=0.1, robot_xyz=r, impact=Impact(0.3, 0.1, 1.0)))
    assert np.allclose(out.setpoint_xyz, [0.3, 0.0, 0.1])  # SPEC 4, direct
    cfg = rig.model_copy(deep=True)
    cfg.control.impact_through_pid = True
    c = Controller(cfg)
    c.set_mode(Mode.EKF)
    out = c.step(ControlInput(now_s=0.1, robot_xyz=r, impact=Impact(0.3, 0.1, 1.0)))
    assert not np.allclose(out.setpoint_xyz, out.target_xyz)  # the PID's output
    assert out.setpoint_xyz[0] > r[0]  # ... pushing toward the impact


def test_the_seeds_integral_is_a_config_switch(rig):
    """control.pid_integral turns the seed's I = pid_i_hz on in the robot PID (off by
    default: on top of the fed-back position it overshoots); pid_i_hz is read only then."""
    assert Controller(rig).pid.wi == 0.0
    cfg = rig.model_copy(deep=True)
    cfg.control.pid_integral = True
    assert Controller(cfg).pid.wi == pytest.approx(2 * np.pi * cfg.control.pid_i_hz)


def test_uncertain_impact_is_shrunk_toward_park(rig):
    """Target = park + S0 (S0 + C)^-1 (impact - park): with C = S0 halfway, with C -> 0 (or
    without a covariance, or with the prior off) the impact itself."""
    rig.control.impact_prior_sigma_x_m = 0.4
    rig.control.impact_prior_sigma_z_m = 0.3
    park = np.array(rig.workspace.park_xyz_m)
    s0 = np.diag([0.4 ** 2, 0.3 ** 2])
    cases = [(s0, 0.5), (s0 * 1e-8, 1.0), (None, 1.0)]
    for cov, frac in cases:
        c = Controller(rig)
        c.set_mode(Mode.EKF)
        out = c.step(ControlInput(now_s=0.2, impact=Impact(0.4, 0.4, 1.0, covariance=cov)))
        assert np.allclose(out.target_xyz[[0, 2]], park[[0, 2]] + frac * (
            np.array([0.4, 0.4]) - park[[0, 2]]), atol=1e-6)
    c = Controller(rig)
    c.set_mode(Mode.KALMAN)  # the seed predictors' covariances are not used
    out = c.step(ControlInput(now_s=0.2, impact=Impact(0.4, 0.4, 1.0, covariance=s0)))
    assert np.allclose(out.target_xyz[[0, 2]], [0.4, 0.4])
    rig.control.impact_prior_sigma_x_m = 0.0
    c = Controller(rig)
    c.set_mode(Mode.EKF)
    out = c.step(ControlInput(now_s=0.2, impact=Impact(0.4, 0.4, 1.0, covariance=s0)))
    assert np.allclose(out.target_xyz[[0, 2]], [0.4, 0.4])
