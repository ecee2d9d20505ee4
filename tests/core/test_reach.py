"""core.reach: the reachability ceiling (best setpoint plan, executed on the sim robot)."""

from __future__ import annotations

import numpy as np
import pytest

from core.config import RigConfig
from core.eval import drive_to_known_impact
from core.frames import Impact
from core.reach import best_plan, frame_times, responses, run_setpoints


@pytest.fixture(scope="module")
def cfg():
    return RigConfig()


def test_frame_times_start_at_the_first_chance_and_stop_before_the_impact(cfg):
    t = frame_times(cfg, 0.395, 0.6629)
    assert t[0] == pytest.approx(0.395) and t[-1] < 0.6629
    assert np.allclose(np.diff(t), cfg.camera.frame_period_s)
    assert len(frame_times(cfg, 0.5, 0.5)) == 0


def test_the_robot_is_linear_so_the_plan_does_what_it_promised(cfg):
    """The program's prediction of the paddle at t* equals the executed run (no actuator
    limit reached): the responses describe the simulated robot exactly."""
    p = best_plan(cfg, 0.35, 0.05, 1.2, 0.6)
    assert np.allclose(p.paddle_xyz[[0, 2]], p.predicted_xyz[[0, 2]], atol=1e-6)
    assert np.allclose(p.paddle_xyz[[0, 2]], [0.35, 0.05], atol=1e-4)  # time to spare


def test_the_plan_obeys_the_limiter(cfg):
    ws, dt = cfg.workspace, cfg.camera.frame_period_s
    p = best_plan(cfg, -0.7, 0.55, 0.9, 0.6)  # far, little time: the limits bind
    park = np.asarray(ws.park_xyz_m)
    u = np.vstack([park, park, p.setpoints_xyz])
    d1, d2 = np.diff(u, axis=0), np.diff(u, n=2, axis=0)
    assert np.abs(d1).max() <= ws.v_max_mps * dt + 1e-9
    assert np.abs(d2).max() <= ws.a_max_mps2 * dt * dt + 1e-9
    assert (u[:, 0] >= ws.x_min_m - 1e-9).all() and (u[:, 2] <= ws.z_max_m + 1e-9).all()
    assert np.allclose(u[:, 1], park[1])


def test_responses_are_causal_and_add_up_to_the_step_response(cfg):
    t = frame_times(cfg, 0.4, 0.7)
    p0, g = responses(cfg, t, 0.7)
    # a setpoint sent within the robot's delay of t* cannot move the paddle by t*
    assert g[-1, 0] == pytest.approx(0.0, abs=1e-3)
    assert (g[:, 0] >= 0).all() and np.array_equal(g[:, 0], g[:, 2]) and not g[:, 1].any()
    # one frame probed on its own, per axis, gives the same response (the axes are alike
    # and independent, which lets one simulation probe three frames)
    park = np.asarray(cfg.workspace.park_xyz_m)
    for k, ax in ((4, 0), (4, 2), (7, 1)):
        plan = np.tile(park, (len(t), 1))
        plan[k, ax] += 0.01
        assert (run_setpoints(cfg, t, plan, 0.7)[ax] - p0[ax]) / 0.01 == \
            pytest.approx(g[k, 0], abs=1e-9)
    # linearity: holding +5 cm from t0 on moves the paddle at t* by 5 cm x sum(g)
    step = np.tile(park + np.array([0.05, 0.0, 0.05]), (len(t), 1))
    p = run_setpoints(cfg, t, step, 0.7)
    assert p[0] - p0[0] == pytest.approx(0.05 * g[:, 0].sum(), rel=1e-6)


@pytest.mark.parametrize("seed", range(4))
def test_no_controller_beats_the_ceiling(cfg, seed):
    """The product's controller told the truth never ends nearer the target than the best
    plan does (per axis, for random targets and times to go)."""
    rng = np.random.default_rng(seed)
    for _ in range(3):
        x, z = rng.uniform(-0.7, 0.7), rng.uniform(-0.08, 0.55)
        t0, togo = 0.4, rng.uniform(0.15, 0.6)
        p = best_plan(cfg, x, z, t0 + togo, t0)
        c = drive_to_known_impact(cfg, Impact(x, z, t0 + togo), t0)
        for ax, target in ((0, x), (2, z)):
            assert abs(p.paddle_xyz[ax] - target) <= abs(c[ax] - target) + 1e-4
