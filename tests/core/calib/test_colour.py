"""Colour classifier from clicked pixels on a rendered frame."""

import numpy as np
import pytest

from core.calib.colour import pixels_at, train_colour
from core.calib.result import CalibrationError


@pytest.fixture(scope="module")
def frame():
    from core.config import load_config
    from core.sim.camera import CameraRenderer

    cfg = load_config()
    img, truth = CameraRenderer(cfg, 3).render(np.array([0.0, 1.0, 0.3]),
                                               np.array([0.0, 0.0, 0.32]), 0.0)
    return img, truth


def test_clicked_pixels_train_a_classifier_that_finds_the_ball(frame):
    img, truth = frame
    c, r = truth.centre_px
    ball = pixels_at(img, [(c, r), (c - 4, r), (c + 4, r), (c, r - 4), (c, r + 4)])
    rng = np.random.default_rng(0)
    bg_pts = rng.uniform([0, 0], [639, 479], (60, 2))
    bg_pts = bg_pts[np.hypot(bg_pts[:, 0] - c, bg_pts[:, 1] - r) > 40]
    res, lut = train_colour(ball, pixels_at(img, bg_pts))
    assert res.accepted, res.reason
    mask = lut.classify(img)
    rr, cc = np.nonzero(mask)
    assert abs(cc.mean() - c) < 3 and abs(rr.mean() - r) < 3


def test_same_colours_for_both_classes_refused(frame):
    img, truth = frame
    c, r = truth.centre_px
    px = pixels_at(img, [(c, r), (c + 3, r + 3)])
    res, lut = train_colour(px, px)
    assert not res.accepted and lut is None and "overlap" in res.reason


def test_too_few_or_outside_clicks_refused(frame):
    img, _ = frame
    with pytest.raises(CalibrationError, match="at least 10"):
        train_colour(np.zeros((3, 3), np.uint8), np.zeros((50, 3), np.uint8))
    with pytest.raises(CalibrationError, match="outside"):
        pixels_at(img, [(700, 10)])
