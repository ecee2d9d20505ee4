"""Robot-frame conversion with the delayed robot position, the history, the noise model."""

from __future__ import annotations

import numpy as np
import pytest

from core.frames import BallFeatures, BallMeasurement
from core.predict.measurements import (
    RayObservation,
    RobotHistory,
    measurement_cov,
    sigma_along_axis_m,
    to_robot_frame,
    visible_share,
)


def _moving_history(v=(0.5, 0.0, -0.2), t_end=2.0, dt=0.014):
    h = RobotHistory(maxlen_s=3.0)
    for t in np.arange(0.0, t_end, dt):
        h.add(t, np.asarray(v) * t)
    return h


def test_history_interpolates_and_refuses_outside_its_span():
    h = _moving_history()
    assert np.allclose(h.at(1.0), [0.5, 0.0, -0.2])
    assert np.allclose(h.at(0.507), np.array([0.5, 0.0, -0.2]) * 0.507)
    assert h.at(-0.01) is None and h.at(5.0) is None
    with pytest.raises(ValueError, match="older than the last"):
        h.add(0.5, [0, 0, 0])
    with pytest.raises(ValueError, match="non-finite"):
        h.add(9.0, [np.nan, 0, 0])


def test_history_keeps_only_maxlen():
    h = RobotHistory(maxlen_s=0.5)
    for t in np.arange(0.0, 2.0, 0.01):
        h.add(t, [t, 0, 0])
    lo, hi = h.span
    assert hi - lo <= 0.5 + 1e-9 and h.at(1.0) is None


def test_conversion_uses_the_delayed_robot_position(rig):
    rig.predictor.rod_compensation = False  # a rigid camera mount
    h = _moving_history()
    cam = np.array([0.1, 1.5, 0.05])
    meas = BallMeasurement(t_capture_s=1.8, xyz_camera=cam)  # camera-clock stamp, unused
    t_delivered = 1.7
    obs = to_robot_frame(meas, h, rig, t_delivered_s=t_delivered)
    t_report = t_delivered - rig.predictor.camera_robot_delay_s  # 1.56 s
    lens = np.asarray(rig.calibration.lens_offset_m)
    expected = cam + np.array([0.5, 0.0, -0.2]) * t_report + lens
    # stamped at the capture: the reports lead the paddle by report_lead_s (7 ms)
    assert obs.t_capture_s == pytest.approx(t_report + rig.predictor.report_lead_s)
    assert rig.predictor.report_lead_s == pytest.approx(0.007)
    assert np.allclose(obs.xyz_robot, expected)
    # the robot moved 7 cm in X during the delay: using "now" would be that wrong
    now = cam + np.array([0.5, 0.0, -0.2]) * t_delivered + lens
    assert abs(now[0] - obs.xyz_robot[0]) == pytest.approx(0.5 * 0.14)
    assert isinstance(obs, RayObservation) and np.allclose(obs.xyz_robot - obs.lens_xyz_robot,
                                                           cam)


def test_conversion_falls_back_to_capture_stamp_and_refuses_gaps(rig):
    rig.predictor.rod_compensation = False  # a rigid camera mount
    h = _moving_history()
    meas = BallMeasurement(t_capture_s=1.0, xyz_camera=np.array([0.0, 2.0, 0.0]))
    obs = to_robot_frame(meas, h, rig)
    assert obs.t_capture_s == 1.0
    assert np.isclose(obs.xyz_robot[0], 0.5 + rig.calibration.lens_offset_m[0])
    late = BallMeasurement(t_capture_s=9.0, xyz_camera=np.array([0.0, 2.0, 0.0]))
    assert to_robot_frame(late, h, rig) is None
    bad = BallMeasurement(t_capture_s=1.0, xyz_camera=np.array([np.nan, 2.0, 0.0]))
    assert to_robot_frame(bad, h, rig) is None


