"""Ball physics against known answers: parabola, 1-D quadratic drag, Magnus signs, bounce
energy and friction, the net, and agreement of the scalar and batched integrators."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares

from core.config import BallPhysicsConfig, RigConfig
from core.io.tracks import read_tracks
from core.sim.ball import INERTIA_FACTOR, BallPhysics, BallState, _bounce

TWO_PI = 2 * math.pi


def physics(rig: RigConfig, **phys) -> BallPhysics:
    cfg = rig.sim.ball.model_copy(update=phys)
    return BallPhysics(BallPhysicsConfig.model_validate(cfg.model_dump()), rig.ball, rig.table)


def state(pos, vel, spin=(0.0, 0.0, 0.0), t=0.0) -> BallState:
    return BallState(t, np.array(pos, float), np.array(vel, float), np.array(spin, float))


def test_drag_free_spin_free_ball_follows_the_parabola(rig):
    p = physics(rig, drag_coefficient=0.0, lift_coefficient=0.0)
    # far beside the table: nothing to bounce on
    s0 = state((3.0, 2.0, 1.0), (0.4, -3.0, 4.0), (0.0, 300.0, 0.0))
    tr = p.simulate(s0, 1.0, 0.01, y_stop_m=-10)
    t = tr.t_s
    assert t[-1] == pytest.approx(1.0)
    expect = np.stack([3.0 + 0.4 * t, 2.0 - 3.0 * t, 1.0 + 4.0 * t - 0.5 * 9.81 * t**2], 1)
    assert np.abs(tr.pos_m - expect).max() < 1e-3
    assert np.abs(tr.pos_m - expect).max() < 1e-9  # RK4 is exact on a parabola
    assert not tr.bounces and not tr.hit_net


def test_quadratic_drag_slows_a_10_mps_ball_by_the_closed_form(rig):
    p = physics(rig, drag_coefficient=0.4)
    p.g = 0.0  # 1-D: dv/dt = -k_d v^2  ->  v = v0 / (1 + k_d v0 t), x = ln(1 + k_d v0 t) / k_d
    r, m = rig.ball.radius_m, rig.ball.mass_kg
    kd = 0.5 * rig.sim.ball.air_density_kgpm3 * 0.4 * math.pi * r * r / m
    assert p.kd == pytest.approx(kd)
    s0 = state((3.0, 5.0, 2.0), (0.0, -10.0, 0.0))
    tr = p.simulate(s0, 0.5, 0.05, y_stop_m=-10)
    t = tr.t_s
    v = 10.0 / (1 + kd * 10.0 * t)
    y = 5.0 - np.log(1 + kd * 10.0 * t) / kd
    np.testing.assert_allclose(-tr.vel_mps[:, 1], v, rtol=1e-9)
    np.testing.assert_allclose(tr.pos_m[:, 1], y, atol=1e-9)
    assert -tr.vel_mps[-1, 1] < 10.0 * 0.7  # it really slowed (about 36 % in 0.5 s)


def _z_after(p, spin, t=0.3):
    s0 = state((0.0, 3.1, 0.3), (0.0, -8.0, 1.0), spin)
    return p.step(s0, t).pos_m[2]


def test_topspin_dips_and_backspin_floats(rig):
    p = physics(rig)
    w = TWO_PI * 40
    z0 = _z_after(p, (0, 0, 0))
    z_top = _z_after(p, (w, 0, 0))     # topspin for a ball toward -Y: omega along +X
    z_back = _z_after(p, (-w, 0, 0))
    assert z_top < z0 - 0.02
    assert z_back > z0 + 0.02
    # Magnus acceleration at the start: k_m (omega x v), pointing down for topspin
    a = p.accel(np.zeros(3), np.array([0, -8.0, 0]), np.array([w, 0, 0]))
    assert a[2] == pytest.approx(-9.81 - p.km * w * 8.0)


def test_sidespin_about_plus_z_curves_a_ball_toward_plus_x(rig):
    p = physics(rig)
    s0 = state((0.0, 3.1, 0.3), (0.0, -8.0, 1.0), (0, 0, TWO_PI * 40))
    assert p.step(s0, 0.25).pos_m[0] > 0.02


def test_vertical_bounce_keeps_e_squared_of_the_vertical_energy(rig):
    p = physics(rig, drag_coefficient=0.0)
    zc = rig.table.z_surface_m + rig.ball.radius_m
    h = 0.5
    tr = p.simulate(state((0.0, 1.0, zc + h), (0, 0, 0)), 0.75, 0.001, y_stop_m=-10)
    assert len(tr.bounces) == 1
    b = tr.bounces[0]
    assert b.pos_m[2] == pytest.approx(zc)
    v_in, v_out = tr.bounce_vel_in_mps[0, 2], b.vel_mps[2]
    assert v_in == pytest.approx(-math.sqrt(2 * 9.81 * h), rel=1e-6)
    e = rig.sim.ball.restitution
    assert v_out**2 / v_in**2 == pytest.approx(e**2, rel=1e-9)
    apex = tr.pos_m[tr.t_s > b.t_s, 2].max() - zc
    assert apex == pytest.approx(e**2 * h, abs=1e-3)
    np.testing.assert_allclose(b.vel_mps[:2], 0, atol=1e-12)
    np.testing.assert_allclose(b.spin_radps, 0, atol=1e-12)


def _bounce_of(p, vel, spin):
    tr = p.simulate(state((0.1, 1.0, -0.05), vel, spin), 0.2, 0.002, y_stop_m=-10)
    assert tr.bounces, "expected a bounce"
    return tr.bounce_vel_in_mps[0], tr.bounces[0]


def test_friction_reduces_backspin_and_slows_the_ball(rig):
    p = physics(rig)
    v_in, b = _bounce_of(p, (0.0, -3.0, -2.0), (-TWO_PI * 40, 0, 5.0))
    assert b.vel_mps[1] > v_in[1]                  # slower toward -Y
    assert -TWO_PI * 40 < b.spin_radps[0] < 0      # less backspin, still backspin (slips)
    assert b.spin_radps[2] == pytest.approx(5.0)   # spin about the normal is untouched


def test_friction_speeds_up_a_topspin_ball(rig):
    p = physics(rig)
    # slip velocity u_y = v_y + r w_x > 0: friction pushes toward -Y, spin decreases
    v_in, b = _bounce_of(p, (0.0, -2.0, -2.0), (TWO_PI * 50, 0, 0))
    assert b.vel_mps[1] < v_in[1]
    assert b.spin_radps[0] < TWO_PI * 50


def test_a_no_spin_ball_picks_up_topspin_at_the_bounce(rig):
    p = physics(rig)
    _v, b = _bounce_of(p, (0.0, -5.0, -2.0), (0, 0, 0))
    assert b.spin_radps[0] > 0  # the table grips the bottom: forward roll = topspin (+X)


def test_high_friction_ends_the_bounce_rolling(rig):
    r = rig.ball.radius_m
    vx, vy, vz, wx, wy, _wz = (float(q[()]) for q in _bounce(0.5, -4.0, -3.0, -100.0, 20.0,
                                                              3.0, 0.88, 10.0, r))
    assert vx - r * wy == pytest.approx(0, abs=1e-12)
    assert vy + r * wx == pytest.approx(0, abs=1e-12)
    assert vz == pytest.approx(0.88 * 3.0)


@settings(max_examples=200, deadline=None)
@given(v=st.tuples(*[st.floats(-15, 15)] * 2, st.floats(-15, -0.01)),
       w=st.tuples(*[st.floats(-400, 400)] * 3), mu=st.floats(0, 1), e=st.floats(0.1, 1))
def test_bounce_impulse_is_consistent(v, w, mu, e):
    """Angular impulse = r x linear impulse about the centre; Coulomb bound; slip never
    reverses (friction stops at rolling)."""
    r, k = 0.02, INERTIA_FACTOR
    out = [float(q[()]) for q in _bounce(*v, *w, e, mu, r)]
    jx, jy = out[0] - v[0], out[1] - v[1]
    # (-r n) x J / (k r^2) = (J_y, -J_x, 0) / (k r)
    assert out[3] - w[0] == pytest.approx(jy / (k * r), abs=1e-6)
    assert out[4] - w[1] == pytest.approx(-jx / (k * r), abs=1e-6)
    assert out[5] == w[2]
    assert math.hypot(jx, jy) <= mu * (1 + e) * abs(v[2]) + 1e-9
    u_in = np.array([v[0] - r * w[1], v[1] + r * w[0]])
    u_out = np.array([out[0] - r * out[4], out[1] + r * out[3]])
    assert float(u_in @ u_out) >= -1e-9
    assert out[2] == pytest.approx(-e * v[2])


def test_a_vanishing_slip_rolls_without_a_numerical_warning():
    """A contact slipping by a denormal speed rolls (no impulse worth the name), and the
    slip quotient is not formed for it (it overflowed, found by the property test above)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = [float(q[()]) for q in _bounce(5e-324, 0.0, -2.0, 0.0, 0.0, 0.0, 0.9, 0.2, 0.02)]
    assert out[0] == pytest.approx(0.0, abs=1e-300) and out[2] == pytest.approx(1.8)


