"""The drag- and spin-aware EKF: beats the seed's predictors on drag + spin flights, never
reads the simulator's coefficients, stays sane on the recorded tracks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from predict_helpers import feed

from core.config import RigConfig
from core.io.tracks import read_tracks
from core.predict.base import make_predictor
from core.predict.bounce_learning import table_priors
from core.predict.ekf import EkfPredictor
from core.predict.offline import NOISELESS, NoiseModel, error_at, evaluate_on_track
from core.sim.ball import BallPhysics, BallState
from core.sim.launcher import shot_track

RECORDED = Path(__file__).resolve().parents[4] / "shared" / "data" / "launcher_tracks.csv"

# (position, velocity, spin rad/s): topspin, backspin, sidespin, fast top/side, lob, no spin
SHOTS = [
    ((0.2, 3.1, 0.15), (-0.1, -7.5, 1.2), (250, 0, 0)),
    ((-0.2, 3.1, 0.10), (0.2, -6.0, 2.2), (-200, 0, 0)),
    ((0.0, 3.1, 0.12), (-0.4, -6.5, 1.5), (60, 0, 300)),
    ((0.3, 3.1, 0.2), (-0.4, -9.0, 1.0), (300, 0, -100)),
    ((-0.3, 3.1, 0.2), (0.3, -5.0, 2.0), (-100, 0, 150)),
    ((0.1, 3.1, 0.1), (0.0, -8.0, 0.8), (0, 0, 0)),
]


@pytest.fixture(scope="module")
def sim_tracks():
    """Ground truth from the simulator's physics (drag, Magnus, bounce with friction)."""
    cfg = RigConfig()
    phys = BallPhysics(cfg.sim.ball, cfg.ball, cfg.table)
    out = []
    for i, (p, v, w) in enumerate(SHOTS):
        tr = phys.simulate(BallState(0.0, np.array(p), np.array(v), np.array(w)), 3.0, 0.005)
        out.append(shot_track(i, tr))
    assert all(t.crossing() is not None for t in out)
    return out


def _errors_at(tracks, mode, cfg, tau=0.2, seed=3):
    pred = make_predictor(mode, cfg)
    errs = []
    for tr in tracks:
        r = evaluate_on_track(tr, pred, cfg, noise=NoiseModel(outlier_rate=0.0), seed=seed)
        e = error_at(r.records, tau)
        assert e is not None
        errs.append(e)
    return errs


def test_ekf_beats_kalman_and_poly_200ms_before_impact(rig, sim_tracks):
    med = {m: float(np.median([e.error_xz_m for e in _errors_at(sim_tracks, m, rig)]))
           for m in ("kalman", "poly", "ekf")}
    assert med["ekf"] < 0.05
    assert med["ekf"] < 0.5 * med["kalman"] and med["ekf"] < 0.5 * med["poly"]
    t_ekf = np.median([abs(e.error_t_s) for e in _errors_at(sim_tracks, "ekf", rig)])
    t_kal = np.median([abs(e.error_t_s) for e in _errors_at(sim_tracks, "kalman", rig)])
    assert t_ekf < 0.5 * t_kal  # drag makes the seed's constant-velocity Y late


def test_ekf_never_reads_the_simulator_coefficients(rig, sim_tracks):
    other = rig.model_copy(deep=True)
    other.sim.ball.drag_coefficient = 0.1
    other.sim.ball.lift_coefficient = 2.0
    other.sim.ball.restitution = 0.5
    other.sim.ball.friction = 0.9
    a = _errors_at(sim_tracks[:2], "ekf", rig)
    b = _errors_at(sim_tracks[:2], "ekf", other)
    assert [e.error_xz_m for e in a] == [e.error_xz_m for e in b]


def test_drag_estimate_stays_within_its_bounds(rig, sim_tracks):
    ek = EkfPredictor(rig)
    evaluate_on_track(sim_tracks[5], ek, rig, noise=NoiseModel(outlier_rate=0.0), seed=1)
    cd = ek.drag_coefficient()
    e = rig.predictor.ekf
    assert e.drag_coefficient_min <= cd <= e.drag_coefficient_max


