"""The lens position from the fixed reference markers (core.pose.reference)."""

from __future__ import annotations

import numpy as np
import pytest

from core.pose.reference import ReferenceLocator, triangulate
from core.sim.camera import CameraRenderer


def test_triangulation_of_exact_rays_gives_the_lens():
    lens = np.array([0.3, 0.05, 0.4])
    pts = np.array([[-0.55, 4.1, 0.35], [0.15, 4.1, 1.05], [0.6, 3.5, 0.2]])
    dirs = (pts - lens) / np.linalg.norm(pts - lens, axis=1)[:, None]
    got, s, res = triangulate(pts[:2], dirs[:2])
    np.testing.assert_allclose(got, lens, atol=1e-9)
    np.testing.assert_allclose(s, np.linalg.norm(pts[:2] - lens, axis=1), atol=1e-9)
    assert res < 1e-9
    # a ray off by 1 mrad no longer meets the others: the residual says so
    bent = dirs.copy()
    bent[2] = bent[2] + np.array([1e-3, 0, 0])
    _, _, res = triangulate(pts, bent / np.linalg.norm(bent, axis=1)[:, None])
    assert res > 2e-4


def _lens_positions(cfg, n, seed):
    rng = np.random.default_rng(seed)
    ws = cfg.workspace
    lo = np.asarray(cfg.calibration.lens_offset_m)
    for _ in range(n):
        p = np.array([rng.uniform(ws.x_min_m, ws.x_max_m), rng.uniform(ws.y_min_m, ws.y_max_m),
                      rng.uniform(ws.z_min_m, ws.z_max_m)])
        yield p + lo, rng.normal(0.0, 1.5, 3)


def test_the_rendered_markers_place_the_lens_within_millimetres(marker_rig):
    """Anywhere in the workspace, the lens moving at up to ~4 m/s (motion blur), noise and
    flicker on, nothing but the image and the surveyed marker places: sideways (X, Z) each
    fix within 6 mm, rms <= 2 mm (the robot's reports through the calibrated delay give
    1-2 mm); along the view (Y, the rays' depth: ~D^2 sigma_theta / b) within 2.5 cm, rms
    <= 6 mm."""
    ren = CameraRenderer(marker_rig, seed=3)
    loc = ReferenceLocator(marker_rig)
    errs = []
    for i, (lens, v) in enumerate(_lens_positions(marker_rig, 40, 1)):
        img, truth = ren.render(None, lens, 0.5 * i, None, v)
        assert all(m is not None and m.fully_in_view for m in truth.markers)
        fix = loc.locate(img, 0.5 * i)  # no guess: the whole image is searched
        assert fix is not None, loc.last_reject
        assert fix.n_markers == 2
        errs.append(fix.lens_xyz_robot - lens)
    e = np.abs(np.array(errs))
    np.testing.assert_array_less(e.max(axis=0), [0.006, 0.025, 0.006])
    np.testing.assert_array_less(np.sqrt((e**2).mean(axis=0)), [0.002, 0.006, 0.002])


def test_a_moving_lens_is_followed_in_its_search_windows(marker_rig):
    """At 50 Hz along a sweep of the workspace (0.7 m at 1 Hz: 4.4 m/s at its middle) each
    image is searched only about the previous fix's marker places, and every image gives a
    fix."""
    ren = CameraRenderer(marker_rig, seed=4)
    loc = ReferenceLocator(marker_rig)
    lo = np.asarray(marker_rig.calibration.lens_offset_m)
    windows = []
    orig = loc.sets.find

    def find(img, lo_m00, hi_m00, win=None):
        windows.append(win)
        return orig(img, lo_m00, hi_m00, win)

    loc.sets.find = find
    for k in range(60):
        t = k * 0.02
        w = 2 * np.pi * t
        lens = np.array([0.7 * np.sin(w), 0.1, 0.25 + 0.3 * np.sin(1.3 * w)]) + lo
        v = np.array([0.7 * 2 * np.pi * np.cos(w), 0.0, 0.3 * 2.6 * np.pi * np.cos(1.3 * w)])
        img, _ = ren.render(None, lens, t, None, v)
        fix = loc.locate(img, t)
        assert fix is not None, (k, loc.last_reject)
        np.testing.assert_array_less(np.abs(fix.lens_xyz_robot - lens), [0.006, 0.025, 0.006])
    assert windows[0] is None and all(w is not None and len(w) == 2 for w in windows[1:])