def test_net_hit_is_detected_and_ends_the_flight(rig):
    p = physics(rig)
    tr = p.simulate(state((0.0, 2.8, -0.05), (0.0, -8.0, 0.0)), 2.0, 0.005)
    assert tr.hit_net
    assert tr.pos_m[-1, 1] == pytest.approx(rig.table.net_y_m)
    assert tr.pos_m[-1, 2] - rig.ball.radius_m < rig.table.z_surface_m + rig.table.net_height_m
    res = p.advance(state((0.0, 2.8, -0.05), (0.0, -8.0, 0.0)), 0.3)
    assert res.hit_net and res.state.pos_m[1] > rig.table.net_y_m - 0.05  # dropped at the net


def test_a_ball_over_the_net_or_beside_it_passes(rig):
    p = physics(rig)
    over = p.simulate(state((0.0, 2.8, 0.10), (0.0, -8.0, 0.5)), 2.0, 0.005)
    assert not over.hit_net and over.pos_m[-1, 1] < -0.5
    beside = p.simulate(state((1.2, 2.8, -0.05), (0.0, -8.0, 0.0)), 2.0, 0.005)
    assert not beside.hit_net


def test_a_ball_beyond_the_table_falls_past(rig):
    p = physics(rig)
    tr = p.simulate(state((1.0, 1.0, 0.2), (0.0, -1.0, 0.0)), 1.5, 0.005)
    assert not tr.bounces
    assert tr.pos_m[-1, 2] < rig.table.z_surface_m - 0.5


