"""The seed's polynomial fit + continuous predictor: analytic impacts and bounces, gating."""

from __future__ import annotations

import numpy as np
from predict_helpers import (
    Z_TABLE,
    analytic_crossing,
    bounced_path,
    elastic_bounce_crossing,
    feed,
    parabola,
)

from core.predict.polyfit import PolyPredictor

RATE = 50.0


def _times(n):
    return np.arange(n) / RATE


def test_noiseless_parabola_gives_analytic_impact(rig, shot):
    p0, v0 = shot
    ts = _times(15)
    imp = feed(PolyPredictor(rig), ts, parabola(p0, v0, ts))[-1]
    t, x, z = analytic_crossing(p0, v0)
    assert not imp.bounces
    assert abs(imp.t_s - t) < 1e-9 and abs(imp.x_m - x) < 1e-9 and abs(imp.z_m - z) < 1e-9


def test_predicted_bounce_is_the_analytic_elastic_bounce(rig, bounce_shot):
    p0, v0 = bounce_shot
    ts = _times(12)  # before the bounce
    imp = feed(PolyPredictor(rig), ts, parabola(p0, v0, ts))[-1]
    t, x, z, tb = elastic_bounce_crossing(p0, v0)
    assert len(imp.bounces) == 1
    assert abs(imp.bounces[0][0] - tb) < 1e-9 and imp.bounces[0][3] == Z_TABLE
    assert abs(imp.z_m - z) < 1e-9 and abs(imp.x_m - x) < 1e-9 and abs(imp.t_s - t) < 1e-9
    assert imp.z_m >= Z_TABLE


def test_observed_bounce_starts_a_new_z_fit(rig, bounce_shot):
    # an inelastic bounce (e = 0.8): once three post-bounce points exist, the new Z fit
    # follows the real rebound, not the seed's elastic prediction
    p0, v0 = bounce_shot
    ts = _times(21)  # bounce at ~0.381 s = frame 19.03
    pts = bounced_path(p0, v0, ts, e=0.8)
    pp = PolyPredictor(rig)
    feed(pp, ts, pts)
    assert pp.bounces_seen == 1
    assert pp._seg in (19, 20)
    # fewer than three post-bounce points: the pre-bounce parabola (elastic) still stands
    _, _, z_elastic, _ = elastic_bounce_crossing(p0, v0)
    assert abs(pp.impact.z_m - z_elastic) < 1e-9


def test_the_first_point_after_the_bounce_stays_out_of_the_pre_bounce_fit(rig):
    """The detector fires on three points around the bounce; here the lowest of them, the
    middle one, is already after it (bounce at 0.2906 s, samples at 0.28, 0.30, 0.32 s). It
    starts the new segment: the pre-bounce parabola that stands in until the new one has
    three points is the exact one, and the predicted impact is the analytic one from the
    frame of the detection on (it was 12.6 mm low for three frames)."""
    p0, v0 = np.array([0.0, 3.0, 0.3]), np.array([-0.3, -8.0, 0.0])
    ts = _times(19)
    pts = bounced_path(p0, v0, ts)
    t_star, x_star, _, tb = elastic_bounce_crossing(p0, v0)
    assert ts[14] < tb < ts[15]
    pp = PolyPredictor(rig)
    imps = feed(pp, ts, pts)
    assert pp.bounces_seen == 1 and pp._seg == 15
    # (the crossing's z from the observed rebound: the same elastic one here)
    z_star = bounced_path(p0, v0, [t_star])[0, 2]
    for imp in imps[16:]:  # detected at the 17th point (0.32 s)
        assert abs(imp.z_m - z_star) < 1e-6 and abs(imp.x_m - x_star) < 1e-9
        assert abs(imp.t_s - t_star) < 1e-9


def test_new_z_fit_matches_inelastic_rebound(rig):
    p0, v0 = np.array([0.0, 3.0, 0.2]), np.array([0.0, -5.0, 0.5])
    ts = _times(29)
    pts = bounced_path(p0, v0, ts, e=0.8)
    pp = PolyPredictor(rig)
    feed(pp, ts, pts)
    t, _, z, tb = elastic_bounce_crossing(p0, v0, e=0.8)
    assert ts[-1] - tb > 3 / RATE  # >= 3 post-bounce points
    assert pp.bounces_seen == 1
    assert abs(pp.impact.z_m - z) < 1e-6 and abs(pp.impact.t_s - t) < 1e-9


def test_outlier_gating_matters(rig, shot):
    p0, v0 = shot
    ts = _times(14)
    pts = parabola(p0, v0, ts)
    ref = feed(PolyPredictor(rig), ts, pts)[-1]
    bad = pts.copy()
    lens = np.array([0.0, 0.0, 0.12])
    bad[-2] = lens + (bad[-2] - lens) * 1.4  # occlusion: the ball looks 40 % farther away
    on = PolyPredictor(rig)
    imp_on = feed(on, ts, bad)[-1]
    cfg_off = rig.model_copy(deep=True)
    cfg_off.predictor.gate_enabled = False
    imp_off = feed(PolyPredictor(cfg_off), ts, bad)[-1]
    d_on = np.hypot(imp_on.x_m - ref.x_m, imp_on.z_m - ref.z_m)
    d_off = np.hypot(imp_off.x_m - ref.x_m, imp_off.z_m - ref.z_m)
    assert on.rejected == 1 and d_on < 0.02
    assert d_off > 0.02 and d_off > 5 * d_on


def test_ball_moving_away_gives_no_impact(rig):
    ts = _times(6)
    pts = parabola(np.array([0.0, 1.0, 0.2]), np.array([0.0, 4.0, 1.0]), ts)
    assert feed(PolyPredictor(rig), ts, pts)[-1] is None
