"""(u_n, v_n) from a forward move (truth: the CCD rotation of the simulated camera)."""

import numpy as np
import pytest

from core.calib.optical_axis import optical_axis, optical_axis_from_marker_images
from core.calib.result import CalibrationError
from core.sim.camera import image_centre, optical_axis_pixel
from core.sim.scene_objects import render_markers


def _markers(lens0):
    xs, zs = np.meshgrid([-0.5, -0.2, 0.2, 0.5], [-0.35, 0.0, 0.35])
    return np.stack([lens0[0] + xs.ravel(), np.full(xs.size, 2.5), lens0[2] + zs.ravel()], 1)


def test_forward_move_finds_the_optical_axis_within_2_px(rig):
    lens0 = np.array([0.1, 0.0, 0.3])
    mk = _markers(lens0)
    img0, _ = render_markers(rig, mk, lens0, noise_sigma=2.0, seed=1)
    img1, _ = render_markers(rig, mk, lens0 + np.array([0.0, 0.4, 0.0]), noise_sigma=2.0,
                             seed=2)
    cal = rig.calibration
    res = optical_axis_from_marker_images(img0, img1, cal.image_distance_px, cal.kappa)
    assert res.accepted, res.reason
    ax = np.array(optical_axis_pixel(rig.camera)) - np.array(image_centre(rig.camera))
    assert np.linalg.norm(np.array(res.value) - ax) < 2.0
    assert res.details["ccd_rot_z_deg"] == pytest.approx(rig.camera.ccd_rot_z_deg, abs=0.15)
    assert res.details["ccd_rot_x_deg"] == pytest.approx(rig.camera.ccd_rot_x_deg, abs=0.15)


def test_no_motion_refused():
    p = np.array([[100.0, 100], [200, 100], [100, 200], [300, 300]])
    with pytest.raises(CalibrationError, match="further forward"):
        optical_axis(p, p + 0.1, 640, 480, 879.3, 0.08)


def test_inconsistent_motion_refused():
    rng = np.random.default_rng(0)
    p = rng.uniform(50, 600, (10, 2))
    q = p + rng.normal(0, 10, (10, 2))  # random motions: no common point
    res = optical_axis(p, q, 640, 480, 879.3, 0.0)
    assert not res.accepted


def test_too_few_points_and_blank_images_refused():
    with pytest.raises(CalibrationError, match="at least 4"):
        optical_axis(np.zeros((2, 2)), np.ones((2, 2)), 640, 480, 879.3, 0.0)
    blank = np.full((480, 640, 3), 35, np.uint8)
    with pytest.raises(CalibrationError, match="no contrast"):
        optical_axis_from_marker_images(blank, blank, 879.3, 0.0)
