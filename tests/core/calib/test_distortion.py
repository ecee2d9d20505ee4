"""kappa from rendered checkerboards (truth: camera.kappa)."""

import numpy as np
import pytest

from core.calib.distortion import (
    distortion_from_images,
    distortion_opencv,
    distortion_single_coefficient,
    kappa_from_k1,
)
from core.calib.optical_axis import find_corners
from core.calib.result import CalibrationError
from core.sim.camera import pixel_rays
from core.sim.scene_objects import board_rotation, render_checkerboard

POSES = [((320, 240), 0.8, (0, 0, 0)), ((190, 150), 0.8, (25, -20, 10)),
         ((450, 330), 0.8, (-25, 20, -10)), ((450, 150), 0.85, (15, 25, 0)),
         ((190, 330), 0.85, (-20, -25, 20))]


@pytest.fixture(scope="module")
def boards():
    from core.config import load_config

    cfg = load_config()
    imgs = []
    for (col, row), depth, (tx, tz, rr) in POSES:
        d = pixel_rays(np.array([col]), np.array([row]), cfg.camera)[0]
        imgs.append(render_checkerboard(cfg, d / d[1] * depth, board_rotation(tx, tz, rr),
                                        square_m=0.025, supersample=2).image)
    return cfg, imgs


def test_kappa_from_k1_first_order():
    assert kappa_from_k1(-0.08, 0.45) == pytest.approx(0.08, rel=0.1)
    assert kappa_from_k1(0.0, 0.45) == 0.0


def test_opencv_calibration_recovers_kappa(boards):
    cfg, imgs = boards
    res = distortion_opencv(imgs, (9, 6), 0.025, cfg.calibration.image_distance_px)
    assert res.accepted, res.reason
    assert res.value == pytest.approx(cfg.camera.kappa, abs=0.005)
    assert res.details["fx_px"] == pytest.approx(cfg.camera.image_distance_px, rel=0.01)


def test_single_coefficient_fallback_recovers_kappa(boards):
    cfg, imgs = boards
    corners = [find_corners(im, (9, 6)) for im in imgs]
    res = distortion_single_coefficient(corners, (9, 6), 640, 480,
                                        cfg.calibration.image_distance_px)
    assert res.accepted, res.reason
    assert res.value == pytest.approx(cfg.camera.kappa, abs=0.003)
    assert res.details["rms_at_zero_px"] > res.quality


def test_no_checkerboard_refused(boards):
    _cfg, _ = boards
    blank = [np.full((480, 640, 3), 100, np.uint8)] * 4
    with pytest.raises(CalibrationError, match="checkerboard"):
        distortion_opencv(blank, (9, 6), 0.025, 879.3)
    with pytest.raises(CalibrationError, match="no 9x6 checkerboard found"):
        distortion_from_images(blank, (9, 6), 0.025, 879.3)


def test_too_few_views_refused(boards):
    _cfg, imgs = boards
    with pytest.raises(CalibrationError, match="need at least 3"):
        distortion_opencv(imgs[:2], (9, 6), 0.025, 879.3)


def test_kappa_is_for_the_products_lambda_not_opencvs_fx(boards):
    """OpenCV's kappa is for coordinates normalised by its fx; the product normalises by
    lambda_p: with lambda_p 5 % off fx, the same pixel distortion is a kappa 10 % off."""
    cfg, imgs = boards
    lam = 1.05 * cfg.camera.image_distance_px
    res = distortion_opencv(imgs, (9, 6), 0.025, lam)
    assert res.accepted, res.reason
    assert res.details["fx_vs_lambda"] == pytest.approx(1 / 1.05 - 1, abs=0.01)
    assert res.value == pytest.approx(cfg.camera.kappa * 1.05 ** 2, abs=0.005)


def test_opencvs_refusal_on_quality_stands(boards, monkeypatch):
    """The fallback took over after OpenCV refused noisy corners and accepted a kappa far
    from the truth; it is for an OpenCV that cannot calibrate at all."""
    import core.calib.distortion as dist
    from core.calib.result import judge

    cfg, imgs = boards
    refused = judge("kappa", 0.05, 0.7, quality_unit="px rms reprojection", max_quality=0.5)
    monkeypatch.setattr(dist, "distortion_opencv", lambda *a, **k: refused)
    res = dist.distortion_from_images(imgs, (9, 6), 0.025, cfg.calibration.image_distance_px)
    assert res is refused and not res.accepted
