"""Bounce detector (seed eq. 18), analytic parabola bounce, restitution + friction bounce."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from core.predict.bounce import (
    detect_bounce,
    parabola_bounce_time,
    reflect_parabola,
    second_difference,
    table_bounce,
)

R = 0.02


def test_second_difference_is_the_seed_formula_at_constant_rate():
    t = np.array([0.0, 0.02, 0.04])
    z = np.array([0.3, 0.25, 0.21])
    assert np.isclose(second_difference(t, z), (0.21 - 2 * 0.25 + 0.3) * 50**2)


def test_free_flight_is_no_bounce_and_a_rebound_is():
    t = np.array([0.0, 0.02, 0.04])
    flight = 0.1 - 0.5 * 9.81 * t**2
    assert not detect_bounce(t, flight, -0.13, 60.0, 0.15)
    rebound = np.array([-0.08, -0.125, -0.08])  # down 4.5 cm, up 4.5 cm
    assert detect_bounce(t, rebound, -0.13, 60.0, 0.15)
    assert not detect_bounce(t, rebound + 0.5, -0.13, 60.0, 0.15)  # far above the table


def test_parabola_bounce_and_elastic_reflection():
    a, b, c = -4.905, 1.0, 0.2
    tb = parabola_bounce_time(a, b, c, -0.13, 0.0)
    assert np.isclose(a * tb**2 + b * tb + c, -0.13) and 2 * a * tb + b < 0
    a2, b2, c2 = reflect_parabola(a, b, tb, -0.13)
    assert np.isclose(a2 * tb**2 + b2 * tb + c2, -0.13)
    assert np.isclose(2 * a2 * tb + b2, -(2 * a * tb + b))
    assert parabola_bounce_time(a, b, c, -5.0, 10.0) is None


def test_no_spin_ball_slows_and_gains_topspin():
    v, w = table_bounce([0.0, -5.0, -3.0], [0.0, 0.0, 0.0], 0.9, 0.2, R)
    assert np.isclose(v[2], 2.7)
    assert np.isclose(v[1], -5.0 + 0.2 * 1.9 * 3.0)  # slips throughout: dv = mu (1+e)|vz|
    assert w[0] > 0  # topspin for a -Y ball is omega along +X


def test_rolling_limit():
    # low speed, high friction: the contact point stops slipping (dv = 2/5 |v_c|)
    v, w = table_bounce([0.0, -0.5, -3.0], [0.0, 0.0, 0.0], 0.9, 0.5, R)
    assert np.isclose(v[1], -0.5 * 0.6)
    vc = v[1] + R * w[0]
    assert abs(vc) < 1e-12


def test_topspin_speeds_the_ball_up_backspin_slows_it():
    top, _ = table_bounce([0.0, -4.0, -3.0], [300.0, 0.0, 0.0], 0.9, 0.2, R)
    back, _ = table_bounce([0.0, -4.0, -3.0], [-300.0, 0.0, 0.0], 0.9, 0.2, R)
    assert top[1] < -4.0 < back[1]


@given(vx=st.floats(-3, 3), vy=st.floats(-8, -0.5), vz=st.floats(-6, -0.2),
       wx=st.floats(-400, 400), wy=st.floats(-400, 400), e=st.floats(0.8, 0.95),
       mu=st.floats(0.05, 0.4))
def test_bounce_never_gains_energy(vx, vy, vz, wx, wy, e, mu):
    m_r2 = 2.0 / 3.0 * R * R  # I / m for a hollow sphere
    v, w = table_bounce([vx, vy, vz], [wx, wy, 0.0], e, mu, R)
    before = vx * vx + vy * vy + vz * vz + m_r2 * (wx * wx + wy * wy)
    after = float(v @ v) + m_r2 * float(w[0] ** 2 + w[1] ** 2)
    assert after <= before * (1 + 1e-9)