def test_noise_grows_with_distance_and_lies_along_the_ray(rig):
    assert sigma_along_axis_m(3.0, rig) == pytest.approx(3 * sigma_along_axis_m(1.0, rig))
    assert sigma_along_axis_m(0.01, rig) == rig.predictor.meas_sigma_floor_m
    lens = np.array([0.3, 0.0, 0.12])
    c = np.array([0.6, 2.0, 0.3])
    obs = RayObservation(0.0, lens + c, sigma_along_axis_m(c[1], rig), lens_xyz_robot=lens)
    r = measurement_cov(obs, rig)
    assert np.allclose(r, r.T) and np.all(np.linalg.eigvalsh(r) > 0)
    w, v = np.linalg.eigh(r)
    ray = c / np.linalg.norm(c)
    assert abs(abs(v[:, -1] @ ray) - 1) < 1e-3  # the largest error is along the ray
    assert np.sqrt(w[-1]) == pytest.approx(rig.predictor.meas_sigma_rel_y * np.linalg.norm(c),
                                           rel=0.01)


def test_a_border_cut_ball_is_trusted_by_the_share_of_its_disc_in_view(rig):
    """quality q = visible m00 / disc m00; sigma_Y / q along the ray, the same lateral."""
    disc = BallFeatures(m00=400.0, col_c=630.0, row_c=200.0, w_bb_px=22.6, h_bb_px=22.6)
    sliver = BallFeatures(m00=100.0, col_c=636.0, row_c=200.0, w_bb_px=4.0, h_bb_px=20.0)
    assert visible_share(sliver, disc) == pytest.approx(0.25)
    assert visible_share(disc, disc) == 1.0
    assert visible_share(BallFeatures(0.0, 0, 0, 0, 0), disc) == pytest.approx(0.05)
    h = _moving_history()
    cam = np.array([0.4, 1.5, 0.05])
    whole = to_robot_frame(BallMeasurement(1.0, cam), h, rig)
    cut = to_robot_frame(BallMeasurement(1.0, cam, quality=0.25), h, rig)
    assert np.allclose(cut.xyz_robot, whole.xyz_robot)
    assert cut.sigma_m == pytest.approx(4 * whole.sigma_m)
    ray = cam / np.linalg.norm(cam)
    r_whole, r_cut = measurement_cov(whole, rig), measurement_cov(cut, rig)
    assert ray @ r_cut @ ray > 10 * (ray @ r_whole @ ray)
    across = np.cross(ray, [0.0, 0.0, 1.0])
    across /= np.linalg.norm(across)
    assert across @ r_cut @ across == pytest.approx(across @ r_whole @ across, rel=1e-6)


def test_moving_camera_with_delayed_delivery_gives_the_parked_answer(rig):
    """The camera rides on a moving paddle and images arrive 140 ms late: with the delayed
    robot position the predictor sees the true flight; with the position at delivery it
    does not. The reports lead the paddle by report_lead_s (the report of time t says where
    the paddle is at t + lead), which the calibrated delay includes: capture at t, delivery
    at t - lead + delay; the observation is stamped t again."""
    rig.predictor.rod_compensation = False  # a rigid camera mount
    from predict_helpers import analytic_crossing, parabola

    from core.predict.polyfit import PolyPredictor

    p0, v0 = np.array([0.1, 2.5, 0.25]), np.array([0.3, -6.0, 2.0])
    delay = rig.predictor.camera_robot_delay_s
    lens_off = np.asarray(rig.calibration.lens_offset_m)
    robot_v = np.array([1.0, 0.0, 0.5])
    hist = RobotHistory()
    for t in np.arange(-0.5, 1.0, 0.014):
        hist.add(t, robot_v * (t + 0.5))
    good, naive = PolyPredictor(rig), PolyPredictor(rig)
    lead = rig.predictor.report_lead_s
    for t in np.arange(15) / 50.0:
        ball = parabola(p0, v0, [t])[0]
        lens = robot_v * (t - lead + 0.5) + lens_off
        meas = BallMeasurement(t_capture_s=t, xyz_camera=ball - lens)
        obs = to_robot_frame(meas, hist, rig, t_delivered_s=t - lead + delay)
        assert obs.t_capture_s == pytest.approx(t)
        good.update(obs)
        wrong = hist.at(min(t + delay, 0.98)) + lens_off + meas.xyz_camera
        naive.update(RayObservation(t, wrong, obs.sigma_m))
    t_star, x_star, z_star = analytic_crossing(p0, v0)
    assert abs(good.impact.t_s - t_star) < 1e-6
    assert abs(good.impact.x_m - x_star) < 1e-6 and abs(good.impact.z_m - z_star) < 1e-6
    assert abs(naive.impact.x_m - x_star) > 0.1