CASES = [
    state((0.0, 3.1, 0.2), (0.0, -8.0, 1.0), (TWO_PI * 30, 0, 0)),
    state((0.3, 3.2, 0.1), (-0.2, -5.0, 1.5), (-TWO_PI * 40, 0, TWO_PI * 10)),
    state((0.0, 2.8, -0.05), (0.0, -8.0, 0.0)),  # net
    state((-0.5, 3.0, 0.6), (0.3, -12.0, -1.5), (TWO_PI * 10, 0, 0)),
]


def test_batched_and_scalar_integrators_agree(rig):
    p = physics(rig)
    many = p.simulate_many(CASES, 2.0, 0.005, vectorise=True)
    for s0, b in zip(CASES, many, strict=True):
        a = p.simulate(s0, 2.0, 0.005)
        assert a.hit_net == b.hit_net
        assert len(a.bounces) == len(b.bounces)
        np.testing.assert_allclose(a.t_s, b.t_s, atol=1e-12)
        np.testing.assert_allclose(a.pos_m, b.pos_m, atol=1e-9)
        np.testing.assert_allclose(a.vel_mps, b.vel_mps, atol=1e-9)
        for ba, bb in zip(a.bounces, b.bounces, strict=True):
            assert ba.t_s == pytest.approx(bb.t_s, abs=1e-12)
            np.testing.assert_allclose(ba.spin_radps, bb.spin_radps, atol=1e-9)
    assert many[2].hit_net and many[0].bounces


def test_stepping_matches_simulate_and_time_steps_are_split(rig):
    p = physics(rig)
    s0 = CASES[0]
    tr = p.simulate(s0, 1.0, 0.005)
    s = s0
    for k in range(1, 60):
        s = p.step(s, 0.005)
        np.testing.assert_allclose(s.pos_m, tr.pos_m[k], atol=1e-9)
    big = p.step(s0, 0.3)  # one call, split into RK4 steps <= dt_s inside
    np.testing.assert_allclose(big.pos_m, tr.state_at(0.3).pos_m, atol=1e-6)
    assert big.t_s == pytest.approx(0.3)
    with pytest.raises(ValueError):
        p.step(s0, -0.001)


