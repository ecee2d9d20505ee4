"""Tracking PD: the seed's gains, the derivative term, and the integrating loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.control.tracking import PDGains, TrackingPD


def test_gains_are_the_seeds(rig):
    pd = TrackingPD(rig.control)
    assert (pd.gx.p, pd.gx.d_hz) == (0.57, 0.50)
    assert (pd.gz.p, pd.gz.d_hz) == (0.43, 0.45)
    assert PDGains(1.0, 0.5).td_s == pytest.approx(1 / math.pi)


def test_proportional_step_adds_to_fed_back_position(rig):
    pd = TrackingPD(rig.control)
    u = pd.step(np.array([0.1, -0.2]), np.array([0.3, 0.0, 0.2]), 0.0)
    # first sample: no derivative
    k = rig.control.tracking_scale
    assert u[0] == pytest.approx(0.3 + k * 0.57 * 0.1)
    assert u[2] == pytest.approx(0.2 - k * 0.43 * 0.2)
    assert u[1] == 0.0


def test_derivative_uses_the_true_interval(rig):
    pd = TrackingPD(rig.control)
    r = np.zeros(3)
    pd.step(np.array([0.0, 0.0]), r, 0.0)
    u = pd.step(np.array([0.02, 0.0]), r, 0.02)  # de/dt = 1 m/s
    td = 1 / (2 * math.pi * 0.5)
    k = rig.control.tracking_scale
    assert u[0] == pytest.approx(k * 0.57 * (0.02 + td * 1.0))
    pd.reset()
    u2 = pd.step(np.array([0.02, 0.0]), r, 0.04)
    assert u2[0] == pytest.approx(k * 0.57 * 0.02)  # no derivative kick after reset


def _simulate_tracking(rig, ball_x, t_end=2.0):
    """Discrete loop: camera delay 170 ms total (135 ms latency + robot 35 ms) and a robot
    following its setpoint through a second-order 3.3 Hz / zeta 0.6 loop."""
    dt = 1 / 50
    delay = round(0.17 / dt)
    pd = TrackingPD(rig.control)
    wn, zeta = 2 * math.pi * 3.3, 0.6
    r = v = 0.0
    u = 0.0
    hist = []
    out = []
    sub = 20
    for k in range(int(t_end / dt)):
        t = k * dt
        hist.append(ball_x(t) - r)  # camera error at capture
        if len(hist) > delay:
            e = hist[-1 - delay]
            u = pd.step(np.array([e, 0.0]), np.array([r, 0.0, 0.0]), t - delay * dt)[0]
        for _ in range(sub):
            a = wn * wn * (u - r) - 2 * zeta * wn * v
            v += a * dt / sub
            r += v * dt / sub
        out.append((t, r, ball_x(t)))
    return np.array(out)


def test_tracking_settles_on_a_fixed_ball(rig):
    res = _simulate_tracking(rig, lambda t: 0.2, t_end=4.0)
    assert abs(res[-1, 1] - 0.2) < 0.01  # integrating loop: no steady-state error


def test_seed_p_unscaled_would_be_unstable(rig):
    cfg = rig.model_copy(deep=True)
    cfg.control.tracking_scale = 1.0
    res = _simulate_tracking(cfg, lambda t: 0.2, t_end=4.0)
    assert not abs(res[-1, 1] - 0.2) < 0.05


def test_step_to_90_percent_like_the_seed(rig):
    res = _simulate_tracking(rig, lambda t: 0.2 if t > 0.001 else 0.0, t_end=3.0)
    t90 = res[np.argmax(res[:, 1] >= 0.18), 0]
    assert 0.2 < t90 < 0.5  # seed: 405 ms (X)
    assert res[:, 1].max() < 0.2 * 1.15


def test_tracking_cannot_follow_a_ball(rig):
    """The seed's finding (Fig. 11): a ball crossing 0.4 m in X in 0.5 s leaves the tracking
    loop far behind at the crossing."""
    res = _simulate_tracking(rig, lambda t: min(0.8 * t, 0.4), t_end=0.5)
    lag = res[-1, 2] - res[-1, 1]
    assert lag > 0.10  # more than the paddle half-size: a miss
