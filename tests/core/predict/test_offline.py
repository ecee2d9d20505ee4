"""Predictor-only evaluation: scoring, noise model, mode comparison."""

from __future__ import annotations

import numpy as np
from predict_helpers import analytic_crossing, make_track

from core.predict.base import make_predictor
from core.predict.offline import (
    NOISELESS,
    NoiseModel,
    PredictionRecord,
    compare,
    error_at,
    evaluate_on_track,
    main,
)


def test_noiseless_parabola_scores_zero_error(rig, shot):
    p0, v0 = shot
    tr = make_track(0, p0, v0, 0.5)
    r = evaluate_on_track(tr, make_predictor("poly", rig), rig, noise=NOISELESS)
    t_cross, _, _ = analytic_crossing(p0, v0)
    assert r.records and r.n_outliers_injected == 0
    last = r.records[-1]
    assert abs(last.error_x_m) < 1e-4 and abs(last.error_z_m) < 1e-4
    assert abs(last.error_t_s) < 1e-4
    assert all(rec.time_to_impact_s > 0 for rec in r.records)
    assert abs(tr.crossing().t_s - t_cross) < 1e-6


def test_error_at_picks_the_prediction_in_force():
    recs = [PredictionRecord(tau, tau, 0.0, 0.0) for tau in (0.5, 0.3, 0.21, 0.19, 0.1)]
    assert error_at(recs, 0.2).time_to_impact_s == 0.21
    assert error_at(recs, 0.6) is None


def test_noise_model_statistics():
    rng = np.random.default_rng(0)
    nm = NoiseModel(rel_y=0.02, centroid_px=0.3, outlier_rate=0.0)
    c = np.array([0.0, 2.0, 0.0])
    ys = np.array([nm.apply(c.copy(), rng, 879.3)[0] for _ in range(4000)])
    assert abs(ys[:, 1].std() - 0.04) < 0.004  # 2 % of 2 m along the ray
    assert abs(ys[:, 0].std() - 0.3 * 2.0 / 879.3) < 2e-4
    nm_out = NoiseModel(outlier_rate=1.0)
    out, bad = nm_out.apply(c.copy(), rng, 879.3)
    assert bad and out[1] > 2.0 * 1.1


def test_compare_reports_every_mode(rig, shot, bounce_shot):
    tracks = [make_track(i, *s, 0.5) for i, s in enumerate([shot, bounce_shot])]
    res = compare(tracks, rig, noise=NoiseModel(outlier_rate=0.0), seed=1)
    assert set(res) == {"kalman", "poly", "ekf"}
    for s in res.values():
        assert s.n_scored == 2 and np.isfinite(s.median_err_xz_m) and s.mean_update_us > 0
        assert "median |e_xz|" in s.line()


def test_reachable_follows_the_workspace(rig, shot):
    from core.predict.offline import reachable

    p0, v0 = shot
    assert reachable(make_track(0, p0, v0, 0.5), rig)
    far = make_track(1, np.array([2.0, 2.5, 0.25]), v0, 0.5)  # crosses at x ~ 2.1 m
    assert not reachable(far, rig)
    res = compare([far], rig, modes=("poly",), reachable_only=True)
    assert res["poly"].n_tracks == 0


def test_main_prints_a_table(tmp_path, capsys, shot):
    from core.io.tracks import write_tracks

    p = tmp_path / "t.csv"
    write_tracks(p, [make_track(0, *shot, 0.5)])
    assert main([str(p)]) == 0
    out = capsys.readouterr().out
    assert "kalman" in out and "poly" in out and "ekf" in out
