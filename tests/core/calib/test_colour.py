"""Colour classifier from clicked pixels on a rendered frame."""

import numpy as np
import pytest

from core.calib.colour import edge_mixes, pixels_at, train_colour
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


def test_edge_mixes_lie_between_a_clicked_ball_and_background_colour():
    f, b = np.array([[20, 110, 240]]), np.array([[160, 170, 175]])
    mix = edge_mixes(f, b, min_coverage=0.5, n=500, seed=4).astype(np.float64)
    assert mix.dtype == np.float64 and mix.shape == (500, 3)
    # c = (1 - a) b + a f: the share a, recovered per channel, is one value in [0.5, 1]
    a = (mix - b) / (f - b)
    assert np.ptp(a, axis=1).max() < 0.02
    assert a.min() > 0.5 - 0.01 and a.max() < 1.0 + 0.01
    assert np.ptp(a[:, 0]) > 0.4  # spread over the range, not one colour
    with pytest.raises(ValueError, match="min_coverage"):
        edge_mixes(f, b, min_coverage=0.0)
    with pytest.raises(ValueError, match="finite"):
        edge_mixes(np.array([[np.nan, 0, 0]]), b)


def test_the_mixes_find_a_moving_balls_edges_the_clicks_alone_miss(frame):
    """Clicks on a still ball; the table must then find a motion-blurred ball's pixels (those
    it covers at least half, as the renderer labels them) without taking the still frame's
    background for ball."""
    from app.cmd_train_colour import ball_truth_mask
    from core.config import load_config
    from core.sim.camera import CameraRenderer, pixel_rays

    img, truth = frame
    c, r = truth.centre_px
    ball = pixels_at(img, [(c, r), (c - 4, r), (c + 4, r), (c, r - 4), (c, r + 4)])
    pts = np.random.default_rng(0).uniform([0, 0], [639, 479], (80, 2))
    bg = pixels_at(img, pts[np.hypot(pts[:, 0] - c, pts[:, 1] - r) > 40])
    cfg = load_config()
    ren = CameraRenderer(cfg, 3)
    lens, at = np.array([0.1, 0.0, 0.3]), np.array([0.3, 1.6, 0.45])
    vel = np.array([2.0, -9.0, 1.0])  # 9 m/s toward the camera: a long blur streak
    moving, _ = ren.render(at, lens, 0.4, ball_vel_robot=vel)
    ys, xs = np.mgrid[0:cfg.camera.height_px, 0:cfg.camera.width_px]
    rays = pixel_rays(xs.ravel().astype(float), ys.ravel().astype(float), cfg.camera)
    want = ball_truth_mask(cfg, at - lens, vel, rays.reshape(*xs.shape, 3)) > 0
    assert want.sum() > 200
    recall, far_px = {}, {}
    for ec in (None, 0.5):
        res, lut = train_colour(ball, bg, edge_coverage=ec)
        assert res.accepted, res.reason
        got = lut.classify(moving) > 0
        recall[ec] = float(got[want].mean())
        still = lut.classify(img) > 0
        far_px[ec] = int(still[np.hypot(xs - c, ys - r) > 40].sum())
    assert recall[0.5] > 0.9 and recall[0.5] > recall[None] + 0.2, recall
    assert far_px[0.5] < 100, far_px
