"""The shared update cycle: factory, bad input, stale frames, new balls, predicted path."""

from __future__ import annotations

import numpy as np
import pytest
from predict_helpers import feed, parabola

from core.frames import BallObservation
from core.predict.base import make_predictor, z_table_centre_m
from core.telemetry import Mode

MODES = ["kalman", "poly", "ekf"]


def test_factory_by_mode_and_name(rig):
    for m in MODES:
        assert make_predictor(m, rig).name == m
        assert make_predictor(Mode(m), rig).name == m
    with pytest.raises(ValueError, match="no predictor for mode 'tracking'"):
        make_predictor(Mode.TRACKING, rig)


def test_table_height_is_for_the_ball_centre(rig):
    # the believed table (the calibration's, not the simulated hall's) + the ball's radius
    rig.calibration.table_z_m, rig.table.z_surface_m = -0.17, -0.10
    assert z_table_centre_m(rig) == pytest.approx(-0.15)


@pytest.mark.parametrize("mode", MODES)
def test_bad_observation_refused_and_state_kept(rig, shot, mode):
    p0, v0 = shot
    ts = np.arange(8) / 50.0
    pred = make_predictor(mode, rig)
    imp = feed(pred, ts, parabola(p0, v0, ts))[-1]
    with pytest.raises(ValueError, match="finite"):
        pred.update(BallObservation(0.5, np.array([np.nan, 1.0, 0.0])))
    with pytest.raises(ValueError, match="sigma_m"):
        pred.update(BallObservation(0.5, np.array([0.0, 1.0, 0.0]), sigma_m=0.0))
    assert pred.impact == imp and pred.n_updates == 8
    # a stale (not newer) observation is ignored
    assert pred.update(BallObservation(0.01, np.array([0.0, 9.0, 0.0]))) == imp
    assert pred.n_updates == 8


@pytest.mark.parametrize("mode", MODES)
def test_gap_starts_a_new_ball_and_reset_clears(rig, shot, mode):
    p0, v0 = shot
    ts = np.arange(8) / 50.0
    pred = make_predictor(mode, rig)
    feed(pred, ts, parabola(p0, v0, ts))
    later = ts[-1] + rig.predictor.new_ball_gap_s + 0.05
    assert pred.update(BallObservation(later, np.array([0.0, 2.0, 0.3]))) is None
    pred.reset()
    assert pred.n_updates == 0 and pred.rejected == 0 and pred.impact is None
    assert pred.predicted_path() == []


@pytest.mark.parametrize("mode", MODES)
def test_predicted_path_ends_on_the_impact_plane(rig, shot, mode):
    p0, v0 = shot
    ts = np.arange(10) / 50.0
    pred = make_predictor(mode, rig)
    imp = feed(pred, ts, parabola(p0, v0, ts))[-1]
    path = pred.predicted_path(25)
    assert len(path) == 25
    assert path[0][1] > path[-1][1]
    assert abs(path[-1][1]) < 0.03
    assert abs(path[-1][0] - imp.x_m) < 0.02 and abs(path[-1][2] - imp.z_m) < 0.02
    assert all(p[2] >= z_table_centre_m(rig) - 1e-6 for p in path)


@pytest.mark.parametrize("mode", MODES)
def test_any_camera_rate(mode, shot):
    from predict_helpers import analytic_crossing

    from core.config import CONFIG_DIR, load_config

    cfg = load_config(CONFIG_DIR / "rig_modern.toml")  # 120 Hz camera
    p0, v0 = shot
    ts = np.arange(30) / cfg.camera.rate_hz
    imp = feed(make_predictor(mode, cfg), ts, parabola(p0, v0, ts))[-1]
    t, x, z = analytic_crossing(p0, v0)
    tol = 0.05 if mode == "ekf" else 0.003  # the EKF assumes drag (not in this flight)
    assert abs(imp.x_m - x) < tol and abs(imp.z_m - z) < tol and abs(imp.t_s - t) < 0.03
