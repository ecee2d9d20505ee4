"""Arrival-timed setpoints: the closed-form transition, the robot-state estimate, the lead."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

from core.config import RigConfig, RobotModelConfig
from core.control.arrival import ArrivalPlanner, transition
from core.control.controller import ControlInput, Controller
from core.eval import drive_to_known_impact
from core.frames import Impact
from core.sim.robot import RobotModel
from core.telemetry import Mode


@pytest.mark.parametrize("zeta", [0.05, 0.5, 1.0, 2.5])
def test_transition_is_the_matrix_exponential(zeta):
    wn = 2 * math.pi * 1.5
    a = np.array([[0.0, 1.0], [-wn * wn, -2 * zeta * wn]])
    for tau in (0.0, 0.013, 0.2, 0.9):
        assert np.allclose(transition(wn, zeta, tau), scipy.linalg.expm(a * tau),
                           rtol=1e-9, atol=1e-9)


def test_the_estimate_follows_the_simulated_robot():
    """Driven by the setpoints sent (and pulled toward the feedback) the planner's robot
    position stays within millimetres of the simulated robot's through a jerky sequence."""
    cfg = RigConfig()
    robot = RobotModel(cfg)
    plan = ArrivalPlanner(cfg.robot_model)
    rng = np.random.default_rng(3)
    sp = np.array(cfg.workspace.park_xyz_m)
    worst = 0.0
    for k in range(100):
        t = 0.02 * k
        robot.advance(t)
        plan.update(t, robot.feedback_xyz)
        worst = max(worst, float(np.abs(plan._s[0] - robot.feedback_xyz).max()))
        if k % 10 == 0:
            sp = sp + rng.uniform(-0.1, 0.1, 3) * np.array([1, 0, 1])
        robot.command(sp, t)
        plan.note_sent(t, sp)
    assert worst < 0.005


def _paddle_error_at_impact(cfg: RigConfig, time_to_go_s: float, target=(0.3, 0.45)):
    """Oracle run (``core.eval.drive_to_known_impact``): the true impact known from t = 0.5 s,
    the Controller with the safety limiter driving the simulated robot; max(|dx|, |dz|) of
    the paddle at the impact time."""
    imp = Impact(target[0], target[1], 0.5 + time_to_go_s)
    p = drive_to_known_impact(cfg, imp, 0.5)
    return max(abs(p[0] - imp.x_m), abs(p[2] - imp.z_m))


@pytest.mark.parametrize("target", [(0.3, 0.45), (-0.4, 0.0)])
def test_the_lead_brings_the_paddle_closer_at_the_impact_time(target):
    """Moves of 0.3-0.4 m with 0.30-0.60 s to go: setpoint = target leaves the under-damped
    robot short or overshooting by 4.5-7 cm on average; the arrival-timed setpoint halves
    that (one time to go may still favour the plain setpoint: 0.3 s to (0.3, 0.45))."""
    plain = RigConfig()
    plain.control.arrival_shaping = False
    shaped = RigConfig()
    togo = np.arange(0.30, 0.601, 0.05)
    e_plain = np.mean([_paddle_error_at_impact(plain, t, target) for t in togo])
    e_shaped = np.mean([_paddle_error_at_impact(shaped, t, target) for t in togo])
    assert e_plain > 0.04
    assert e_shaped < 0.6 * e_plain


def test_with_time_to_spare_the_setpoint_is_the_target():
    cfg = RigConfig()
    c = Controller(cfg)
    c.set_mode(Mode.EKF)
    park = np.array(cfg.workspace.park_xyz_m)
    out = None
    for k in range(5):
        out = c.step(ControlInput(now_s=0.02 * k, robot_xyz=park, impact=Impact(0.3, 0.1, 3.0)))
    assert np.allclose(out.setpoint_xyz, [0.3, 0.0, 0.1], atol=1e-3)


def test_the_lead_is_capped_and_the_setpoint_stays_in_the_workspace():
    """With almost no time left the lead is at most max_gain x the distance still missing,
    and the clamped setpoint never leaves the workspace."""
    cfg = RigConfig()
    ws = cfg.workspace
    plan = ArrivalPlanner(cfg.robot_model, max_gain=1.5)
    park = np.array(ws.park_xyz_m)
    plan.update(0.0, park)
    target = np.array([0.2, 0.0, 0.3])
    u = plan.setpoint(target, t_impact_s=0.05, now_s=0.0)
    # at rest at park, r_hold ~ park: |u - x*| <= 1.5 |x* - park|
    assert abs(u[0] - target[0]) <= 1.5 * abs(target[0] - park[0]) + 1e-9
    assert u[0] > target[0]  # ... in the direction of the move
    c = Controller(cfg)
    c.set_mode(Mode.EKF)
    for k in range(20):
        out = c.step(ControlInput(now_s=0.02 * k, robot_xyz=park,
                                  impact=Impact(0.74, 0.59, 0.02 * k + 0.06)))
        p = out.setpoint_xyz
        assert ws.x_min_m <= p[0] <= ws.x_max_m and ws.z_min_m <= p[2] <= ws.z_max_m


@pytest.mark.parametrize("modes, led", [(("ekf",), {Mode.EKF}),
                                         (("kalman", "poly", "ekf"), {Mode.KALMAN, Mode.POLY,
                                                                      Mode.EKF})])
def test_the_lead_acts_in_the_configured_modes_only(modes, led):
    """control.arrival_modes: the seed predictors (early, noisy impact times) get setpoint =
    target by default; the EKF gets the lead."""
    cfg = RigConfig()
    cfg.control.arrival_modes = modes
    park = np.array(cfg.workspace.park_xyz_m)
    for mode in (Mode.KALMAN, Mode.POLY, Mode.EKF):
        c = Controller(cfg)  # no limiter: the setpoint as asked
        c.set_mode(mode)
        out = None
        for k in range(3):
            out = c.step(ControlInput(now_s=0.02 * k, robot_xyz=park,
                                      impact=Impact(0.3, 0.1, 0.04 + 0.35)))
        lead = abs(out.setpoint_xyz[0] - out.target_xyz[0])
        assert (lead > 0.01) == (mode in led), (mode, lead)


def test_a_bad_gain_is_refused():
    with pytest.raises(ValueError, match="max_gain"):
        ArrivalPlanner(RobotModelConfig(), max_gain=0.5)
    with pytest.raises(ValueError, match="feedback_gain"):
        ArrivalPlanner(RobotModelConfig(), feedback_gain=1.5)
    with pytest.raises(ValueError, match="window_s"):
        ArrivalPlanner(RobotModelConfig(), window_s=-0.01)