def test_outlier_moves_the_impact_less_than_2cm_with_gating(rig, sim_tracks):
    tr = sim_tracks[0]
    cross = tr.crossing()
    lens = np.asarray(rig.calibration.lens_offset_m)

    def occlude(k, t, xyz):  # one image ~0.27 s before impact: the ball looks 40 % farther
        return lens + (xyz - lens) * 1.4 if 0.26 < cross.t_s - t <= 0.28 else xyz

    def run(cfg, hook):
        ek = EkfPredictor(cfg)
        r = evaluate_on_track(tr, ek, cfg, rate_hz=50.0, noise=NOISELESS, seed=5,
                              obs_hook=hook)
        return error_at(r.records, 0.2), ek.rejected

    ref, _ = run(rig, None)
    on, rejected = run(rig, occlude)
    off_cfg = rig.model_copy(deep=True)
    off_cfg.predictor.gate_enabled = False
    off, _ = run(off_cfg, occlude)
    d_on = np.hypot(on.error_x_m - ref.error_x_m, on.error_z_m - ref.error_z_m)
    d_off = np.hypot(off.error_x_m - ref.error_x_m, off.error_z_m - ref.error_z_m)
    assert rejected == 1 and d_on < 0.02
    assert d_off > 0.02 and d_off > 5 * d_on


@pytest.mark.skipif(
    not RECORDED.is_file(),
    reason=("needs the recorded tracks ../shared/data/launcher_tracks.csv beside the checkout"
            " (CI and the project machines have them)"))
def test_ekf_does_not_blow_up_on_recorded_tracks(rig):
    tracks = read_tracks(RECORDED)
    ek = EkfPredictor(rig)
    worst = 0.0
    for tr in tracks:
        r = evaluate_on_track(tr, ek, rig, noise=NoiseModel(), seed=2)
        assert r.records, f"track {tr.track_id}: no prediction"
        for rec in r.records:
            assert np.isfinite([rec.error_x_m, rec.error_z_m, rec.error_t_s]).all()
        e = error_at(r.records, 0.2)
        worst = max(worst, e.error_xz_m)
        x = ek.state()
        assert np.all(np.isfinite(x)) and np.all(np.linalg.eigvalsh(ek._ekf.P) > 0)
    assert worst < 0.15


def test_predicted_path_runs_to_the_impact_plane(rig, sim_tracks):
    ek = EkfPredictor(rig)
    tr = sim_tracks[0]
    ts = np.arange(0.0, 0.3, 0.02)
    feed(ek, ts, [tr.position_at(t) for t in ts], sigma=0.02)
    path = ek.predicted_path(20)
    assert len(path) == 20
    assert np.allclose(path[0], ek.state()[0:3], atol=1e-6)
    assert abs(path[-1][1]) < 0.02 and abs(path[-1][0] - ek.impact.x_m) < 0.02


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), rel=st.floats(0.002, 0.08), vz=st.floats(-1.0, 3.0),
       wx=st.floats(-300, 300), n=st.integers(3, 40))
@example(seed=54, rel=0.002, vz=-1.0, wx=0.0, n=10)  # a rolling-contact bounce (found by CI)
def test_covariance_stays_symmetric_positive_definite(seed, rel, vz, wx, n):
    cfg = RigConfig()
    phys = BallPhysics(cfg.sim.ball, cfg.ball, cfg.table)
    tr = phys.simulate(BallState(0.0, np.array([0.0, 3.0, 0.15]), np.array([0.2, -6.5, vz]),
                                 np.array([wx, 0.0, 0.0])), 1.0, 0.02)
    ek = EkfPredictor(cfg)
    rng = np.random.default_rng(seed)
    for t, p in list(zip(tr.t_s, tr.pos_m, strict=True))[:n]:
        y = max(p[1], 0.2)
        feed(ek, [t], [p + rng.normal(0.0, rel * y, 3)], sigma=max(0.003, rel * y))
        if ek._ekf is not None:
            pm = ek._ekf.P
            assert np.allclose(pm, pm.T, atol=1e-12)
            assert np.all(np.linalg.eigvalsh(pm) > 0)
    if ek.impact is not None:
        assert np.all(np.linalg.eigvalsh(ek.impact.covariance) >= 0)


