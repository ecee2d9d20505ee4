"""The seed's Kalman filter + discrete predictor: analytic impacts, bounce, gating, P."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from predict_helpers import (
    Z_TABLE,
    analytic_crossing,
    bounced_path,
    elastic_bounce_crossing,
    feed,
    parabola,
)

from core.frames import BallObservation
from core.predict.kalman import KalmanPredictor

RATE = 50.0


def _times(n, t0=0.0):
    return t0 + np.arange(n) / RATE


def test_noiseless_parabola_gives_analytic_impact(rig, shot):
    p0, v0 = shot
    ts = _times(15)
    imps = feed(KalmanPredictor(rig), ts, parabola(p0, v0, ts))
    t, x, z = analytic_crossing(p0, v0)
    imp = imps[-1]
    assert imp is not None and not imp.bounces
    # noiseless: the filter holds the exact state; the discrete predictor is exact for
    # the drag-free model (gravity term included per step) up to the linear interpolation
    assert abs(imp.t_s - t) < 1e-6
    assert abs(imp.x_m - x) < 1e-6
    assert abs(imp.z_m - z) < 2e-3


def test_first_prediction_needs_min_measurements(rig, shot):
    p0, v0 = shot
    ts = _times(4)
    imps = feed(KalmanPredictor(rig), ts, parabola(p0, v0, ts))
    n = rig.predictor.min_measurements
    assert all(i is None for i in imps[: n - 1]) and imps[n - 1] is not None


def test_bounce_matches_analytic_within_one_step(rig, bounce_shot):
    p0, v0 = bounce_shot
    ts = _times(12)  # all before the bounce (t_b ~ 0.38 s)
    kp = KalmanPredictor(rig)
    imp = feed(kp, ts, parabola(p0, v0, ts))[-1]
    t, x, z, tb = elastic_bounce_crossing(p0, v0)
    assert len(imp.bounces) == 1
    assert abs(imp.bounces[0][0] - tb) <= rig.predictor.kalman.predict_step_s + 1e-9
    # the seed's clamp loses at most |vz| * step of height at the bounce
    vz_b = abs(v0[2] - 9.81 * tb)
    assert abs(imp.z_m - z) <= vz_b * rig.predictor.kalman.predict_step_s + 1e-3
    assert abs(imp.x_m - x) < 1e-6 and abs(imp.t_s - t) < 1e-6


def test_observed_bounce_flips_z_velocity(rig, bounce_shot):
    p0, v0 = bounce_shot
    ts = _times(21)  # through the bounce at ~0.38 s
    kp = KalmanPredictor(rig)
    feed(kp, ts, bounced_path(p0, v0, ts))
    assert kp._kf[2].x[1, 0] > 0  # moving up after the bounce


def _occluded(xyz, k=1.4):
    """An occlusion outlier: m00 too small -> camera-frame vector scaled by k."""
    lens = np.array([0.0, 0.0, 0.12])
    return lens + (xyz - lens) * k


def test_outlier_gating_matters(rig, shot):
    p0, v0 = shot
    ts = _times(14)
    pts = parabola(p0, v0, ts)
    ref = feed(KalmanPredictor(rig), ts, pts)[-1]
    bad = pts.copy()
    bad[-2] = _occluded(bad[-2])
    on = KalmanPredictor(rig)
    imp_on = feed(on, ts, bad)[-1]
    cfg_off = rig.model_copy(deep=True)
    cfg_off.predictor.gate_enabled = False
    imp_off = feed(KalmanPredictor(cfg_off), ts, bad)[-1]
    d_on = np.hypot(imp_on.x_m - ref.x_m, imp_on.z_m - ref.z_m)
    d_off = np.hypot(imp_off.x_m - ref.x_m, imp_off.z_m - ref.z_m)
    assert on.rejected == 1
    assert d_on < 0.02
    assert d_off > 0.02 and d_off > 5 * d_on


def test_consecutive_rejections_reinitialise(rig, shot):
    p0, v0 = shot
    ts = _times(20)
    pts = parabola(p0, v0, ts)
    pts[10:] += np.array([0.0, -0.8, 0.5])  # a different ball from frame 10 on
    kp = KalmanPredictor(rig)
    feed(kp, ts, pts)
    assert kp.n_reinit == 1
    assert kp.rejected == rig.predictor.max_consecutive_rejections


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), sigma=st.floats(0.001, 0.2),
       vz=st.floats(-2.0, 4.0), n=st.integers(3, 30))
def test_covariance_stays_symmetric_positive_definite(seed, sigma, vz, n):
    from core.config import RigConfig

    rng = np.random.default_rng(seed)
    ts = _times(n)
    pts = parabola(np.array([0.0, 2.8, 0.2]), np.array([0.2, -6.0, vz]), ts)
    pts += rng.normal(0.0, sigma, pts.shape)
    kp = KalmanPredictor(RigConfig())
    feed(kp, ts, pts)
    for kf in kp._kf or []:  # None right after a re-initialisation
        p = kf.P
        assert np.allclose(p, p.T, atol=1e-12)
        assert np.all(np.linalg.eigvalsh(p) > 0)
    imp = kp.impact
    if imp is not None:
        assert np.all(np.linalg.eigvalsh(imp.covariance) > 0)


# SPEC section 4: measurement variance 2.5e-3 m^2, model variances 2.5e-3 (position) and
# 0.25 (velocity) per camera interval. The seed's values as literals, not the config's.
SEED_R_M2 = 2.5e-3
SEED_Q = np.diag([2.5e-3, 0.25])


def test_the_filter_runs_the_seed_variances_to_the_analytic_steady_state_gain(rig):
    from scipy.linalg import solve_discrete_are

    dt = 1.0 / RATE
    f = np.array([[1.0, dt], [0.0, 1.0]])
    h = np.array([[1.0, 0.0]])
    # steady-state prior covariance (Riccati equation) and the Kalman gain it gives
    p = solve_discrete_are(f.T, h.T, SEED_Q, np.array([[SEED_R_M2]]))
    gain = (p @ h.T / (h @ p @ h.T + SEED_R_M2)).ravel()
    # a slow, high shot: 30 frames (0.58 s) without a bounce or a crossing; the gain
    # converges from the two-point start to 2e-4 of the steady state
    ts = _times(30)
    kp = KalmanPredictor(rig)
    feed(kp, ts, parabola(np.array([0.1, 3.0, 0.3]), np.array([0.2, -1.0, 4.0]), ts))
    assert kp.rejected == 0 and kp.n_reinit == 0
    for kf in kp._kf:  # X, Y and Z alike
        assert kf.R.shape == (1, 1) and kf.R[0, 0] == pytest.approx(SEED_R_M2, rel=1e-12)
        assert kf.K.ravel() == pytest.approx(gain, rel=1e-3)
        assert kf.P_prior == pytest.approx(p, rel=1e-3)


def test_the_eq18_detector_flips_the_velocity_when_the_model_misses_the_bounce(rig):
    """The table 6 cm above the calibrated one (inside the detector's band): the filter's
    own prediction never goes below Z_table, so its clamp does not fire; only the seed's
    detector on the raw heights (eq. 18) sees the bounce and flips z'."""
    p0, v0 = np.array([0.1, 3.5, 0.2]), np.array([0.3, -6.0, 1.0])
    z_real = Z_TABLE + 0.06
    *_, tb = elastic_bounce_crossing(p0, v0, z_table=z_real)
    ts = _times(24)  # the bounce at ~0.358 s, the crossing of Y = 0 at 0.583 s
    pts = bounced_path(p0, v0, ts, z_table=z_real)
    kp = KalmanPredictor(rig)
    after = []
    for t, p in zip(ts, pts, strict=True):
        imp = kp.update(BallObservation(float(t), p, 0.01))
        if t > tb + 1.5 / RATE:  # from the third image that shows the rebound
            after.append((kp._kf[2].x[1, 0], imp))
    assert kp.bounces_seen == 1 and kp.rejected == 0
    assert len(after) == 4
    for vz, imp in after:
        assert vz > 0  # rising after the bounce, as the ball is
        assert imp is not None and imp.bounces == ()  # no second bounce before Y = 0