def test_a_capture_just_after_the_newest_robot_report_is_extrapolated(rig):
    """Modern rig: the image is captured 10 ms before delivery, often after the newest robot
    report (every 14 ms). Up to predictor.robot_extrapolation_s the last reports' velocity
    carries the lens position on; beyond that the observation is refused."""
    rig.predictor.rod_compensation = False  # a rigid camera mount
    v = np.array([0.5, 0.0, -0.2])
    h = _moving_history(v=v, t_end=1.0)
    t_last = h.span[1]
    assert h.at(t_last + 0.01) is None  # plain lookup: outside the span
    assert np.allclose(h.at(t_last + 0.01, extrapolate_s=0.03), v * (t_last + 0.01))
    assert h.at(t_last + 0.05, extrapolate_s=0.03) is None
    meas = BallMeasurement(t_capture_s=t_last + 0.01, xyz_camera=np.array([0.0, 2.0, 0.0]))
    obs = to_robot_frame(meas, h, rig)
    assert obs is not None
    lens = v * (t_last + 0.01) + np.asarray(rig.calibration.lens_offset_m)
    assert np.allclose(obs.xyz_robot, np.array([0.0, 2.0, 0.0]) + lens)


def test_rod_compensation_follows_the_camera_on_its_rod(rig):
    """The camera rides on a rod (7.5 Hz resonance): when the robot accelerates the lens lags
    and rings about the reported position. Filtering the reports through the product's rod
    model (robot_model.rod_*) tracks the simulated camera (the test's truth) far better than
    the reports themselves."""
    from core.sim.robot import RobotModel

    model = RobotModel(rig)
    hist = RobotHistory()
    t, dt = 0.0, rig.robot.feedback_period_s
    model.command(np.array([0.0, 0.0, 0.2]), 0.0)
    raw, comp = [], []
    while t < 1.2:
        if abs(t - 0.2) < dt / 2:
            model.command(np.array([0.5, 0.0, 0.4]), t)  # a 0.5 m / 0.2 m step
        model.advance(t)
        hist.add(t, model.feedback_xyz)
        if t > 0.25:
            q = t - 0.5 * dt
            truth = model.lens_at(q) - np.asarray(rig.camera.lens_offset_m)
            raw.append(np.abs(hist.at(q) - truth)[[0, 2]].max())
            rm = rig.robot_model
            comp.append(np.abs(hist.camera_at(q, rm.rod_resonance_hz, rm.rod_zeta) -
                               truth)[[0, 2]].max())
        t += dt
    raw, comp = np.array(raw), np.array(comp)
    assert raw.max() > 0.02  # the rod really swings by centimetres
    assert np.sqrt(np.mean(comp ** 2)) < 0.7 * np.sqrt(np.mean(raw ** 2))
    assert comp.max() < 0.6 * raw.max()


def test_the_measurement_paths_sigma_scale_multiplies_sigma_y(rig):
    h = _moving_history()
    cam = np.array([0.1, 2.0, 0.05])
    base = to_robot_frame(BallMeasurement(1.0, cam), h, rig)
    sharp = to_robot_frame(BallMeasurement(1.0, cam, sigma_scale=0.5), h, rig)
    both = to_robot_frame(BallMeasurement(1.0, cam, quality=0.5, sigma_scale=1.4), h, rig)
    assert sharp.sigma_m == pytest.approx(0.5 * base.sigma_m)
    assert both.sigma_m == pytest.approx(2.8 * base.sigma_m)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="sigma_scale"):
            to_robot_frame(BallMeasurement(1.0, cam, sigma_scale=bad), h, rig)
