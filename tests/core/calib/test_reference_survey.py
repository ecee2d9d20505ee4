"""The reference markers' places and the delay from a marker sweep
(``core.calib.reference_survey``): exact rays, synthetic sweeps, and the simulated rig's
sweep with the markers' configured places well off."""

from __future__ import annotations

import numpy as np
import pytest
from live_rig import swept

from core.calib.marker_sweep import sweep_from_result
from core.calib.reference_survey import MIN_SIGHTINGS, nearest_point, survey_markers
from core.calib.result import CalibrationError


def test_the_nearest_point_of_exact_rays_is_their_meeting_point():
    p = np.array([0.2, 4.0, 0.7])
    origins = np.random.default_rng(0).uniform(-0.5, 0.5, (20, 3))
    dirs = (p - origins) / np.linalg.norm(p - origins, axis=1)[:, None]
    got, rms = nearest_point(origins, dirs)
    np.testing.assert_allclose(got, p, atol=1e-9)
    assert rms < 1e-9


def _synthetic_sweep(cfg, delay_s, moving=True, n_markers=2):
    """Reports of a sweep and the markers' pixel sets as the product's own camera model
    images them from the lens where its lens model puts it for ``delay_s``."""
    from core.pose.monocular import PoseEstimator
    from core.predict.measurements import RobotHistory, lens_at

    t = np.arange(0.0, 12.0, 0.014)
    a = 1.0 if moving else 0.0
    rep = np.column_stack([t, a * 0.3 * np.sin(2 * np.pi * 0.6 * t), np.zeros_like(t),
                           0.2 + a * 0.15 * np.sin(2 * np.pi * 0.83 * t)])
    hist = RobotHistory(maxlen_s=100.0)
    for r in rep:
        hist.add(float(r[0]), r[1:])
    pose = PoseEstimator(cfg)
    lam, rad = cfg.calibration.image_distance_px, cfg.sim.reference.radius_m
    sights = []
    for td in np.arange(0.5, 12.0, 0.02):
        lens = lens_at(td - delay_s, hist, cfg)
        for m, p in enumerate(cfg.sim.reference.markers_xyz_m[:n_markers]):
            rel = np.asarray(p) - lens
            col, row = pose.pixel_of(rel)
            r_px = lam * rad / np.linalg.norm(rel)
            sights.append([td, m, col, row, np.pi * r_px**2, 2 * r_px, 2 * r_px])
    return np.array(sights), rep


def test_a_synthetic_sweep_gives_the_places_and_the_delay(marker_rig):
    sights, rep = _synthetic_sweep(marker_rig, 0.153)
    marker_rig.reference.markers_xyz_m = ((-0.3, 4.4, 0.5), (0.4, 3.9, 0.8))  # rough
    res = survey_markers(sights, rep, marker_rig)
    assert res.accepted, res.reason
    np.testing.assert_allclose(res.value, marker_rig.sim.reference.markers_xyz_m, atol=0.002)
    assert res.details["delay_s"] == pytest.approx(0.153, abs=0.002)


def test_a_still_robot_cannot_survey_the_markers(marker_rig):
    sights, rep = _synthetic_sweep(marker_rig, 0.14, moving=False)
    res = survey_markers(sights, rep, marker_rig)
    assert not res.accepted and "not observable" in res.reason


def test_a_marker_seen_too_rarely_is_refused(marker_rig):
    sights, rep = _synthetic_sweep(marker_rig, 0.14, n_markers=1)
    with pytest.raises(CalibrationError, match=f"marker 1 seen in only 0 image.*need "
                                               f"{MIN_SIGHTINGS}"):
        survey_markers(sights, rep, marker_rig)
    bad = sights.copy()
    bad[3, 2] = np.inf
    with pytest.raises(CalibrationError, match="not finite"):
        survey_markers(bad, rep, marker_rig)


def test_the_simulated_sweep_surveys_markers_configured_far_off(marker_rig):
    """The product believes the markers 15-25 cm from where the hall has them (and its delay
    40 ms off): the sweep's sightings still give both, within millimetres."""
    cfg = marker_rig
    cfg.reference.markers_xyz_m = ((-0.4, 4.3, 0.5), (0.3, 3.9, 0.9))
    cfg.predictor.camera_robot_delay_s = 0.18
    end = swept(cfg, 15.0)
    fixes, reports, sights = sweep_from_result(end.recording, with_sightings=True)
    assert len(fixes) == 0  # the configured places do not give a trusted lens fix
    res = survey_markers(sights, reports, cfg)
    assert res.accepted, res.reason
    # in the product's frame: its lens is where its offset calibration says (6 mm off in Y)
    believed = np.subtract(cfg.calibration.lens_offset_m, cfg.camera.lens_offset_m)
    np.testing.assert_allclose(res.value, np.add(cfg.sim.reference.markers_xyz_m, believed),
                               atol=0.003)
    truth = cfg.camera.latency_s + cfg.robot.motor_lag_s  # the simulator's (judge only)
    assert res.details["delay_s"] == pytest.approx(truth, abs=0.003)