def test_bounce_jacobian_couples_rebound_velocity_to_spin(rig):
    from core.predict.ekf import BallModel

    m = BallModel(rig, -0.13)
    m.friction = 0.9  # force the rolling regime: v_y' = v_y - 2/5 (v_y + r w_x)
    v, s = (0.0, -1.0, -3.0), (0.05, 0.0, 0.0)
    jac = m.bounce_jacobian(v, s)
    # d v_y' / d s_x = -2/5 r / k_l ;  d v_z' / d v_z = -e
    assert jac[1, 3] == pytest.approx(-0.4 * m.radius_m / m.k_lift, rel=1e-4)
    assert jac[2, 2] == pytest.approx(-m.restitution, rel=1e-6)
    assert jac[1, 1] == pytest.approx(0.6, rel=1e-4)


def test_restitution_is_learned_from_observed_rebounds(rig):
    """Balls that bounce with e = 0.82 (inside the literature bounds, far from the 0.90
    prior): after a few observed rebounds the model's restitution moves toward it."""
    from core.config import BallPhysicsConfig

    truth = BallPhysicsConfig(restitution=0.82, friction=0.2)
    phys = BallPhysics(truth, rig.ball, rig.table)
    ek = EkfPredictor(rig)
    e0 = ek.bounce_parameters()[0]
    for i, vz in enumerate(np.linspace(-1.0, 0.5, 8)):
        tr = phys.simulate(BallState(0.0, np.array([0.05 * i, 3.0, 0.2]),
                                     np.array([0.0, -4.5, vz]), np.zeros(3)), 2.0, 0.005)
        evaluate_on_track(shot_track(i, tr), ek, rig, noise=NOISELESS, seed=i)
    e, _mu, n = ek.bounce_parameters()
    assert n >= 4
    assert e < e0 - 0.03 and abs(e - 0.82) < abs(e0 - 0.82)
    assert rig.predictor.ekf.restitution_min <= e <= rig.predictor.ekf.restitution_max


def test_the_rebounds_restitution_is_read_without_bias_on_exact_observations(rig):
    """Noiseless images of shots bouncing with e = 0.84, mu = 0.25 (some with side spin):
    each rebound's own e and mu (not the prior-weighted estimate) come out within 0.006 and
    0.01. Before the learner took the contact time from the rebound and the drag's change
    along it, e read 0.826 here (0.829 with the contact time alone)."""
    from core.config import BallPhysicsConfig
    from core.predict.bounce_learning import BounceLearning

    phys = BallPhysics(BallPhysicsConfig(restitution=0.84, friction=0.25), rig.ball, rig.table)
    learning = BounceLearning()
    ek = EkfPredictor(rig, learning=learning)
    for i, vz in enumerate(np.linspace(-1.0, 0.5, 8)):
        tr = phys.simulate(BallState(0.0, np.array([0.05 * i, 3.0, 0.2]),
                                     np.array([0.0, -4.5, vz]),
                                     np.array([30.0 * (i % 3 - 1), 0.0, 0.0])), 2.0, 0.005)
        evaluate_on_track(shot_track(i, tr), ek, rig, noise=NOISELESS, seed=i)
    obs = learning.summary()
    assert obs.rebounds >= 8
    assert obs.restitution_median == pytest.approx(0.84, abs=0.006)
    assert obs.friction == pytest.approx(0.25, abs=0.01)