def test_a_ball_in_front_of_a_marker_gives_no_fix_and_says_why(marker_rig):
    ren = CameraRenderer(marker_rig, seed=3)
    loc = ReferenceLocator(marker_rig)
    lens = loc.park_lens.copy()
    m0 = np.asarray(marker_rig.reference.markers_xyz_m[0])
    ball = lens + 0.4 * (m0 - lens)  # on the line of sight, 1.6 m out: it hides the marker
    img, _ = ren.render(ball, lens, 0.0)
    assert loc.locate(img, 0.0) is None
    assert loc.last_reject == "only marker 1 in view (two are needed)"


def test_no_markers_in_the_hall_gives_no_fix(rig, marker_rig):
    img, _ = CameraRenderer(rig, seed=3).render(None, np.array([0.0, 0.0, 0.32]), 0.0)
    loc = ReferenceLocator(marker_rig)
    assert loc.locate(img, 0.0) is None
    assert loc.last_reject == "no marker in view"


def test_a_mis_surveyed_marker_is_not_trusted(marker_rig):
    """The product believes marker 1 stands 15 cm left of where it is: the two rays no
    longer meet (refused by reference.max_residual_m), so the image gives no fix."""
    ren = CameraRenderer(marker_rig, seed=3)
    cfg = marker_rig.model_copy(deep=True)
    m = [list(p) for p in cfg.reference.markers_xyz_m]
    m[1][0] -= 0.15
    cfg.reference.markers_xyz_m = tuple(tuple(p) for p in m)
    loc = ReferenceLocator(cfg)
    img, _ = ren.render(None, loc.park_lens, 0.0)
    assert loc.locate(img, 0.0) is None
    assert "miss each other" in loc.last_reject and "max_residual_m" in loc.last_reject


def test_a_jump_from_the_previous_fix_is_not_trusted(marker_rig):
    """A fix 20 ms after another one 30 cm away (a robot cannot move so fast; here: the
    markers of another image) is refused by reference.max_jump_m."""
    ren = CameraRenderer(marker_rig, seed=3)
    loc = ReferenceLocator(marker_rig)
    lens = loc.park_lens.copy()
    img, _ = ren.render(None, lens, 0.0)
    assert loc.locate(img, 0.0) is not None
    img2, _ = ren.render(None, lens + np.array([0.3, 0.0, 0.0]), 0.02)
    loc.rcfg = loc.rcfg.model_copy(update={"search_half_px": 200.0})  # still found
    assert loc.locate(img2, 0.02) is None
    assert "moved 30 cm" in loc.last_reject
    # later than the jump window, the same image is trusted again
    assert loc.locate(img2, 0.5) is not None


@pytest.mark.parametrize("garbage", [np.zeros((480, 640), np.uint8),
                                     np.zeros((480, 640, 3), np.float32)])
def test_garbage_images_raise_a_clear_error(marker_rig, garbage):
    with pytest.raises(ValueError):
        ReferenceLocator(marker_rig).locate(garbage, 0.0)


def test_a_wrong_guess_without_a_previous_fix_still_finds_the_markers(marker_rig):
    """The robot's reports 40 cm off (the markers' windows about them miss): with no fix to
    go by, the whole image is searched and the lens found where it is."""
    ren = CameraRenderer(marker_rig, seed=3)
    loc = ReferenceLocator(marker_rig)
    lens = loc.park_lens + np.array([0.5, 0.0, 0.2])
    img, _ = ren.render(None, lens, 0.0)
    fix = loc.locate(img, 0.0, lens_guess=lens + np.array([-0.4, 0.0, 0.0]))
    assert fix is not None, loc.last_reject
    np.testing.assert_array_less(np.abs(fix.lens_xyz_robot - lens), [0.006, 0.025, 0.006])
