"""Optical-axis pixel from a forward move, and the CCD rotations it implies."""

from __future__ import annotations

import numpy as np
import pytest

from core.config import load_config
from core.pose.optical_axis import (
    ccd_matrix,
    ccd_rotations_deg,
    focus_of_expansion,
    optical_axis_from_forward_move,
)
from core.sim.camera import optical_axis_pixel, project_points


def test_focus_of_expansion_of_radial_motion():
    rng = np.random.default_rng(0)
    foe = np.array([12.0, -7.0])
    p = rng.uniform(-100, 100, (20, 2))
    q = foe + (p - foe) * 1.3
    assert focus_of_expansion(p, q) == pytest.approx(tuple(foe), abs=1e-9)
    with pytest.raises(ValueError, match="parallel"):
        focus_of_expansion(p[:2], p[:2] + np.array([[1.0, 0.0], [1.0, 0.0]]))
    with pytest.raises(ValueError, match="moved"):
        focus_of_expansion(p, p)


def test_recovers_the_renderers_optical_axis_and_rotations():
    cfg = load_config()
    cam = cfg.camera
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-1, 1, 30), rng.uniform(2, 4, 30), rng.uniform(-.6, .6, 30)])
    before, _ = project_points(pts, cam)
    after, _ = project_points(pts - [0, 0.3, 0], cam)  # lens 0.3 m forward
    un, vn = optical_axis_from_forward_move(before, after, cam.width_px, cam.height_px,
                                            cam.image_distance_px, cam.kappa)
    col, row = optical_axis_pixel(cam)
    assert (un, vn) == pytest.approx((col - 320, row - 240), abs=1e-6)
    rz, rx = ccd_rotations_deg(un, vn, cam.image_distance_px, cam.kappa)
    assert (rz, rx) == pytest.approx((cam.ccd_rot_z_deg, cam.ccd_rot_x_deg), abs=1e-6)


def test_ccd_matrix_maps_robot_y_onto_the_axis_ray():
    m = ccd_matrix(np.radians(2.7), np.radians(4.9))
    s = m @ np.array([0.0, 1.0, 0.0])
    assert s[0] / s[1] == pytest.approx(np.tan(np.radians(2.7)))
    assert np.allclose(m @ m.T, np.eye(3))