def test_contacts_that_ended_rolling_leave_the_learned_friction_at_the_tables(rig):
    """Noiseless shots on a table of mu = 0.25, most with topspin enough to end their contact
    rolling (they read 2/5 |v_c| / J_n < mu), the rest slipping throughout. The EKF cannot
    tell which from its spin estimate; the learner's mixture still finds the table's mu
    (the readings' mean is ~0.12, their median ~0.08). Before, a spin test passed 11 of the
    15 rebounds, 7 of them rolled: their median read 0.080 and the in-flight estimate (their
    mean with the prior) 0.149."""
    import statistics

    from core.config import BallPhysicsConfig
    from core.predict.bounce_learning import BounceLearning

    phys = BallPhysics(BallPhysicsConfig(restitution=0.84, friction=0.25), rig.ball, rig.table)
    learning = BounceLearning()
    ek = EkfPredictor(rig, learning=learning)
    spins = [200.0, -60.0, 150.0, 0.0, 250.0, -30.0, 180.0, 30.0, 220.0, -90.0, 160.0, 60.0]
    for i, (wx, vz) in enumerate(zip(spins, np.linspace(-1.0, 0.5, len(spins)), strict=True)):
        tr = phys.simulate(BallState(0.0, np.array([0.04 * (i % 5) - 0.08, 3.0, 0.2]),
                                     np.array([0.0, -4.5, vz]), np.array([wx, 0.0, 0.0])),
                           2.0, 0.005)
        evaluate_on_track(shot_track(i, tr), ek, rig, noise=NOISELESS, seed=i)
    readings = list(learning.mu_obs)
    assert len(readings) >= 12
    assert sum(x < 0.2 for x in readings) >= len(readings) // 2  # most ended rolling
    assert statistics.mean(readings) < 0.2
    obs = learning.summary()
    assert obs.friction == pytest.approx(0.25, abs=0.01)
    assert 3 <= obs.slipping <= 6
    e = table_priors(rig)
    w0 = e.bounce_prior_weight  # the prior counted w0 times against ~4 contacts
    fit = learning.friction_fit()
    assert ek.bounce_parameters()[1] == pytest.approx(
        (w0 * e.friction_prior + fit.slipping * fit.mu) / (w0 + fit.slipping))


@pytest.mark.parametrize("v_up, delta", [(2.5, 0.005), (1.2, -0.008), (3.5, 0.0)])
def test_the_contact_time_error_from_the_rebounds_fitted_line(v_up, delta):
    """A rebound that left the table delta before the filter's bounce time, fitted about
    that time: its line's height there and its slope give delta back."""
    from core.predict.ekf import _contact_time_error

    a = -9.9
    height = v_up * delta + 0.5 * a * delta * delta
    slope = v_up + a * delta
    assert _contact_time_error(height, slope, a) == pytest.approx(delta, abs=1e-12)


def test_no_contact_time_from_a_line_that_is_no_rebound():
    from core.predict.ekf import _contact_time_error

    assert _contact_time_error(-0.05, 0.5, -9.8) is None  # no real root
    assert _contact_time_error(0.0, 0.05, -9.8) is None   # hardly leaves the table
    assert _contact_time_error(0.2, 2.5, -9.8) is None    # 80 ms off: not this bounce


def test_a_new_filter_starts_from_the_shared_learning(rig):
    """The rebounds belong to the table: an EKF built on a session's BounceLearning starts
    from its estimate, and what one filter learns the next one built on it uses."""
    from core.config import BallPhysicsConfig
    from core.predict.bounce_learning import BounceLearning

    shared = BounceLearning()
    shared.add(0.84, 0.28)
    first = EkfPredictor(rig, learning=shared)
    assert first.bounce_parameters() == (*shared.estimate(table_priors(rig)), 1)
    assert first.bounce_parameters()[0] < table_priors(rig).restitution_prior
    truth = BallPhysicsConfig(restitution=0.82, friction=0.2)
    phys = BallPhysics(truth, rig.ball, rig.table)
    for i, vz in enumerate(np.linspace(-1.0, 0.5, 4)):
        tr = phys.simulate(BallState(0.0, np.array([0.05 * i, 3.0, 0.2]),
                                     np.array([0.0, -4.5, vz]), np.zeros(3)), 2.0, 0.005)
        evaluate_on_track(shot_track(i, tr), first, rig, noise=NOISELESS, seed=i)
    assert shared.n_rebounds > 1
    second = EkfPredictor(rig, learning=shared)
    assert second.bounce_parameters() == first.bounce_parameters()
    assert EkfPredictor(rig).bounce_parameters()[2] == 0  # without one: its own, empty


