"""lambda_p from a rendered bar of known length (truth: camera.image_distance_px)."""

import cv2
import numpy as np
import pytest

from core.calib.image_distance import image_distance, image_distance_from_image
from core.calib.result import CalibrationError
from core.sim.camera import CameraRenderer
from core.sim.scene_objects import render_bar


def test_bar_recovers_lambda_within_2_percent(rig):
    view = render_bar(rig, 0.60, 0.90, width_m=0.02, noise_sigma=2.0)
    cal = rig.calibration
    res = image_distance_from_image(view.image, 0.60, 0.90, kappa=cal.kappa,
                                    lambda_guess_px=cal.image_distance_px)
    assert res.accepted, res.reason
    truth = rig.camera.image_distance_px
    assert res.value == pytest.approx(truth, rel=0.02)
    assert res.details["angle_of_view_deg"] == pytest.approx(rig.camera.horizontal_fov_deg,
                                                             abs=1.0)


def test_ignoring_distortion_is_worse(rig):
    view = render_bar(rig, 0.60, 0.90, width_m=0.02)
    plain = image_distance_from_image(view.image, 0.60, 0.90)
    fixed = image_distance_from_image(view.image, 0.60, 0.90, kappa=rig.calibration.kappa,
                                      lambda_guess_px=rig.calibration.image_distance_px)
    truth = rig.camera.image_distance_px
    assert abs(fixed.value - truth) < abs(plain.value - truth)


def test_blank_image_refused():
    with pytest.raises(CalibrationError, match="no contrast"):
        image_distance_from_image(np.full((480, 640, 3), 90, np.uint8), 0.5, 1.0)


def test_bar_cut_by_the_border_refused(rig):
    view = render_bar(rig, 1.5, 0.9, width_m=0.02)  # longer than the field of view
    with pytest.raises(CalibrationError, match="border"):
        image_distance_from_image(view.image, 1.5, 0.9)


def test_the_hall_without_a_bar_is_refused(rig):
    """The simulated hall as the parked camera sees it: the table's dark trapezoid at the
    image bottom is the largest bar-shaped region, and it runs out of view (an audit had it
    accepted as a 262 px bar: lambda_p 262.5 px, a 101 deg angle of view)."""
    lens = np.asarray(rig.workspace.park_xyz_m) + np.asarray(rig.camera.lens_offset_m)
    img, _ = CameraRenderer(rig, seed=0).render(None, lens, 1.0, None, np.zeros(3))
    cal = rig.calibration
    with pytest.raises(CalibrationError, match=r"touches the image border.*plain background"):
        image_distance_from_image(img, 0.60, 0.90, kappa=cal.kappa,
                                  lambda_guess_px=cal.image_distance_px)


def test_a_long_thin_region_that_is_not_solid_is_no_bar():
    """A zig-zag line 300 px long: elongated by its bounding box, but filling ~10 % of its
    enclosing rectangle."""
    img = np.full((480, 640), 40, np.uint8)
    cols = np.arange(170, 470)
    rows = (220 + 20 * np.abs(((cols - 170) / 15.0) % 2 - 1)).astype(int)
    pts = np.stack([cols, rows], axis=1).reshape(-1, 1, 2).astype(np.int32)
    cv2.polylines(img, [pts], False, 230, 3)
    with pytest.raises(CalibrationError, match="no bar found"):
        image_distance_from_image(img, 0.60, 0.90)


def test_implausible_and_bad_numbers_refused():
    r = image_distance(3.0, 1.0, 1.0, 640)
    assert not r.accepted
    assert "implausible" in r.reason or "poor quality" in r.reason
    with pytest.raises(CalibrationError, match="positive"):
        image_distance(500.0, -1.0, 1.0, 640)
    tilted = image_distance(500.0, 0.5, 1.0, 640, tilt_deg=10.0)
    assert not tilted.accepted and "tilted" in tilted.reason
