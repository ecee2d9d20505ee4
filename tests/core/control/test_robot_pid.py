"""Closed loop of the seed's robot PID with the simulated robot: second-order fit.

The loop runs as the product runs it: the PID at the camera rate (50 Hz) on the latest 14 ms
feedback the robot published, its setpoint latched by the robot at its next 14 ms cycle.
Because 20 ms and 14 ms are not commensurate, the step response depends on the phase of the
step against the robot cycle; the fit uses the mean over phases (what a long experiment sees).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from core.config import RigConfig
from core.control.robot_pid import RobotPID
from core.ident.fits import second_order_step
from core.sim.robot import RobotModel

STEP_M = 0.1
T_STEP_S = 0.5
T_RESP_S = 1.5


def closed_loop_step(cfg: RigConfig, phase_s: float, axis: int = 0, step: float = STEP_M,
                     integral: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Normalised step response of the reported position, sampled at 1 ms from the step."""
    x0 = np.array(cfg.workspace.park_xyz_m)
    model = RobotModel(cfg, xyz0=x0)
    dt = 1.0 / cfg.camera.rate_hz
    pid = RobotPID(cfg.control, dt, ws=cfg.workspace, integral=integral)
    pid.reset(x0)
    target = x0.copy()
    target[axis] += step
    cyc = cfg.robot.cycle_s
    n0 = math.ceil((T_STEP_S - phase_s) / dt - 1e-9)
    t_step = phase_s + n0 * dt
    j = 0
    while (t := phase_s + j * dt) <= t_step + T_RESP_S + dt:
        model.advance(t)
        fb = model.feedback_at(math.floor(t / cyc + 1e-9) * cyc)  # newest 14 ms feedback
        model.command(pid.step(target if t >= t_step - 1e-9 else x0, fb), t)
        j += 1
    tt = np.arange(0.0, T_RESP_S, 0.001)
    y = np.array([model.feedback_at(t_step + t)[axis] for t in tt]) - x0[axis]
    return tt, y / step


def fit_second_order(t: np.ndarray, y: np.ndarray) -> tuple[float, float, float, float]:
    """Least-squares (wn_hz, zeta, delay_s, rms residual)."""

    def res(p):
        return second_order_step(t, 2 * math.pi * p[0], p[1], p[2]) - y

    r = least_squares(res, [3.0, 0.6, 0.02], bounds=([0.3, 0.05, 0.0], [15, 2.0, 0.2]))
    return float(r.x[0]), float(r.x[1]), float(r.x[2]), float(np.sqrt(np.mean(r.fun**2)))


@pytest.fixture(scope="module")
def mean_response():
    cfg = RigConfig()
    phases = np.arange(0.0, 0.014, 0.002)
    ys = [closed_loop_step(cfg, ph)[1] for ph in phases]
    t = np.arange(0.0, T_RESP_S, 0.001)
    return t, np.mean(ys, axis=0)


def test_closed_loop_fits_seed_second_order(mean_response):
    t, y = mean_response
    wn_hz, zeta, delay, rms = fit_second_order(t, y)
    print(f"closed loop fit: wn={wn_hz:.2f} Hz zeta={zeta:.3f} delay={delay * 1e3:.1f} ms "
          f"rms={rms:.3f} overshoot={y.max() - 1:.3f}")
    assert wn_hz == pytest.approx(3.3, rel=0.10)
    assert zeta == pytest.approx(0.6, rel=0.10)
    assert y.max() - 1 <= 0.10           # the paddle-size overshoot budget
    assert rms < 0.06                     # it *is* close to a second order
    assert abs(y[-1] - 1) < 0.02          # unit DC gain
    # The time-domain delay cannot be below the plant's dead time (latch + transport).
    assert 0.028 <= delay <= 0.050


def test_explicit_integral_overshoots(rig):
    # Documented in robot_pid: the seed's extra I term on top of the feedback addition.
    _t, y = closed_loop_step(rig, 0.003, integral=True)
    assert y.max() - 1 > 0.2


def test_reset_is_bumpless_and_zero_error_holds(rig):
    pid = RobotPID(rig.control, 0.02)
    x = np.array([0.1, 0.0, 0.3])
    pid.reset(x)
    for _ in range(10):
        np.testing.assert_allclose(pid.step(x, x), x)


def test_output_clamped_to_workspace(rig):
    pid = RobotPID(rig.control, 0.02, ws=rig.workspace)
    pid.reset(np.zeros(3))
    u = pid.step(np.array([5.0, 0.0, 0.0]), np.zeros(3))
    assert u[0] == rig.workspace.x_max_m


def test_non_finite_refused(rig):
    pid = RobotPID(rig.control, 0.02)
    with pytest.raises(ValueError, match="non-finite"):
        pid.step(np.array([np.nan, 0, 0]), np.zeros(3))
    with pytest.raises(ValueError):
        RobotPID(rig.control, 0.0)