def test_learning_can_be_switched_off(rig, sim_tracks):
    cfg = rig.model_copy(deep=True)
    cfg.predictor.ekf.learn_bounce = False
    ek = EkfPredictor(cfg)
    for tr in sim_tracks:
        evaluate_on_track(tr, ek, cfg, noise=NOISELESS, seed=1)
    assert ek.bounce_parameters()[:2] == (table_priors(cfg).restitution_prior,
                                          table_priors(cfg).friction_prior)


@pytest.mark.parametrize("init_points", [2, 3])
def test_first_prediction_after_ekf_min_measurements(rig, shot, init_points):
    """The EKF starts from a fit through predictor.ekf.init_points observations, so it
    predicts after max(init_points, predictor.ekf.min_measurements) accepted observations
    (not the seed predictors' predictor.min_measurements)."""
    from predict_helpers import parabola

    p0, v0 = shot
    ts = np.arange(5) / 50.0
    rig.predictor.ekf.init_points = init_points
    for n in (2, 4):
        rig.predictor.ekf.min_measurements = n
        first = max(n, init_points)
        imps = feed(EkfPredictor(rig), ts, parabola(p0, v0, ts))
        assert all(i is None for i in imps[: first - 1]) and imps[first - 1] is not None


def _ray_obs(t, xyz, rel=0.02):
    """An observation from a lens at the origin with sigma_Y = rel * Y along its ray."""
    from core.predict.measurements import RayObservation

    xyz = np.asarray(xyz, dtype=np.float64)
    return RayObservation(t_capture_s=float(t), xyz_robot=xyz, sigma_m=rel * float(xyz[1]),
                          lens_xyz_robot=np.zeros(3))


def test_two_point_start_is_the_chord_with_its_covariance(rig):
    """Two observations: the start is the newest point, and the velocity's covariance is
    (R_1 + R_2) / dt^2, the two-point start's."""
    from core.predict.measurements import measurement_cov

    ek = EkfPredictor(rig)
    o1, o2 = _ray_obs(0.0, [0.1, 3.0, 0.2]), _ray_obs(0.02, [0.09, 2.86, 0.21])
    theta, cov = ek._start_fit([o1, o2])
    assert np.allclose(theta[0:3], o2.xyz_robot, atol=1e-9)
    want = (measurement_cov(o1, rig) + measurement_cov(o2, rig)) / 0.02 ** 2
    assert np.allclose(cov[3:6, 3:6], want, rtol=1e-6)


def test_start_fit_recovers_a_drag_flight(rig):
    """Noiseless points of a flight with the prior's drag (no spin): the fitted velocity at
    the newest point is the flight's own, drag included."""
    cfg = rig.model_copy(deep=True)
    cfg.sim.ball.drag_coefficient = cfg.predictor.ekf.drag_coefficient_prior
    cfg.sim.ball.lift_coefficient = 0.0
    phys = BallPhysics(cfg.sim.ball, cfg.ball, cfg.table)
    tr = phys.simulate(BallState(0.0, np.array([0.2, 3.2, 0.2]), np.array([-0.3, -9.0, 1.5]),
                                 np.zeros(3)), 0.1, 0.02)
    ek = EkfPredictor(cfg)
    obs = [_ray_obs(t, p, rel=1e-4) for t, p in zip(tr.t_s[:4], tr.pos_m[:4], strict=True)]
    theta, _cov = ek._start_fit(obs)
    assert np.allclose(theta[3:6], tr.vel_mps[3], atol=0.02)
    assert np.allclose(theta[0:3], tr.pos_m[3], atol=1e-3)