def test_state_at_interpolates_and_splits_at_the_bounce(rig):
    p = physics(rig)
    s0 = CASES[1]
    coarse = p.simulate(s0, 1.0, 0.01)
    fine = p.simulate(s0, 1.0, 0.0005)
    assert coarse.bounces
    tb = coarse.bounces[0].t_s
    for t in [0.0, 0.0123, 0.2, tb - 0.002, tb + 1e-6, tb + 0.003, 0.7, coarse.t_s[-1]]:
        a, b = coarse.state_at(t), fine.state_at(t)
        assert np.abs(a.pos_m - b.pos_m).max() < 2e-5, t
        assert np.abs(a.vel_mps - b.vel_mps).max() < 5e-3, t
    assert coarse.state_at(tb + 1e-4).vel_mps[2] > 0 > coarse.state_at(tb - 1e-4).vel_mps[2]
    with pytest.raises(ValueError):
        coarse.state_at(coarse.t_s[-1] + 0.01)


def test_landing_search_scalar_and_vectorised_agree(rig):
    p = physics(rig)
    rng = np.random.default_rng(0)
    K = 50  # > VECTORISE_MIN: the array path; each column again alone: the float path
    pos = np.stack([rng.uniform(-0.5, 0.5, K), rng.uniform(2.9, 3.4, K),
                    rng.uniform(0.0, 0.5, K)])
    vel = np.stack([rng.uniform(-1, 1, K), rng.uniform(-10, -4, K), rng.uniform(-1, 3, K)])
    spin = rng.uniform(-300, 300, (3, K))
    xy, tl = p.land_many(pos, vel, spin, dt_s=0.002)
    for i in range(0, K, 7):
        xy1, tl1 = p.land_many(pos[:, i:i + 1], vel[:, i:i + 1], spin[:, i:i + 1], dt_s=0.002)
        np.testing.assert_allclose(xy1[:, 0], xy[:, i], atol=1e-9)
        assert tl1[0] == pytest.approx(tl[i], abs=1e-12)
    # the landing is where the full simulation first reaches the contact height (the same
    # flight moved 5 m to the side, where there is no table: the forces ignore position)
    s0 = state(pos[:, 0] + [5.0, 0, 0], vel[:, 0], spin[:, 0])
    tr = p.simulate(s0, 3.0, 0.001, y_stop_m=-10)
    zc = rig.table.z_surface_m + rig.ball.radius_m
    k = np.flatnonzero(tr.pos_m[:, 2] < zc)[0]
    assert tr.t_s[k - 1] <= tl[0] <= tr.t_s[k]
    np.testing.assert_allclose(tr.state_at(tl[0]).pos_m[:2], xy[:, 0] + [5.0, 0], atol=1e-6)


RECORDED = Path(__file__).resolve().parents[4] / "shared" / "data" / "launcher_tracks.csv"


def _fit_flight(p: BallPhysics, t: np.ndarray, xyz: np.ndarray):
    """Least-squares launch state and spin that make the model fly through the samples."""
    def resid(q):
        tr = p.simulate(state(q[0:3], q[3:6], q[6:9]), t[-1] + 1e-9, 0.001, y_stop_m=-10)
        return (np.array([tr.state_at(ti).pos_m for ti in t]) - xyz).ravel()
    q0 = np.r_[xyz[0], (xyz[3] - xyz[0]) / (t[3] - t[0]), np.zeros(3)]
    r = least_squares(resid, q0, x_scale=np.r_[[0.01] * 3, [0.1] * 3, [50.0] * 3],
                      max_nfev=40)
    return float(np.sqrt(np.mean(r.fun**2))), r.x[6:9]


@pytest.mark.skipif(
    not RECORDED.is_file(),
    reason=("needs the recorded tracks ../shared/data/launcher_tracks.csv beside the checkout"
            " (CI and the project machines have them)"))
def test_the_model_reproduces_measured_flights(rig):
    """Pre-bounce parts of recorded launcher shots: with a fitted launch state and spin the
    default physics passes within a few mm of the tracker's samples (its noise level); the
    same fit without drag misses by centimetres. The recording's topspin and backspin shots
    come out with opposite spin about X (topspin for a -Y ball is +X)."""
    tracks = read_tracks(RECORDED)
    p = physics(rig)
    no_drag = physics(rig, drag_coefficient=0.0)
    spins = []
    for idx in (0, 9):
        tr = tracks[idx]
        n = int(np.argmin(tr.xyz_m[:, 2])) - 1   # samples before the bounce
        t, xyz = tr.t_s[:n] - tr.t_s[0], tr.xyz_m[:n]
        rms, w = _fit_flight(p, t, xyz)
        assert rms < 5e-3, (idx, rms)
        spins.append(w[0])
        if idx == 0:
            assert _fit_flight(no_drag, t, xyz)[0] > 2 * rms
    assert spins[0] * spins[1] < 0
    assert min(abs(w) for w in spins) > 2 * math.pi * 5
