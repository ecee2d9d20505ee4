"""Calibration objects: known answers for lambda_p (bar), kappa (checkerboard) and the
optical-axis pixel (markers seen while the lens moves along +Y)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.config import RigConfig
from core.sim.camera import optical_axis_pixel, pixel_rays
from core.sim.scene_objects import (
    BRIGHT,
    DARK,
    board_rotation,
    render_bar,
    render_checkerboard,
    render_markers,
)


def test_bar_gives_image_distance(rig: RigConfig) -> None:
    length, dist = 0.5, 1.5
    view = render_bar(rig, length, dist, supersample=4)
    img = view.image[..., 0].astype(float)
    # the bar is centred on the sensor axis = the image centre row
    cov = (img[240] - DARK) / (BRIGHT - DARK)
    l_px = float(cov.sum())
    # lambda_p = L'c Yc / Lc (barrel distortion shortens the bar a little: < 0.5 %)
    lam = l_px * dist / length
    assert lam == pytest.approx(rig.camera.image_distance_px, rel=0.005)
    assert lam < rig.camera.image_distance_px
    assert np.linalg.norm(view.features_px[1] - view.features_px[0]) == pytest.approx(l_px, abs=0.3)
    # without distortion it is exact
    rig.camera.kappa = 0.0
    img = render_bar(rig, length, dist, supersample=4).image[..., 0].astype(float)
    lam0 = float(((img[240] - DARK) / (BRIGHT - DARK)).sum()) * dist / length
    assert lam0 == pytest.approx(rig.camera.image_distance_px, rel=0.001)


def test_bar_refuses_nonsense(rig: RigConfig) -> None:
    with pytest.raises(ValueError, match="must be > 0"):
        render_bar(rig, -1.0, 1.0)


def _find_corners(img: np.ndarray, pattern: tuple[int, int]) -> np.ndarray:
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    ok, corners = cv2.findChessboardCorners(grey, pattern)
    assert ok
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    corners = cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), crit)
    return corners.reshape(-1, 2)


def _match(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """OpenCV may list the corners in reverse order; compare in the order that fits."""
    if np.linalg.norm(found[0] - truth[0]) > np.linalg.norm(found[0] - truth[-1]):
        found = found[::-1]
    return found


def test_checkerboard_corners_where_projected(rig: RigConfig) -> None:
    view = render_checkerboard(rig, np.array([0.05, 0.9, -0.02]),
                               board_rotation(tilt_x_deg=20, tilt_z_deg=-15, roll_deg=5))
    found = _match(_find_corners(view.image, (9, 6)), view.features_px)
    err = found - view.features_px
    assert np.abs(err.mean(axis=0)).max() < 0.05  # unbiased
    assert np.linalg.norm(err, axis=1).max() < 0.35  # cornerSubPix on 8-bit anti-aliasing


def test_checkerboard_calibration_recovers_distortion(rig: RigConfig) -> None:
    """cv2.calibrateCamera on rendered boards: focal length = lambda_p, and OpenCV's k1
    (x_d = x_u (1 + k1 r_u^2 + ...)) is -kappa to first order (ours: x_u = x_d (1 + kappa
    r_d^2) => x_d = x_u (1 - kappa r_u^2 + 3 kappa^2 r_u^4 ...))."""
    # (target pixel of the board centre, depth along the ray, tilts) spread over the image
    poses = [((320, 240), 0.8, (0, 0, 0)), ((190, 150), 0.8, (25, -20, 10)),
             ((450, 330), 0.8, (-25, 20, -10)), ((450, 150), 0.85, (15, 25, 0)),
             ((190, 330), 0.85, (-20, -25, 20)), ((320, 160), 0.75, (30, 0, -5)),
             ((320, 330), 0.75, (-30, 10, 5))]
    obj_pts, img_pts = [], []
    for (col, row), depth, (tx, tz, rr) in poses:
        d = pixel_rays(np.array([col]), np.array([row]), rig.camera)[0]
        view = render_checkerboard(rig, d / d[1] * depth, board_rotation(tx, tz, rr),
                                   square_m=0.025, supersample=2)
        found = _match(_find_corners(view.image, (9, 6)), view.features_px)
        obj_pts.append(view.object_points.astype(np.float32))
        img_pts.append(found.astype(np.float32))
    lam = rig.camera.image_distance_px
    k0 = np.array([[lam, 0, 320.0], [0, lam, 240.0], [0, 0, 1]])
    flags = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT
             | cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_ZERO_TANGENT_DIST
             | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3)  # one radial coefficient, like the seed
    rms, k, dist, _, _ = cv2.calibrateCamera(obj_pts, img_pts, (640, 480), k0, np.zeros(5),
                                             flags=flags)
    assert rms < 0.25
    assert k[0, 0] == pytest.approx(lam, rel=0.005)
    assert dist.ravel()[0] == pytest.approx(-rig.camera.kappa, rel=0.1)


def test_markers_find_the_optical_axis_pixel(rig: RigConfig) -> None:
    """Move the lens forward along +Y: the marker on the robot-Y line through the lens keeps
    its pixel (the optical-axis pixel); the others move away from it."""
    lens0 = np.array([0.1, 0.0, 0.3])
    xs, zs = np.meshgrid([-0.4, 0.0, 0.4], [-0.3, 0.0, 0.3])
    markers = np.stack([lens0[0] + xs.ravel(), np.full(9, 2.5), lens0[2] + zs.ravel()], 1)
    _img0, px0 = render_markers(rig, markers, lens0)
    img1, px1 = render_markers(rig, markers, lens0 + np.array([0.0, 0.4, 0.0]))
    axis = np.array(optical_axis_pixel(rig.camera))
    centre = 4  # the marker straight ahead of the lens
    assert px0[centre] == pytest.approx(axis, abs=1e-6)
    assert px1[centre] == pytest.approx(axis, abs=1e-6)
    for i in range(9):
        if i != centre:
            r0, r1 = np.linalg.norm(px0[i] - axis), np.linalg.norm(px1[i] - axis)
            assert r1 > r0 * 1.1
    # the rendered blob sits on the true projection
    g = img1[..., 0].astype(float) - DARK
    r, c = round(axis[1]), round(axis[0])
    win = g[r - 12:r + 13, c - 12:c + 13]
    rows, cols = np.mgrid[r - 12:r + 13, c - 12:c + 13]
    assert (win * cols).sum() / win.sum() == pytest.approx(axis[0], abs=0.1)
    assert (win * rows).sum() / win.sum() == pytest.approx(axis[1], abs=0.1)
    assert np.isfinite(px1).all()
