"""Monocular pose: the seed's equations in our sign convention, and the corrections
measured against exact sphere renders."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.cmd_train_colour import ball_truth_mask
from core.config import load_config
from core.frames import BallFeatures
from core.pose.monocular import PoseEstimator, invert_sphere_image
from core.sim.camera import CameraRenderer, pixel_rays
from core.vision.blobs import find_blobs

LAM = 879.3
R = 0.02


def _seed_cfg():
    cfg = load_config()
    cfg.calibration.image_distance_px = LAM
    cfg.calibration.kappa = 0.0
    cfg.calibration.optical_axis_px = (10.0, -20.0)
    for k in ("off_axis", "sphere", "ccd_rotation"):
        setattr(cfg.vision, f"pose_correct_{k}", False)
    return cfg


def test_seed_equations_and_signs():
    cfg = _seed_cfg()
    pe = PoseEstimator(cfg)
    x, y, z = 0.3, 2.0, 0.2  # right of and above the lens
    m00 = math.pi * (LAM * R / y) ** 2
    col = 320 + 10.0 + LAM * x / y
    row = 240 - 20.0 - LAM * z / y  # above -> smaller row (v grows downward)
    m = pe.estimate(BallFeatures(m00, col, row, 1, 1), 1.5, seq=7)
    assert m.xyz_camera == pytest.approx([x, y, z], rel=1e-9)
    assert m.t_capture_s == 1.5 and m.seq == 7
    # X = +u sqrt(pi) r / sqrt(m00): right of the axis pixel is +X; below is -Z
    m2 = pe.estimate(BallFeatures(m00, 320 + 10 - 50, 240 - 20 + 50, 1, 1), 0.0)
    assert m2.xyz_camera[0] < 0 and m2.xyz_camera[2] < 0


def test_distortion_applied_to_centroid():
    cfg = _seed_cfg()
    cfg.calibration.kappa = 0.08
    cfg.calibration.optical_axis_px = (0.0, 0.0)
    pe = PoseEstimator(cfg)
    xd = 0.3
    m = pe.estimate(BallFeatures(math.pi * 100.0, 320 + LAM * xd, 240, 1, 1), 0.0)
    # u_u = u_d (1 + kappa r_d^2)
    y = math.sqrt(math.pi) * R * LAM / math.sqrt(math.pi * 100.0)
    assert m.xyz_camera[0] == pytest.approx(xd * (1 + 0.08 * xd * xd) * y)


def test_invert_sphere_image_roundtrip():
    for theta, rho in ((0.0, 0.05), (0.3, 0.02), (0.44, 0.1)):
        tc = math.sin(2 * theta) / (math.cos(2 * theta) + math.cos(2 * rho))
        area = math.pi * math.sin(rho) ** 2 * math.cos(rho) / (
            math.cos(theta) ** 2 - math.sin(rho) ** 2) ** 1.5
        th, rh = invert_sphere_image(tc, area)
        assert (th, rh) == pytest.approx((theta, rho), abs=1e-6)


def test_degenerate_features_refused():
    pe = PoseEstimator(load_config())
    with pytest.raises(ValueError):
        pe.estimate(BallFeatures(float("nan"), 1, 1, 1, 1), 0.0)
    with pytest.raises(ValueError):
        pe.estimate(BallFeatures(0.0, 1, 1, 1, 1), 0.0)


@pytest.fixture(scope="module")
def clean_renderer():
    cfg = load_config()
    fx = cfg.sim.camera
    fx.noise_sigma = 0
    fx.flicker_amplitude = 0
    fx.motion_blur = False
    fx.occlusion_rate = 0
    fx.distractor_rate = 0
    fx.render_background = False
    return cfg, CameraRenderer(cfg, seed=0)


def _features(cfg, rel):
    # the renderer's coverage >= 1/2 (what an unbiased classifier delivers)
    cols, rows = np.meshgrid(np.arange(640), np.arange(480))
    mask = ball_truth_mask(cfg, rel, None, pixel_rays(cols, rows, cfg.camera))
    b = find_blobs(mask)[0]
    return BallFeatures(b.m00, b.col_c, b.row_c, b.w_bb_px, b.h_bb_px)


def test_corrections_beat_the_seed_on_exact_renders(clean_renderer):
    cfg, ren = clean_renderer
    lens = np.array([0.0, 0.0, 0.12])
    full = PoseEstimator(cfg)
    seed_cfg = cfg.model_copy(deep=True)
    for k in ("off_axis", "sphere", "ccd_rotation"):
        setattr(seed_cfg.vision, f"pose_correct_{k}", False)
    seed = PoseEstimator(seed_cfg)
    errs_full, errs_seed = [], []
    # on axis, off axis toward a corner, and close to the camera
    for rel in ((0.0, 2.0, 0.0), (0.45, 1.6, -0.2), (-0.4, 1.2, 0.2), (0.05, 0.35, 0.0)):
        rel = np.array(rel)
        _img, truth = ren.render(lens + rel, lens, 0.0)
        assert truth.fully_in_view
        f = _features(cfg, rel)
        d = np.linalg.norm(rel)
        errs_full.append(np.linalg.norm(full.estimate(f, 0).xyz_camera - rel) / d)
        errs_seed.append(np.linalg.norm(seed.estimate(f, 0).xyz_camera - rel) / d)
    print(errs_full, errs_seed)
    assert max(errs_full) < 0.015  # the on-axis case is pixel-count quantisation
    assert sum(errs_seed[1:]) > 5 * sum(errs_full[1:])  # off-axis / close: the corrections


def test_set_calibration_validates_and_keeps_old():
    pe = PoseEstimator(load_config())
    cal = load_config().calibration
    old = pe.cal
    with pytest.raises(ValueError):
        bad = cal.model_copy()
        object.__setattr__(bad, "image_distance_px", -5.0)
        pe.set_calibration(bad)
    assert pe.cal == old


@pytest.fixture(scope="module")
def rays():
    cfg = load_config()
    cols, rows = np.meshgrid(np.arange(640), np.arange(480))
    return cfg, pixel_rays(cols, rows, cfg.camera).astype(np.float32)


def test_project_then_estimate_round_trip(rays):
    """Property: for balls anywhere fully in view at 0.5-3.5 m, the estimate from the exact
    coverage mask is within 0.4 % + 0.2 / R_px of the distance (R_px: the mask's equivalent
    radius). Counting whole pixels on the rim (~2 pi R of them) misses a share of them, so the
    area is off by ~2 f / R and the distance, which goes as 1 / sqrt(area), by f / R; a scan
    of 3 000 positions gives f <= 0.17 (5-60 px), hence 0.2. The constant is the model's own
    share (0.28 % at most for R > 25 px)."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    cfg, r = rays
    pe = PoseEstimator(cfg)

    @settings(max_examples=25, deadline=None)
    @given(st.floats(0.5, 3.5), st.floats(-0.3, 0.3), st.floats(-0.22, 0.22))
    def check(y, ax, az):
        rel = np.array([ax * y, y, az * y])
        mask = ball_truth_mask(cfg, rel, None, r)
        blobs = find_blobs(mask)
        if not blobs or blobs[0].touches_border(640, 480):
            return
        b = blobs[0]
        est = pe.estimate(BallFeatures(b.m00, b.col_c, b.row_c, b.w_bb_px, b.h_bb_px), 0.0)
        tol = 0.004 + 0.2 / math.sqrt(b.m00 / math.pi)
        assert np.linalg.norm(est.xyz_camera - rel) / np.linalg.norm(rel) < tol

    check()


@pytest.mark.parametrize("rel", [(0.0, 2.0, 0.0), (0.6, 3.0, -0.4), (-0.55, 4.1, 0.9),
                                 (0.2, 1.0, 0.3)])
def test_pixel_of_is_the_inverse_of_the_ray(rel):
    """The ray through ``pixel_of(p)`` points at p (the calibration's model both ways)."""
    pe = PoseEstimator(load_config())
    p = np.asarray(rel)
    col, row = pe.pixel_of(p)
    xyz = np.asarray(pe.estimate(BallFeatures(m00=1.0, col_c=col, row_c=row, w_bb_px=1.0,
                                              h_bb_px=1.0), 0.0).xyz_camera)
    d = xyz / np.linalg.norm(xyz)
    # a 1 px disc's sphere correction is nil: the direction is the centre's
    assert np.degrees(np.arccos(min(1.0, d @ p / np.linalg.norm(p)))) < 0.01
    assert pe.pixel_of(np.array([0.0, -1.0, 0.0])) is None
