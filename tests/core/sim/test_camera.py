"""The camera renderer: geometry with known answers, the ball's pixel and area, effects."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.config import RigConfig
from core.sim.camera import (
    CameraRenderer,
    ccd_rotation,
    distort_radius,
    optical_axis_pixel,
    pixel_rays,
    project_point,
    project_points,
)

LENS = np.array([0.0, 0.0, 0.12])


def quiet(cfg: RigConfig) -> RigConfig:
    """Every effect off: plain background, no noise/flicker/blur/occlusion/distractors."""
    fx = cfg.sim.camera
    fx.noise_sigma = 0.0
    fx.flicker_amplitude = 0.0
    fx.motion_blur = False
    fx.occlusion_rate = 0.0
    fx.distractor_rate = 0.0
    fx.render_background = False
    return cfg


def coverage(renderer: CameraRenderer, ball_robot: np.ndarray, lens=LENS) -> np.ndarray:
    """Exact per-pixel ball coverage by difference matting: render over two plain grey
    levels g1, g2; I = a ball + (1 - a) g  =>  a = 1 - (I1 - I2) / (g1 - g2)."""
    renderer._plain[:] = 40
    i1, _ = renderer.render(ball_robot, lens, 0.0)
    renderer._plain[:] = 200
    i2, _ = renderer.render(ball_robot, lens, 0.0)
    renderer._plain[:] = 60
    d = (i2.astype(np.float64) - i1.astype(np.float64)).mean(axis=2)
    return np.clip(1.0 - d / 160.0, 0.0, 1.0)


def orange_mask(img: np.ndarray) -> np.ndarray:
    """What a plain colour threshold would call ball: orange hue, saturated, not dark."""
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    return cv2.inRange(hsv, (0, 150, 70), (25, 255, 255)) > 0


def moments(w: np.ndarray) -> tuple[float, float, float]:
    rows, cols = np.indices(w.shape)
    m00 = float(w.sum())
    return m00, float((w * cols).sum() / m00), float((w * rows).sum() / m00)


# ----------------------------------------------------------------------------- geometry
def test_optical_axis_pixel_matches_ccd_rotation(rig: RigConfig) -> None:
    cam = rig.camera
    col, row = optical_axis_pixel(cam)
    lam = cam.image_distance_px
    du, dv = col - cam.width_px / 2, row - cam.height_px / 2
    # the calibration default (41.5, 75.4) px = lambda_p (tan rz, tan rx)
    assert du == pytest.approx(lam * math.tan(math.radians(cam.ccd_rot_z_deg)), abs=0.5)
    assert dv == pytest.approx(lam * math.tan(math.radians(cam.ccd_rot_x_deg)), abs=0.5)
    assert (du, dv) == pytest.approx(rig.calibration.optical_axis_px, abs=0.5)
    # every point on the robot-parallel axis through the lens lands on that pixel
    for y in (0.3, 1.0, 4.0):
        assert project_point(np.array([0.0, y, 0.0]), cam) == pytest.approx((col, row), abs=1e-9)


def test_optical_axis_pixel_is_centre_without_rotation(rig: RigConfig) -> None:
    rig.camera.ccd_rot_z_deg = 0.0
    rig.camera.ccd_rot_x_deg = 0.0
    assert optical_axis_pixel(rig.camera) == pytest.approx((320.0, 240.0), abs=1e-9)


def test_pinhole_signs_without_rotation_or_distortion(rig: RigConfig) -> None:
    cam = rig.camera
    cam.ccd_rot_z_deg = cam.ccd_rot_x_deg = 0.0
    cam.kappa = 0.0
    x, y, z = 0.1, 1.2, -0.05
    col, row = project_point(np.array([x, y, z]), cam)
    # u = lambda_p X / Y (right +), v = -lambda_p Z / Y (down +)
    assert col - 320 == pytest.approx(cam.image_distance_px * x / y, abs=1e-9)
    assert row - 240 == pytest.approx(-cam.image_distance_px * z / y, abs=1e-9)


def test_rotation_is_orthonormal(rig: RigConfig) -> None:
    m = ccd_rotation(rig.camera)
    assert m @ m.T == pytest.approx(np.eye(3), abs=1e-12)
    assert np.linalg.det(m) == pytest.approx(1.0)


@settings(max_examples=60, deadline=None)
@given(r_u=st.floats(0.0, 0.6), kappa=st.floats(-0.3, 0.5))
def test_distort_radius_inverts_the_seed_model(r_u: float, kappa: float) -> None:
    r_d = float(distort_radius(np.array([r_u]), kappa)[0])
    # r_u = r_d (1 + kappa r_d^2)
    assert r_d * (1 + kappa * r_d * r_d) == pytest.approx(r_u, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(x=st.floats(-0.35, 0.35), z=st.floats(-0.3, 0.3), y=st.floats(0.3, 5.0))
def test_rendered_pixel_satisfies_product_correction(x: float, z: float, y: float) -> None:
    cfg = RigConfig()
    cam = cfg.camera
    p = np.array([x * y, y, z * y])
    col, row = project_point(p, cam)
    lam = cam.image_distance_px
    xd, yd = (col - 320) / lam, (row - 240) / lam
    # the product's correction: x_u = x_d (1 + kappa r_d^2)
    k = 1 + cam.kappa * (xd * xd + yd * yd)
    ps = ccd_rotation(cam) @ p
    assert xd * k == pytest.approx(ps[0] / ps[1], abs=1e-9)
    assert yd * k == pytest.approx(-ps[2] / ps[1], abs=1e-9)


def test_pixel_rays_round_trip(rig: RigConfig) -> None:
    cam = rig.camera
    cols = np.array([0.0, 100.5, 320.0, 639.0, 17.25])
    rows = np.array([0.0, 400.0, 240.0, 479.0, 333.3])
    d = pixel_rays(cols, rows, cam)
    assert np.linalg.norm(d, axis=1) == pytest.approx(np.ones(5))
    px, front = project_points(d * 2.0, cam)
    assert front.all()
    assert px[:, 0] == pytest.approx(cols, abs=1e-6)
    assert px[:, 1] == pytest.approx(rows, abs=1e-6)


def test_points_behind_the_lens_refused(rig: RigConfig) -> None:
    with pytest.raises(ValueError, match="not in front"):
        project_point(np.array([0.0, -1.0, 0.0]), rig.camera)


# ----------------------------------------------------------------------------- the ball
@pytest.mark.parametrize(
    "rel", [(0.0, 0.6, 0.0), (0.15, 1.2, 0.05), (-0.3, 1.5, -0.12), (0.05, 0.4, 0.06)]
)
def test_ball_appears_at_projected_pixel(rig: RigConfig, rel) -> None:
    ren = CameraRenderer(quiet(rig), seed=0)
    ball = LENS + np.array(rel)
    a = coverage(ren, ball)
    m00, uc, vc = moments(a)
    col, row = project_point(np.array(rel), rig.camera)
    assert math.hypot(uc - col, vc - row) < 0.5
    img, truth = ren.render(ball, LENS, 0.0)
    assert truth.centre_px == pytest.approx((col, row))
    assert truth.visible and truth.fully_in_view
    assert truth.area_px == pytest.approx(m00, rel=0.01)
    # what a plain colour threshold sees lands there too
    mm00, muc, mvc = moments(orange_mask(img).astype(float))
    assert math.hypot(muc - col, mvc - row) < 0.5
    assert mm00 == pytest.approx(m00, rel=0.06)


@pytest.mark.parametrize("y", [0.5, 1.0, 2.5])
def test_ball_area_on_optical_axis_matches_pose_equation(rig: RigConfig, y: float) -> None:
    ren = CameraRenderer(quiet(rig), seed=0)
    a = coverage(ren, LENS + np.array([0.0, y, 0.0]))
    lam, r = rig.camera.image_distance_px, rig.ball.radius_m
    # SPEC section 3: Y = sqrt(pi) r lambda_p / sqrt(m00)  <=>  m00 = pi r^2 lambda_p^2 / Y^2
    assert a.sum() == pytest.approx(math.pi * r * r * lam * lam / (y * y), rel=0.03)


def test_off_axis_stretch_grows_the_area(rig: RigConfig) -> None:
    """Appendix A: a ball seen under angle theta is a stretched circle; for an undistorted
    pinhole its area at sensor depth Y is pi r^2 lambda^2 / (Y^2 cos theta) (small r/Y)."""
    cam = rig.camera
    cam.kappa = 0.0
    cam.ccd_rot_z_deg = cam.ccd_rot_x_deg = 0.0
    ren = CameraRenderer(quiet(rig), seed=0)
    y = 1.5
    areas = []
    for u_px in (0.0, 150.0, 290.0):
        x = u_px * y / cam.image_distance_px
        areas.append(coverage(ren, LENS + np.array([x, y, 0.0])).sum())
        theta = math.atan2(x, y)
        assert areas[-1] == pytest.approx(areas[0] / math.cos(theta), rel=0.01)
    assert areas[0] < areas[1] < areas[2]
    assert areas[2] / areas[0] > 1.05


def test_barrel_distortion_shrinks_the_corner_ball(rig: RigConfig) -> None:
    rel = np.array([0.45, 1.5, -0.3])
    rig.camera.ccd_rot_z_deg = rig.camera.ccd_rot_x_deg = 0.0
    flat = rig.model_copy(deep=True)
    flat.camera.kappa = 0.0
    a_barrel = coverage(CameraRenderer(quiet(rig)), LENS + rel)
    a_flat = coverage(CameraRenderer(quiet(flat)), LENS + rel)
    assert a_barrel.sum() < 0.97 * a_flat.sum()
    # and the barrel image sits closer to the centre
    _, uc_b, vc_b = moments(a_barrel)
    _, uc_f, vc_f = moments(a_flat)
    assert math.hypot(uc_b - 320, vc_b - 240) < math.hypot(uc_f - 320, vc_f - 240) - 3


def test_partial_visibility_at_the_border(rig: RigConfig) -> None:
    ren = CameraRenderer(quiet(rig), seed=0)
    cam = rig.camera
    y = 0.8
    # centre projected onto the right border: about half the ball is in view
    d = pixel_rays(np.array([cam.width_px - 0.5]), np.array([240.0]), cam)[0]
    ball = LENS + d / d[1] * y
    _, truth = ren.render(ball, LENS, 0.0)
    full = math.pi * (cam.image_distance_px * rig.ball.radius_m / y) ** 2
    assert truth.visible and not truth.fully_in_view
    assert 0.3 * full < truth.area_px < 0.7 * full
    # far outside: not visible at all
    _, truth = ren.render(LENS + np.array([2.0, 1.0, 0.0]), LENS, 0.0)
    assert not truth.visible and truth.area_px == 0.0


def test_ball_close_to_the_lens_overfills_the_image(rig: RigConfig) -> None:
    ren = CameraRenderer(quiet(rig), seed=0)
    img, truth = ren.render(LENS + np.array([0.0, 0.03, 0.0]), LENS, 0.0)
    assert truth.visible and not truth.fully_in_view
    assert truth.area_px > 0.5 * img.shape[0] * img.shape[1]


# ----------------------------------------------------------------------------- effects
def test_image_format_and_determinism(rig: RigConfig) -> None:
    rig.sim.camera.occlusion_rate = 0.5
    rig.sim.camera.distractor_rate = 0.5
    ball = np.array([0.1, 1.5, 0.2])
    a = CameraRenderer(rig, seed=7)
    b = CameraRenderer(rig, seed=7)
    c = CameraRenderer(rig, seed=8)
    times = [0.0, 0.02, 0.04, 1.5, 3.0]
    ia = [a.render(ball, LENS, t, np.array([0, -9.0, 1.0]))[0] for t in times]
    ib = [b.render(ball, LENS, t, np.array([0, -9.0, 1.0]))[0] for t in reversed(times)][::-1]
    ic = [c.render(ball, LENS, t, np.array([0, -9.0, 1.0]))[0] for t in times]
    for x, y, z in zip(ia, ib, ic, strict=True):
        assert x.shape == (480, 640, 3) and x.dtype == np.uint8
        assert np.array_equal(x, y)  # same seed and time -> same image, any call order
        assert not np.array_equal(x, z)


def test_noise_level_and_switch(rig: RigConfig) -> None:
    quiet(rig)
    img0, _ = CameraRenderer(rig).render(None, LENS, 0.0)
    assert img0.std() == 0.0
    rig.sim.camera.noise_sigma = 4.0
    img, _ = CameraRenderer(rig).render(None, LENS, 0.0)
    assert float((img.astype(float) - img0).std()) == pytest.approx(4.0, rel=0.1)
    img2, _ = CameraRenderer(rig).render(None, LENS, 0.02)
    assert not np.array_equal(img, img2)  # a different noise tile offset per frame


def test_flicker_changes_global_gain(rig: RigConfig) -> None:
    quiet(rig)
    rig.sim.camera.flicker_amplitude = 0.1
    ren = CameraRenderer(rig)
    levels, gains = [], []
    for k in range(40):
        img, truth = ren.render(None, LENS, k / 50)
        levels.append(img.mean())
        gains.append(truth.flicker_gain)
    assert max(gains) - min(gains) > 0.05
    assert max(gains) <= 1.1 + 1e-9 and min(gains) >= 0.9 - 1e-9
    # (0.989: the 4 ms exposure leaves 0.76 of the amplitude, and the plain grey's levels
    # are whole numbers)
    assert np.corrcoef(levels, gains)[0, 1] > 0.98


def test_the_flicker_is_averaged_over_the_exposure(rig: RigConfig) -> None:
    """A 4 ms exposure integrates 100 Hz flicker: its amplitude is A sin(pi f e) / (pi f e),
    0.76 A (it was sampled at the mid-exposure instant: the full A); an instantaneous
    exposure keeps the full A."""
    import math

    quiet(rig)
    fx = rig.sim.camera
    fx.flicker_amplitude, fx.flicker_hz = 0.1, 100.3

    def amplitude(exposure_s: float) -> float:
        fx.exposure_s = exposure_s
        ren = CameraRenderer(rig)
        gains = [ren.render(None, LENS, k / 997.0)[1].flicker_gain for k in range(400)]
        return (max(gains) - min(gains)) / 2

    x = math.pi * 100.3 * 0.004
    assert amplitude(0.004) == pytest.approx(0.1 * math.sin(x) / x, rel=0.01)
    assert amplitude(0.0) == pytest.approx(0.1, rel=0.01)


def test_motion_blur_smears_along_the_motion(rig: RigConfig) -> None:
    quiet(rig)
    rig.sim.camera.motion_blur = True
    ren = CameraRenderer(rig)
    ball = LENS + np.array([0.0, 1.0, 0.0])
    still, _ = ren.render(ball, LENS, 0.0, np.zeros(3))
    fast, t1 = ren.render(ball, LENS, 0.0, np.array([12.0, 0.0, 0.0]))
    m0, m1 = orange_mask(still), orange_mask(fast)
    w0 = np.ptp(np.nonzero(m0.any(axis=0))[0])
    h0 = np.ptp(np.nonzero(m0.any(axis=1))[0])
    w1 = np.ptp(np.nonzero(m1.any(axis=0))[0])
    h1 = np.ptp(np.nonzero(m1.any(axis=1))[0])
    assert t1.blur_px == pytest.approx(12.0 * 0.004 / 1.0 * rig.camera.image_distance_px, rel=0.1)
    assert w1 > w0 + 0.3 * t1.blur_px and h1 <= h0 + 1
    # blur spreads the ball's light, it does not create or remove it: sum of (R - B) excess
    def excess(img):
        return float((img[..., 2].astype(float) - img[..., 0]).sum())
    assert excess(fast) == pytest.approx(excess(still), rel=0.03)
    # the lens moving with the ball: no relative motion, no blur
    same, _ = ren.render(ball, LENS, 0.0, np.array([12.0, 0, 0]), np.array([12.0, 0, 0]))
    assert np.array_equal(same, still)
    rig.sim.camera.motion_blur = False
    off, _ = CameraRenderer(rig).render(ball, LENS, 0.0, np.array([12.0, 0.0, 0.0]))
    assert np.array_equal(off, still)


def test_occlusion_rate_switch(rig: RigConfig) -> None:
    quiet(rig)
    ball = LENS + np.array([0.0, 0.8, 0.0])
    rig.sim.camera.occlusion_rate = 0.3
    ren = CameraRenderer(rig, seed=2)
    fr = [ren.render(ball, LENS, k / 50)[1].occluded_fraction for k in range(100)]
    occluded = [f for f in fr if f > 0]
    assert 15 < len(occluded) < 100
    assert all(0 < f < 1 for f in occluded)
    # an occluded frame shows fewer orange pixels than the truth area
    k = next(i for i, f in enumerate(fr) if f > 0.2)
    img, truth = ren.render(ball, LENS, k / 50)
    assert orange_mask(img).sum() < (1 - 0.1) * truth.area_px
    rig.sim.camera.occlusion_rate = 0.0
    ren = CameraRenderer(rig, seed=2)
    assert all(ren.render(ball, LENS, k / 50)[1].occluded_fraction == 0 for k in range(100))


def test_distractors_fixed_in_the_world(rig: RigConfig) -> None:
    rig.sim.camera.noise_sigma = 0.0
    rig.sim.camera.distractor_rate = 1.0
    ren = CameraRenderer(rig, seed=4)
    _, t_a = ren.render(None, LENS, 0.10)
    _, t_b = ren.render(None, LENS + np.array([0.05, 0.0, 0.0]), 0.12)  # same window
    assert t_a.distractors_px and t_b.distractors_px
    # camera moved right -> the world-fixed distractor moves left in the image
    assert t_b.distractors_px[0][0] < t_a.distractors_px[0][0] - 1
    rig.sim.camera.distractor_rate = 0.0
    ren = CameraRenderer(rig, seed=4)
    assert not any(ren.render(None, LENS, t)[1].distractors_px for t in np.arange(0, 10, 0.5))


def test_scene_moves_with_the_lens(rig: RigConfig) -> None:
    """Eye-in-hand: raising the camera lowers the table in the image (the horizontal camera
    sees only ~10 deg below the horizon, so from high up the table leaves the view)."""
    rig.sim.camera.noise_sigma = 0.0
    rig.sim.camera.flicker_amplitude = 0.0
    rig.sim.camera.distractor_rate = 0.0
    ren = CameraRenderer(rig)
    hi, _ = ren.render(None, np.array([0.0, 0.0, 0.22]), 0.0)
    lo, _ = ren.render(None, np.array([0.0, 0.0, 0.1]), 0.0)
    assert not np.array_equal(hi, lo)
    # rows whose centre column is table-top blue (B >> R)
    def table_rows(img):
        col = img[:, 320].astype(int)
        return np.nonzero((col[:, 0] - col[:, 2]) > 40)[0]
    assert table_rows(lo).size > table_rows(hi).size > 0

    # the net's white top tape (Z = z_table + 0.1525 at the net) drops by
    # lambda_p (tan(atan(dz_hi / y_net)) - tan(...dz_lo...)) when the camera rises
    def tape_row(img):
        return int(np.nonzero((img[:, 200] > 215).all(axis=1))[0][0])
    z_tape = rig.table.z_surface_m + rig.table.net_height_m
    expect = rig.camera.image_distance_px * (0.22 - 0.1) / rig.table.net_y_m
    assert tape_row(hi) - tape_row(lo) == pytest.approx(expect, abs=4)
    assert z_tape < 0.1


@pytest.mark.parametrize("y", [0.15, 0.09])
def test_close_ball_on_the_coarse_grid_keeps_its_area(rig: RigConfig, y: float) -> None:
    """A close ball (tens of thousands of pixels) is ray-cast on a coarser grid to bound
    the cost; area and centroid match the full-resolution cast, and the area follows the
    exact cone pi lambda^2 r^2 / (Y^2 - r^2) (within the off-axis stretch)."""
    ren = CameraRenderer(quiet(rig), seed=0)
    fine = CameraRenderer(rig, seed=0)
    fine.PIXEL_SAMPLE_BUDGET = 10**9
    r, lam = rig.ball.radius_m, rig.camera.image_distance_px
    ball = LENS + np.array([0.0, y, 0.0])
    a, a_fine = coverage(ren, ball), coverage(fine, ball)
    _, truth = ren.render(ball, LENS, 0.0)
    assert a.sum() == pytest.approx(a_fine.sum(), rel=0.005)
    _, uc, vc = moments(a)
    _, uf, vf = moments(a_fine)
    assert math.hypot(uc - uf, vc - vf) < 0.2
    expect = math.pi * lam**2 * r**2 / (y * y - r * r)
    if truth.fully_in_view:
        assert a.sum() == pytest.approx(expect, rel=0.03)
    else:
        assert a.sum() < expect
    assert truth.area_px == pytest.approx(a.sum(), rel=0.02)


def test_renders_from_anywhere_in_the_workspace(rig: RigConfig) -> None:
    """Lens positions over the workspace and the stroke (the table's near edge then lies
    below/behind the lens: near-plane clipping) all give valid frames."""
    ren = CameraRenderer(rig, seed=3)
    ws = rig.workspace
    for x in (ws.x_min_m, 0.0, ws.x_max_m):
        for y in (ws.y_min_m, ws.y_max_m + rig.robot.stroke_depth_m):
            for z in (ws.z_min_m, ws.z_max_m):
                lens = np.array([x, y, z]) + np.array(rig.camera.lens_offset_m)
                img, truth = ren.render(lens + np.array([0.05, 0.8, 0.02]), lens, 0.3)
                assert img.shape == (480, 640, 3)
                assert truth.visible and truth.fully_in_view
                assert 40 < img.mean() < 230


@pytest.mark.parametrize("ball,vel", [((0.0, 2.0, 0.12), None), ((0.3, 1.5, 0.3), None),
                                      ((0.2, 1.2, 0.0), (3.0, -7.0, 0.0))])
def test_the_ball_is_composited_without_a_quantisation_bias(ball, vel):
    """Blended and shaded pixels are rounded to the nearest level: the coverage integral
    unmixed from a noiseless image matches the alpha the renderer drew to 0.4 % (truncation
    darkened each of them by half a level: +0.9 % on this dark background)."""
    from core.sim.camera import BALL_BGR
    from core.vision.coverage import coverage_area

    cfg = RigConfig()
    fx = cfg.sim.camera
    fx.noise_sigma = fx.flicker_amplitude = fx.distractor_rate = fx.occlusion_rate = 0.0
    fx.render_background = False
    lens = np.asarray(cfg.calibration.lens_offset_m)
    img, truth = CameraRenderer(cfg, seed=1).render(
        np.array(ball), lens, 0.0, None if vel is None else np.array(vel))
    ballish = np.abs(img.astype(int) - img[0, 0].astype(int)).sum(axis=2) > 40
    _n, lab, st, _ = cv2.connectedComponentsWithStats(ballish.astype(np.uint8))
    blob = lab == 1 + int(np.argmax(st[1:, cv2.CC_STAT_AREA]))
    a = coverage_area(img, blob, blob, BALL_BGR / np.linalg.norm(BALL_BGR))
    assert a == pytest.approx(truth.area_px, rel=0.004)


def test_reference_markers_are_drawn_where_they_project(rig: RigConfig, marker_rig) -> None:
    """The hall's reference markers (sim.reference): spheres at their projection; none by
    default (the default hall renders as it always did)."""
    _, plain = CameraRenderer(rig, seed=0).render(None, LENS, 0.0)
    assert plain.markers == []
    ren = CameraRenderer(quiet(marker_rig), seed=0)
    img, truth = ren.render(None, LENS, 0.0)
    assert len(truth.markers) == 2
    for p, m in zip(marker_rig.sim.reference.markers_xyz_m, truth.markers, strict=True):
        col, row = project_point(np.asarray(p) - LENS, rig.camera)
        assert m.centre_px == pytest.approx((col, row))
        assert m.fully_in_view
        d = np.linalg.norm(np.asarray(p) - LENS)
        r_px = rig.camera.image_distance_px * marker_rig.sim.reference.radius_m / d
        assert m.area_px == pytest.approx(np.pi * r_px**2, rel=0.15)
        b, g, r = (int(v) for v in img[round(row), round(col)])
        assert g < 20 and b > 100 and r > 100  # magenta
