"""The still-ball meter (``core.ident.still_ball``): a ball where the caller expects it is
taken over another orange object, and nothing far from the expectation is taken."""

from __future__ import annotations

import numpy as np
import pytest
from live_rig import draw_orange_disc

from core.config import load_config
from core.ident.still_ball import StillBallMeter, expect_gate_m
from core.pose.monocular import PoseEstimator
from core.vision.classify import HsvThreshold

BALL_CAM = np.array([0.03, 1.0, -0.02])   # lens-relative, camera frame (m)
OTHER_CAM = np.array([-0.10, 0.80, 0.15])  # an orange object elsewhere, nearer


@pytest.fixture
def scene():
    cfg = load_config()
    pose = PoseEstimator(cfg)
    img = np.full((cfg.camera.height_px, cfg.camera.width_px, 3), 70, np.uint8)
    draw_orange_disc(img, pose, BALL_CAM, cfg.ball.radius_m)
    draw_orange_disc(img, pose, OTHER_CAM, cfg.ball.radius_m)  # higher in the image: found first
    meter = StillBallMeter(cfg, HsvThreshold(tuple(cfg.vision.hsv_lo), tuple(cfg.vision.hsv_hi)))
    return cfg, img, meter


def test_without_an_expectation_a_fresh_search_takes_the_first_orange_set(scene):
    """(Discs drawn to about 4 cm in depth: the pose estimator models a sphere.) The
    pitfall the expectation is for: searching afresh, the object above the ball is
    taken (this is what made one pose of a survey 24 cm deep)."""
    _, img, meter = scene
    m = meter.measure(img, 0.0)
    assert m is not None and np.linalg.norm(m - OTHER_CAM) < 0.05


def test_the_expected_ball_is_taken_over_another_orange_object(scene):
    _, img, meter = scene
    m = meter.measure(img, 0.0, expect_xyz_camera=BALL_CAM + np.array([0.02, 0.03, -0.01]))
    assert m is not None and np.linalg.norm(m - BALL_CAM) < 0.05
    px = meter.last_px
    # its image area: the disc of the ball's radius at its distance (r = lambda R / d) to
    # within a pixel of radius (the anti-aliased rim)
    r_px = meter.pose.image_distance_px * 0.02 / float(np.linalg.norm(BALL_CAM))
    assert np.pi * (r_px - 1) ** 2 < meter.last_m00 < np.pi * (r_px + 1) ** 2
    # the next image without an expectation stays on it (its window and size)
    assert np.linalg.norm(meter.measure(img, 0.02) - BALL_CAM) < 0.05
    assert meter.last_px == pytest.approx(px)


def test_nothing_beyond_the_gate_is_taken(scene):
    _, img, meter = scene
    far = BALL_CAM + np.array([0.0, 0.3, 0.0])  # 30 cm deeper than the ball: gate ~11 cm
    assert expect_gate_m(far) < 0.15
    assert meter.measure(img, 0.0, expect_xyz_camera=far) is None
    assert meter.last_px is None and meter.last_m00 is None


def test_the_size_threshold_follows_the_calibration_not_the_physical_camera():
    """The product knows the camera through its calibration; ``cfg.camera`` is the
    simulator's truth (the physical lens), which the meter read for its area threshold."""
    cfg = load_config()
    cfg.camera.image_distance_px = 2 * cfg.calibration.image_distance_px  # truth elsewhere
    meter = StillBallMeter(cfg, HsvThreshold(tuple(cfg.vision.hsv_lo), tuple(cfg.vision.hsv_hi)))
    s = cfg.calibration.seed_scale
    assert meter._min_m00 == pytest.approx(cfg.tracer.min_m00_seed_px2 * s * s)


def test_a_ball_cut_by_the_search_window_is_measured_whole(scene):
    """The window about the previous position cuts the ball (it moved): the part inside
    read small, so deep (20 cm here, before). The whole image is searched instead."""
    _, img, meter = scene
    whole = meter.measure(img, 0.0, expect_xyz_camera=BALL_CAM)
    col, row = meter.last_px
    meter._roi_centre = (col + 75.0, row)  # the window's left edge 5 px right of the centre
    m = meter.measure(img, 0.02)
    assert m is not None
    np.testing.assert_allclose(m, whole, atol=0.002)
    assert meter.last_px == pytest.approx((col, row), abs=0.05)

