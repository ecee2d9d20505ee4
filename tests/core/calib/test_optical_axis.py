"""(u_n, v_n) from a forward move (truth: the CCD rotation of the simulated camera)."""

import numpy as np
import pytest

from core.calib.optical_axis import (
    FORWARD_MOVE_POSES_M,
    optical_axis,
    optical_axis_from_forward_moves,
    optical_axis_from_marker_images,
)
from core.calib.result import CalibrationError
from core.sim.camera import image_centre, optical_axis_pixel, project_points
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


# ------------------------------------------------------------ the live forward moves
def _forward_moves(rig, ball, misses):
    """Robot reports, the ball's exact pixel and depth at FORWARD_MOVE_POSES_M (the after
    poses off their line by ``misses``), the lens at robot + the physical lens offset."""
    poses = np.array(FORWARD_MOVE_POSES_M, dtype=float)
    poses[1::2, 0] += misses[:, 0]
    poses[1::2, 2] += misses[:, 1]
    rel = ball - (poses + np.asarray(rig.camera.lens_offset_m))
    px, front = project_points(rel, rig.camera)
    assert front.all()
    return poses, px, rel[:, 1]


def test_forward_moves_of_a_still_ball_give_the_axis_and_take_off_sideways_misses(rig):
    rig.camera.ccd_rot_z_deg = 1.0  # the physical camera; the calibration believes 2.7
    ax = np.array(optical_axis_pixel(rig.camera)) - np.array(image_centre(rig.camera))
    assert np.linalg.norm(ax - np.array(rig.calibration.optical_axis_px)) > 20
    ball = np.array([0.0, 1.05, 0.33])
    cam, cal = rig.camera, rig.calibration
    misses = np.array([[0.004, -0.003], [-0.005, 0.002], [0.003, 0.005], [-0.002, -0.004]])
    poses, px, depth = _forward_moves(rig, ball, misses)
    res = optical_axis_from_forward_moves(poses, px, depth, cam.width_px, cam.height_px,
                                          cal.image_distance_px, cal.kappa)
    assert res.accepted, res.reason
    assert np.linalg.norm(np.array(res.value) - ax) < 0.5
    assert res.details["max_sideways_m"] == pytest.approx(np.hypot(*misses.T).max())
    # the same pixels taken as if the moves were straight: several px off
    straight = poses.copy()
    straight[1::2, [0, 2]] = straight[0::2, [0, 2]]
    raw = optical_axis_from_forward_moves(straight, px, depth, cam.width_px, cam.height_px,
                                          cal.image_distance_px, cal.kappa)
    assert np.linalg.norm(np.array(raw.value) - ax) > 2.0


def test_forward_moves_that_are_not_forward_or_not_pairs_are_refused(rig):
    ball = np.array([0.0, 1.05, 0.33])
    cam, cal = rig.camera, rig.calibration
    poses, px, depth = _forward_moves(rig, ball, np.zeros((4, 2)))
    args = (cam.width_px, cam.height_px, cal.image_distance_px, cal.kappa)
    with pytest.raises(CalibrationError, match="pairs of poses"):
        optical_axis_from_forward_moves(poses[:7], px[:7], depth[:7], *args)
    short = poses.copy()
    short[3, 1] = short[2, 1] + 0.01
    with pytest.raises(CalibrationError, match=r"pair 1: the robot moved 0\.010 m forward"):
        optical_axis_from_forward_moves(short, px, depth, *args)
    wide = poses.copy()
    wide[5, 0] += 0.03
    with pytest.raises(CalibrationError, match=r"pair 2: .* sideways"):
        optical_axis_from_forward_moves(wide, px, depth, *args)
    bad = depth.copy()
    bad[0] = np.nan
    with pytest.raises(CalibrationError, match="not finite"):
        optical_axis_from_forward_moves(poses, px, bad, *args)
