"""The response governor: the simulated robot's actual paddle stays inside the workspace,
not only its setpoints."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.config import load_config
from core.control.arrival import ArrivalPlanner
from core.control.controller import ControlInput, Controller
from core.control.envelope import ENVELOPE_TOL_M
from core.control.limits import SetpointLimiter, workspace_bounds
from core.frames import Impact
from core.loop import _default_limiter
from core.sim.robot import RobotModel
from core.telemetry import Mode

DT = 0.02
#: The truth robot (ZOH at its 14 ms cycle, motor lag) against the model's frame grid.
SLACK_M = ENVELOPE_TOL_M + 0.002


def _drive(cfg, mode, targets, t_end=1.5, start=None):
    """Drive the simulator's robot with the product's controller + limiter toward
    ``targets`` [(t_from_s, x, z)], frame by frame; return (paddle positions on a 2 ms grid,
    setpoints, the controller)."""
    model = RobotModel(cfg)
    if start is not None:
        model.command(np.asarray(start), -1.0)
        model.advance(0.0)
    lim = _default_limiter(cfg)
    lim.reset(model.feedback_xyz, -DT)
    ctl = Controller(cfg, limiter=lim)
    ctl.set_mode(mode)
    sps = []
    for k in range(round(t_end / DT)):
        t = k * DT
        model.advance(t)
        x, z = [(x, z) for t0, x, z in targets if t0 <= t][-1]
        inp = ControlInput(now_s=t, robot_xyz=model.feedback_xyz,
                           impact=Impact(x, z, t + 0.6), ball_seen=True)
        out = ctl.step(inp)
        model.command(out.setpoint_xyz, t)
        sps.append(out.setpoint_xyz.copy())
    model.advance(t_end)
    ts = np.arange(0.0, t_end, 0.002)
    return np.array([model.paddle_at(t) for t in ts]), np.array(sps), ctl


def _outside_m(cfg, paddle):
    """How far the paddle went outside the workspace box (m; 0 inside)."""
    lo, hi = workspace_bounds(cfg.workspace)
    return float(max(np.max(lo - paddle), np.max(paddle - hi), 0.0))


EDGE_TARGETS = [(0.75, 0.2), (-0.75, 0.2), (0.0, -0.10), (0.0, 0.60), (0.9, 0.7),
                (-1.2, -0.4)]


@pytest.mark.parametrize("mode", [Mode.KALMAN, Mode.EKF, Mode.POLY])
@pytest.mark.parametrize("target", EDGE_TARGETS)
def test_a_move_to_the_edge_keeps_the_actual_paddle_inside(mode, target):
    cfg = load_config()
    paddle, _, ctl = _drive(cfg, mode, [(0.0, *target)])
    assert _outside_m(cfg, paddle) <= SLACK_M
    assert ctl.governor.held_back > 0
    # and it still gets there: within a centimetre of the clamped target at the end
    lo, hi = workspace_bounds(cfg.workspace)
    want = np.clip([target[0], 0.0, target[1]], lo, hi)
    assert abs(paddle[-1, 0] - want[0]) < 0.01 and abs(paddle[-1, 2] - want[2]) < 0.01


def test_without_the_governor_the_robot_overshoots_the_edge():
    """What it is for: the under-damped robot carries the paddle ~0.1 m past the box."""
    cfg = load_config()
    cfg.control.keep_response_inside = False
    paddle, sps, ctl = _drive(cfg, Mode.KALMAN, [(0.0, 0.75, 0.2)])
    _, hi = workspace_bounds(cfg.workspace)
    assert np.all(sps <= hi + 1e-9)           # every setpoint inside the box ...
    assert _outside_m(cfg, paddle) > 0.05     # ... and the paddle far outside it
    assert ctl.governor is None


def test_in_the_middle_of_the_box_the_setpoints_are_left_alone():
    cfg = load_config()
    _, sps_on, ctl = _drive(cfg, Mode.EKF, [(0.0, 0.3, 0.25), (0.6, -0.2, 0.1)])
    cfg.control.keep_response_inside = False
    _, sps_off, _ = _drive(cfg, Mode.EKF, [(0.0, 0.3, 0.25), (0.6, -0.2, 0.1)])
    assert ctl.governor.held_back == 0
    np.testing.assert_array_equal(sps_on, sps_off)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-1.0, 1.0), st.floats(-0.3, 0.8)), min_size=1,
                max_size=4),
       st.sampled_from([Mode.KALMAN, Mode.EKF, Mode.TRACKING, Mode.IDLE]))
def test_any_sequence_of_targets_keeps_the_paddle_inside(targets, mode):
    """Targets anywhere (inside, on and beyond the edges), switched every 0.3 s."""
    cfg = load_config()
    seq = [(0.3 * i, x, z) for i, (x, z) in enumerate(targets)]
    paddle, _, _ = _drive(cfg, mode, seq, t_end=0.3 * len(seq) + 0.9)
    assert _outside_m(cfg, paddle) <= SLACK_M


def _planner_after(cfg, sent):
    """A planner whose estimate has followed ``sent`` [(t, x)] on the x axis from rest at
    sent[0]'s x (no feedback: the model's own propagation)."""
    pl = ArrivalPlanner(cfg.robot_model, limiter=SetpointLimiter(cfg.workspace),
                        frame_period_s=DT)
    pl.update(sent[0][0], np.array([sent[0][1], 0.0, 0.2]))
    for t, x in sent:
        pl.update(t, None)
        pl.note_sent(t, np.array([x, 0.0, 0.2]))
    return pl


def _true_extremes(pl, u, s1, steps=200):
    """The model's response to u held, stepped for 4 s with no early exit."""
    (t_a, x_a), (t_b, x_b) = pl._sent[-2], pl._sent[-1]
    sp, v_sp = x_b[0], (x_b[0] - x_a[0]) / (t_b - t_a)
    p00, p01, p10, p11 = pl._phi_frame
    r, v = float(s1[0]), float(s1[1])
    lo, hi = r, r
    for _ in range(steps):
        sp_new = pl.limiter.step_axis(sp, v_sp, u, -0.75, 0.75, DT)
        v_sp, sp = (sp_new - sp) / DT, sp_new
        e = r - sp
        r, v = p00 * e + p01 * v + sp, p10 * e + p11 * v
        lo, hi = min(lo, r), max(hi, r)
    return lo, hi


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-0.75, 0.75), min_size=2, max_size=12), st.floats(-0.75, 0.75),
       st.floats(0.05, 0.74))
def test_the_cheap_test_and_the_early_exit_never_hide_an_excursion(xs, u, half_width):
    """``held_stays_inside`` is sufficient, and ``held_extremes`` reports every excursion
    beyond [lo, hi] that the full 4 s response makes (on the same frame grid)."""
    cfg = load_config()
    sent = [(k * DT, x) for k, x in enumerate(xs)]
    pl = _planner_after(cfg, sent)
    now = sent[-1][0] + DT
    pl.update(now, None)
    s1 = pl.state_ahead(now)[:, 0]
    lo, hi = -half_width, half_width
    true_lo, true_hi = _true_extremes(pl, u, s1)
    if pl.held_stays_inside(0, u, s1, lo, hi):
        assert lo - 1e-9 <= true_lo and true_hi <= hi + 1e-9
    r_min, r_max = pl.held_extremes(0, u, s1, lo, hi)
    if true_hi > hi:
        assert math.isclose(r_max, true_hi, abs_tol=1e-9)
    if true_lo < lo:
        assert math.isclose(r_min, true_lo, abs_tol=1e-9)
