"""Single-set criteria, features, moment ellipse, circle through a cut outline."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from core.frames import BallFeatures
from core.vision.blobs import Blob, find_blobs
from core.vision.features import (
    blob_features,
    check_features,
    fit_circle,
    moment_ellipse,
    single_set_ok,
    visible_outline_circle,
)


def _disc(r: float, shape=(100, 100), c=(50.0, 50.0)) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    cv2.circle(m, (round(c[0] * 16), round(c[1] * 16)), round(r * 16), 255, -1, cv2.LINE_8, 4)
    return m


def test_disc_passes_both_criteria_and_line_fails_fill():
    (disc,) = find_blobs(_disc(8))
    assert single_set_ok(disc, 15.0, 0.75)
    line = np.zeros((50, 50), np.uint8)
    line[20:23, 5:45] = 255  # 120 px, bounding box 39 wide: (0.75*39)^2 = 855 > 120
    (lb,) = find_blobs(line)
    assert not single_set_ok(lb, 15.0, 0.75)


def test_small_set_fails_m00():
    m = np.zeros((10, 10), np.uint8)
    m[2:5, 2:5] = 255  # 9 px
    (b,) = find_blobs(m)
    assert not single_set_ok(b, 15.0, 0.75) and single_set_ok(b, 8.0, 0.75)


def test_features_and_nan_guard():
    b = Blob(50.0, 10.0, 20.0, 5, 14, 18, 22)
    f = blob_features(b)
    assert (f.m00, f.col_c, f.row_c, f.w_bb_px, f.h_bb_px) == (50.0, 10.0, 20.0, 9.0, 4.0)
    with pytest.raises(ValueError, match="non-finite"):
        check_features(BallFeatures(math.nan, 1, 1, 1, 1))
    with pytest.raises(ValueError, match="m00 > 0"):
        check_features(BallFeatures(0.0, 1, 1, 1, 1))


def test_moment_ellipse_of_known_ellipse():
    m = np.zeros((100, 100), np.uint8)
    cv2.ellipse(m, (50, 50), (30, 10), 30, 0, 360, 255, -1)
    e = moment_ellipse(m)
    # seed eqs. 3.11-3.12 give the semi-axes of the equivalent ellipse
    assert e.a_px == pytest.approx(30, rel=0.05) and e.b_px == pytest.approx(10, rel=0.1)
    assert math.degrees(e.angle_rad) == pytest.approx(30, abs=2)
    assert moment_ellipse(np.zeros((5, 5), np.uint8)) is None


def test_fit_circle_exact_points():
    t = np.linspace(0, 2, 40)
    pts = np.column_stack([30 + 12 * np.cos(t), 40 + 12 * np.sin(t)])
    c = fit_circle(pts)
    assert (c.col_c, c.row_c, c.radius_px) == pytest.approx((30, 40, 12), abs=1e-9)
    assert fit_circle(pts[:3]) is None


def test_circle_through_outline_cut_by_border():
    # a disc of radius 20 centred 8 px outside the left edge of a 100x100 image
    full = _disc(20, shape=(100, 140), c=(32.0, 50.0))
    img = np.ascontiguousarray(full[:, 40:])  # image columns start at full col 40
    (b,) = find_blobs(img)
    assert b.touches_border(100, 100)
    sub = img[b.row_min:b.row_max + 1, b.col_min:b.col_max + 1]
    c = visible_outline_circle(sub, (b.col_min, b.row_min), 100, 100)
    assert c.col_c == pytest.approx(-8, abs=0.7) and c.row_c == pytest.approx(50, abs=0.5)
    assert c.radius_px == pytest.approx(20, abs=0.7)
    # the truncated m00 underestimates the area badly; the circle does not
    assert b.m00 < 0.8 * math.pi * 20**2


def _stadium(r: float, length: float, angle_deg: float) -> np.ndarray:
    """A disc of radius r swept over ``length`` px at ``angle_deg`` (supersampled)."""
    ss = 8
    n = 160 * ss
    yy, xx = np.mgrid[0:n, 0:n] / ss + 0.5 / ss
    d = np.array([math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
    px, py = xx - 80, yy - 80
    t = np.clip(px * d[0] + py * d[1], -length / 2, length / 2)
    inside = (px - t * d[0]) ** 2 + (py - t * d[1]) ** 2 <= r * r
    cover = inside.reshape(160, ss, 160, ss).mean(axis=(1, 3))
    return (cover >= 0.5).astype(np.uint8)


@pytest.mark.parametrize(("r", "length", "angle"), [(6, 6, 0), (6, 12, 30), (10, 10, 70),
                                                    (15, 20, 100)])
def test_deblurred_area_recovers_the_disc_of_a_streak(r, length, angle):
    from core.vision.features import deblurred_area

    m = _stadium(r, length, angle)
    assert m.sum() > 1.2 * math.pi * r * r  # the streak is much larger than the ball
    assert deblurred_area(m) == pytest.approx(math.pi * r * r, rel=0.06)


def test_deblurred_area_leaves_a_round_set_alone():
    from core.vision.features import deblurred_area

    assert deblurred_area(_stadium(8, 0, 0)) is None  # round: nothing to correct
    assert deblurred_area(np.zeros((5, 5), np.uint8)) is None


def test_a_blur_streak_is_not_taken_for_a_ball_cut_by_a_chord():
    """A streak fills less than 0.85 of the circle through its hull, like a ball half
    hidden: it was measured by that circle, 10-25 % too near. Its hull vertices miss the
    circle (a stadium, not an arc); a chord-cut disc's lie on it."""
    from core.vision.features import hull_circle

    streak = np.zeros((60, 90), np.uint8)
    cv2.circle(streak, (25, 30), 10, 1, -1)
    cv2.circle(streak, (60, 30), 10, 1, -1)
    cv2.rectangle(streak, (25, 20), (60, 40), 1, -1)
    assert hull_circle(streak, (0, 0)) is None
    cut = np.zeros((60, 60), np.uint8)
    cv2.circle(cut, (30, 30), 15, 1, -1)
    cut[:, 38:] = 0  # a foreground edge hides the right third
    c = hull_circle(cut, (0, 0))
    assert c is not None and abs(c.radius_px - 15.5) < 1.5 and abs(c.col_c - 30) < 1.5