def test_a_three_point_start_halves_the_depth_noise_in_the_velocity(rig):
    """With 2 % depth noise at 3 m and 50 Hz images, the approach velocity from three points
    scatters about half as much as the two-point chord's (theory: 1 / 2)."""
    ek = EkfPredictor(rig)
    rng = np.random.default_rng(4)
    v = np.array([0.0, -8.0, 0.0])
    ts = np.array([0.0, 0.02, 0.04])
    err2, err3 = [], []
    for _ in range(300):
        pts = [np.array([0.0, 3.0, 0.2]) + v * t for t in ts]
        obs = [_ray_obs(t, p * (1 + rng.normal(0, 0.02)), rel=0.02)
               for t, p in zip(ts, pts, strict=True)]
        err2.append(ek._start_fit(obs[1:])[0][4] - v[1])
        err3.append(ek._start_fit(obs)[0][4] - v[1])
    ratio = np.std(err3) / np.std(err2)
    assert 0.35 < ratio < 0.65


def test_one_far_depth_does_not_turn_the_start_around(rig):
    """An incoming ball whose second image reads 8 % too far (4 sigma of the set's area; 12 %
    of such images are off by more than 3 %): a two-point start then rejects the next
    images and starts over (as on a rendered quick shot, where it cost the first 60 ms of
    predictions); a three-point start accepts them all and keeps the ball incoming."""
    v = np.array([0.3, -7.0, 0.5])
    ts = np.arange(6) * 0.02
    pts = [np.array([-0.3, 3.3, 0.1]) + v * t for t in ts]
    pts[1] = pts[1] * 1.08
    out = {}
    for n in (2, 3):
        cfg = rig.model_copy(deep=True)
        cfg.predictor.ekf.init_points = n
        ek = EkfPredictor(cfg)
        for t, p in zip(ts, pts, strict=True):
            ek.update(_ray_obs(t, p, rel=0.021))
        out[n] = (ek.rejected, ek.n_reinit, ek.state()[4])
    assert out[2][0] >= 2 and out[2][1] >= 1
    assert out[3][:2] == (0, 0) and out[3][2] < -6.0


def test_bounce_sensitivity_to_friction_vanishes_when_the_contact_rolls(rig):
    """The impact covariance takes the e, mu uncertainty through d(v', s')/d(e, mu): a
    contact that ends rolling does not depend on mu, one that slips moves v_t by
    (1 + e) |v_z| per unit mu; d v_z' / d e = -v_z."""
    from core.predict.ekf import BallModel

    m = BallModel(rig, -0.13)
    v_roll, v_slip = (0.0, -1.0, -3.0), (0.0, -6.0, -3.0)
    g_e, g_mu = m.bounce_sensitivity(v_roll, (0.0, 0.0, 0.0))
    assert np.allclose(g_mu, 0.0, atol=1e-9)
    assert g_e[2] == pytest.approx(3.0, rel=1e-6)
    _g_e, g_mu = m.bounce_sensitivity(v_slip, (0.0, 0.0, 0.0))
    assert g_mu[1] == pytest.approx((1 + m.restitution) * 3.0, rel=1e-4)
    assert g_mu[0] == pytest.approx(0.0, abs=1e-9)


def _path_obs(p0, v0, ts):
    from predict_helpers import parabola

    from core.frames import BallObservation

    return [BallObservation(float(t), p, 0.005) for t, p in zip(ts, parabola(p0, v0, ts),
                                                               strict=True)]


