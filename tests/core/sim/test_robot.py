"""The simulated robot: ZOH at 14 ms, the plant delay (25 ms step-fitted, 35 ms as the 50 Hz
identification sees it), stroke timing, rod, limits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from core.config import RigConfig
from core.ident.fits import second_order_step
from core.sim.robot import RobotModel


def test_setpoint_latched_at_next_cycle_then_transport_delay(rig):
    m = RobotModel(rig, xyz0=np.zeros(3))
    d_t = rig.robot.plant_delay_s - rig.robot.cycle_s
    m.command(np.array([0.1, 0.0, 0.0]), 0.020)     # latched at 0.028 (2 x 14 ms)
    m.advance(0.028 + d_t - 1e-4)
    assert m.feedback_xyz[0] == 0.0                  # nothing moves before latch + delay
    m.advance(0.028 + d_t + 0.003)
    assert m.feedback_xyz[0] > 0.0
    assert m.latched_setpoint[0] == 0.1


def test_zero_order_hold_only_last_command_of_a_cycle_counts(rig):
    a = RobotModel(rig, xyz0=np.zeros(3))
    b = RobotModel(rig, xyz0=np.zeros(3))
    a.command(np.array([0.3, 0, 0]), 0.015)          # superseded before the 0.028 latch
    a.command(np.array([0.1, 0, 0]), 0.020)
    b.command(np.array([0.1, 0, 0]), 0.027)
    a.advance(0.5)
    b.advance(0.5)
    np.testing.assert_array_equal(a.feedback_xyz, b.feedback_xyz)


def _open_loop_mean_step(cfg: RigConfig) -> tuple[np.ndarray, np.ndarray]:
    """Setpoint step -> feedback as the loop sees it (newest 14 ms frame), mean over the
    phase of the step against the robot cycle."""
    cyc = cfg.robot.cycle_s
    t = np.arange(0.0, 1.0, 0.001)
    ys = []
    for ph in np.arange(0.0, cyc, 0.001):
        m = RobotModel(cfg, xyz0=np.zeros(3))
        t0 = 0.1 + ph
        m.command(np.array([0.05, 0.0, 0.0]), t0)
        m.advance(t0 + 1.0)
        ys.append([m.feedback_at(math.floor((t0 + tk) / cyc + 1e-9) * cyc)[0] / 0.05
                   for tk in t])
    return t, np.mean(ys, axis=0)


def test_step_fitted_delay_is_the_configured_plant_delay(rig):
    """The delay a second-order step fit finds is robot.plant_delay_s (25 ms, +-10 %). The
    35 ms of SPEC section 1 is what the 50 Hz white-noise identification finds on this
    plant (the hold's half period on top): tests/core/ident/test_experiment.py."""
    t, y = _open_loop_mean_step(rig)
    wn = 2 * math.pi * rig.robot.plant_wn_hz

    def res(p):
        return second_order_step(t, wn, rig.robot.plant_zeta, p[0]) - y

    delay = least_squares(res, [0.02], bounds=([0.0], [0.1])).x[0]
    assert delay == pytest.approx(rig.robot.plant_delay_s, rel=0.10)


def test_deterministic(rig):
    def run():
        m = RobotModel(rig)
        for k in range(50):
            m.command(np.array([0.3 * math.sin(k / 7), 0.0, 0.2]), k * 0.02)
            m.advance(k * 0.02 + 0.013)
        return m.paddle_xyz, m.lens_xyz

    (p1, l1), (p2, l2) = run(), run()
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(l1, l2)


def test_stroke_contact_ready_at_latency(rig):
    m = RobotModel(rig, xyz0=np.zeros(3))
    t_hit = 0.1
    m.start_stroke(t_hit)
    lat = rig.robot.stroke_latency_s
    m.advance(t_hit + lat - 0.010)
    assert m.stroke_active and m.paddle_xyz[1] < 0    # backswing
    m.advance(t_hit + lat)
    assert m.paddle_xyz[1] == pytest.approx(0.0, abs=2e-3)
    # forward at peak speed through the contact position
    y0 = m.paddle_at(t_hit + lat - 0.001)[1]
    assert (m.paddle_xyz[1] - y0) / 0.001 > 1.5
    m.advance(t_hit + rig.robot.stroke_duration_s + 0.01)
    assert not m.stroke_active
    assert abs(m.paddle_xyz[1]) < 1e-3
    # peak depth reached in between
    ys = [m.paddle_at(t_hit + k * 0.002)[1] for k in range(100)]
    assert max(ys) == pytest.approx(rig.robot.stroke_depth_m, rel=0.05)


def test_stroke_profile_velocity_continuous(rig):
    m = RobotModel(rig)
    taus = np.arange(0.0, rig.robot.stroke_duration_s, 1e-4)
    vel = np.array([m.stroke_offset(t)[1] for t in taus])
    pos = np.array([m.stroke_offset(t)[0] for t in taus])
    assert np.max(np.abs(np.diff(vel))) < 0.1          # no velocity jumps
    np.testing.assert_allclose(np.gradient(pos, taus)[5:-5], vel[5:-5], atol=0.05)


def test_the_stroke_starts_and_ends_at_rest(rig):
    """No velocity step when the stroke begins (it used to jump from 0 to -2.2 m/s) or ends;
    the backswing stays a short one (the paddle's Y range is the workspace's business)."""
    m = RobotModel(rig)
    lat, dur = rig.robot.stroke_latency_s, rig.robot.stroke_duration_s
    assert m.stroke_offset(-1e-4) == (0.0, 0.0) and m.stroke_offset(dur) == (0.0, 0.0)
    assert m.stroke_offset(0.0) == (0.0, 0.0)
    assert abs(m.stroke_offset(1e-4)[1]) < 0.02 and abs(m.stroke_offset(dur - 1e-4)[1]) < 0.02
    back = min(m.stroke_offset(t)[0] for t in np.arange(0.0, lat, 1e-4))
    assert -0.03 < back < -0.01


def test_rod_resonance_rings_at_7_5_hz(rig):
    m = RobotModel(rig, xyz0=np.zeros(3))
    m.command(np.array([0.3, 0.0, 0.0]), 0.0)
    m.advance(2.0)
    t = np.arange(0.5, 2.0, 0.001)
    defl = np.array([m.lens_at(tk)[0] - m.paddle_at(tk)[0] for tk in t])
    defl -= defl.mean()
    spec = np.abs(np.fft.rfft(defl * np.hanning(len(defl))))
    f = np.fft.rfftfreq(len(defl), 0.001)
    assert f[np.argmax(spec[1:]) + 1] == pytest.approx(rig.robot.rod_resonance_hz, abs=0.7)
    # the lens sits at the configured offset above the paddle at rest
    m2 = RobotModel(rig, xyz0=np.zeros(3))
    m2.advance(0.1)
    np.testing.assert_allclose(m2.lens_xyz, rig.camera.lens_offset_m, atol=1e-9)


def test_actuator_saturation(rig):
    m = RobotModel(rig, xyz0=np.array([-0.7, 0.0, 0.2]))
    m.command(np.array([0.7, 0.0, 0.2]), 0.0)
    t = np.arange(0.05, 1.0, 0.001)
    m.advance(1.0)
    x = np.array([m.feedback_at(tk)[0] for tk in t])
    v = np.diff(x) / 0.001
    assert v.max() <= rig.robot.actuator_v_max_mps * 1.001
    assert np.max(np.abs(np.diff(v))) / 0.001 <= rig.robot.actuator_a_max_mps2 * 1.01


def test_history_and_errors(rig):
    m = RobotModel(rig)
    m.advance(4.0)
    with pytest.raises(ValueError, match="older"):
        m.paddle_at(0.1)
    with pytest.raises(ValueError, match="ahead"):
        m.lens_at(5.0)
    with pytest.raises(ValueError, match="backwards"):
        m.advance(3.0)
    with pytest.raises(ValueError, match="not finite"):
        m.command(np.array([np.nan, 0, 0]), 4.0)
    assert m.lens_vel_at(3.5).shape == (3,)


def test_time_origin_shifts_everything(rig):
    a = RobotModel(rig, xyz0=np.zeros(3))
    b = RobotModel(rig, xyz0=np.zeros(3), t0_s=1000.0)
    a.command(np.array([0.1, 0.0, 0.0]), 0.02)
    b.command(np.array([0.1, 0.0, 0.0]), 1000.02)
    a.advance(0.3)
    b.advance(1000.3)
    np.testing.assert_allclose(a.paddle_xyz, b.paddle_xyz, atol=1e-12)
    assert b.t_s == pytest.approx(1000.3)
    np.testing.assert_allclose(a.lens_at(0.2), b.lens_at(1000.2), atol=1e-12)


def test_controlled_stop_brakes_at_actuator_limit_and_holds(rig):
    m = RobotModel(rig, xyz0=np.array([-0.7, 0.0, 0.2]))
    m.command(np.array([0.7, 0.0, 0.2]), 0.0)
    m.advance(0.08)
    v0 = m.velocity_xyz[0]
    assert v0 > 1.0
    m.stop(0.08)
    x0 = m.feedback_xyz[0]
    m.advance(1.5)
    assert abs(m.velocity_xyz[0]) < 1e-9
    braking = v0**2 / (2 * rig.robot.actuator_a_max_mps2)
    assert m.feedback_xyz[0] == pytest.approx(x0 + braking, abs=0.01)
    assert m.feedback_xyz[0] < 0.0


def test_linear_fast_paths_equal_step_by_step_path(rig):
    def run(fast: bool):
        m = RobotModel(rig)
        if not fast:   # force the step-by-step path (no linear batch, no linear step)
            m._fast_step = lambda u, v0: False
            m._batch = lambda k_target: False
        m.start_stroke(0.3)
        for k in range(1, 60):
            x = 0.5 * math.sin(k / 5) if k < 30 else (-0.7 if k < 40 else 0.7)  # saturates
            m.command(np.array([x, 0.02 * k % 0.2, 0.2]), k * 0.02)
            if k == 45:
                m.stop(k * 0.02 + 0.003)                                      # braking
            m.advance(k * 0.02 + 0.0123)
        return np.array([[*m.paddle_at(t), *m.lens_at(t), *m.feedback_at(t)]
                         for t in np.arange(0, 1.19, 0.001)])

    np.testing.assert_allclose(run(True), run(False), atol=1e-12)


def test_history_ring_consistent_across_its_wrap(rig):
    """Batched sub-steps write the history ring as contiguous slices unless they wrap: after
    more than one ring's worth of motion every kept row holds its own grid time, and the
    lookups follow the motion across the wrap (no stale rows)."""
    m = RobotModel(rig)
    rng = np.random.default_rng(3)
    t = 0.0
    while t < 1.6 * 3.0:   # 1.6 x HISTORY_S
        t += 0.02
        m.command(np.array(rig.workspace.park_xyz_m) + rng.uniform(-0.05, 0.05, 3), t)
        m.advance(t)
    k_new = m._k
    ks = np.arange(k_new - m._hist_n + 1, k_new + 1)
    assert np.allclose(m._hist_t[ks % m._hist_n], ks * m.h_s, rtol=0, atol=1e-9)
    fb = np.array([m.feedback_at(tt) for tt in np.arange(t - 2.9, t, 0.003)])
    assert np.all(np.abs(np.diff(fb, axis=0)) < 0.05)   # continuous: no jump to old rows