def test_a_ball_out_of_view_for_a_while_is_resumed(rig):
    """A lob above the camera's view: seen, gone for 0.5 s (> new_ball_gap_s), seen again
    where the filter expects it -- the EKF continues the same ball (its estimate is kept,
    the first reappearing observation already predicts); another ball there starts over."""
    p0, v0 = np.array([0.1, 3.0, 0.3]), np.array([0.2, -4.0, 3.5])
    seen = _path_obs(p0, v0, np.arange(8) / 50.0)
    back = _path_obs(p0, v0, 0.64 + np.arange(3) / 50.0)
    assert back[0].t_capture_s - seen[-1].t_capture_s > rig.predictor.new_ball_gap_s
    ek = EkfPredictor(rig)
    for o in seen:
        ek.update(o)
    n0 = ek._n_accepted
    assert ek.update(back[0]) is not None and ek._n_accepted == n0 + 1
    # the loop declares a new ball (reset) on its own gap rule: the same ball is resumed too
    ek2 = EkfPredictor(rig)
    for o in seen:
        ek2.update(o)
    ek2.reset()
    assert ek2.update(back[0]) is not None and ek2._n_accepted == n0 + 1
    # a different ball at that time starts over (no prediction from one observation)
    ek3 = EkfPredictor(rig)
    for o in seen:
        ek3.update(o)
    other = _path_obs(np.array([-0.5, 2.8, 0.2]), np.array([0.0, -8.0, 1.0]), [0.64])[0]
    assert ek3.update(other) is None and ek3._n_accepted == 1
    # resume_gap_s = 0: the seed behaviour, every gap starts over
    cfg = rig.model_copy(deep=True)
    cfg.predictor.ekf.resume_gap_s = 0.0
    ek4 = EkfPredictor(cfg)
    for o in seen:
        ek4.update(o)
    assert ek4.update(back[0]) is None and ek4._n_accepted == 1


def test_a_ball_bouncing_out_on_the_table_ends_the_integration(rig, shot):
    """A state at table height with a dying vertical speed bounces ever lower (each rebound
    shorter than a step): the impact integration must give up instead of never advancing."""
    from core.predict.ekf import MAX_BOUNCES

    p0, v0 = shot
    ts = np.arange(4) / 50.0
    ek = EkfPredictor(rig)
    feed(ek, ts, np.array([p0 + v0 * t for t in ts]))
    x = ek.state()
    x[0:3] = (0.0, 1.5, ek._model.z_table_m + 1e-4)
    x[3:6] = (0.0, -0.5, -0.05)
    x[7:10] = 0.0
    ek._ekf.x = x.reshape(10, 1)
    res = ek._integrate()
    assert res is None or len(res[3]) <= MAX_BOUNCES


@pytest.mark.parametrize("gap_s", [0.3, 0.6, 1.0])
def test_a_resume_after_a_long_gap_is_propagated_in_steps(gap_s):
    """A ball out of sight for up to resume_gap_s (a lob above the camera's view) was
    integrated in one RK4 step with one second-order transition: 4-20 cm off at 1 s. Now
    in integrate_step_s steps: the prior is where a fine integration of the same model
    puts it, and its covariance stays symmetric positive definite."""
    from core.predict.ekf import _rk4

    pred = EkfPredictor(RigConfig())
    kd = pred._kd0
    x = np.array([0.0, 2.8, 0.3, 0.5, -6.0, 3.0, kd, 0.0, 0.0, 0.0])
    p_cov = np.diag([1e-4] * 3 + [1e-2] * 3 + [1e-2 * kd ** 2] + [1.0] * 3)
    xn, pn, _ = pred._propagate(x, p_cov, gap_s, "off")
    pos, vel = tuple(x[0:3]), tuple(x[3:6])
    for _ in range(2000):
        pos, vel = _rk4(pos, vel, gap_s / 2000, kd, (0.0, 0.0, 0.0))
    assert np.abs(xn[0:3] - np.asarray(pos)).max() < 0.002
    assert np.abs(xn[3:6] - np.asarray(vel)).max() < 0.01
    assert np.allclose(pn, pn.T) and np.linalg.eigvalsh(pn).min() > 0
