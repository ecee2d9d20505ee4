"""core.vision.split: a shaded ball in front of a flat look-alike of its colour is split out
of the merged pixel set; a flat patch alone, or a lone shaded ball, is left whole."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from core.vision.split import shading_split

BALL_BGR = np.array([20.0, 110.0, 240.0])
PATCH_BGR = (30, 115, 240)  # a flat orange look-alike (a shirt patch)
BACKGROUND = (150, 160, 165)
#: toward the light, image axes (x right, y down, z toward the camera)
LIGHT = np.array([-0.25, -0.86, 0.45]) / np.linalg.norm([-0.25, -0.86, 0.45])
CONTRAST, FLAT, MIN_PX = 0.06, 0.75, 60.0


def draw_shaded_ball(img: np.ndarray, col: float, row: float, rad: float) -> np.ndarray:
    """A Lambert-shaded sphere (ambient 0.62 + 0.38 max(n . l, 0)); returns its disc mask."""
    yy, xx = np.mgrid[: img.shape[0], : img.shape[1]]
    nx, ny = (xx - col) / rad, (yy - row) / rad
    disc = nx * nx + ny * ny <= 1.0
    nz = np.sqrt(np.clip(1.0 - nx * nx - ny * ny, 0.0, 1.0))
    lam = nx * LIGHT[0] + ny * LIGHT[1] + nz * LIGHT[2]
    shade = 0.62 + 0.38 * np.maximum(lam, 0.0)
    img[disc] = np.clip(shade[disc, None] * BALL_BGR, 0, 255).astype(np.uint8)
    return disc


def scene(ball: tuple[float, float, float] | None, patch: bool = True, noise: float = 3.0,
          seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A 120x160 window: a flat ellipse (centre (80, 60), semi-axes 50 x 35) and/or a shaded
    ball; pixel noise on everything. Returns (image, the merged set's mask, ball disc)."""
    img = np.full((120, 160, 3), BACKGROUND, np.uint8)
    if patch:
        cv2.ellipse(img, (80, 60), (50, 35), 0, 0, 360, PATCH_BGR, -1, cv2.LINE_AA)
    disc = draw_shaded_ball(img, *ball) if ball is not None else None
    rng = np.random.default_rng(seed)
    img = np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    mask = cv2.inRange(hsv, (3, 110, 70), (24, 255, 255))
    _n, labels, stats, _c = cv2.connectedComponentsWithStats(mask, connectivity=8)
    big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return img, (labels == big).astype(np.uint8), disc


@pytest.mark.parametrize("where", [(95.0, 55.0, 8.0), (122.0, 50.0, 7.0), (60.0, 80.0, 10.0)])
def test_ball_in_front_of_a_flat_patch_is_split_out(where):
    # inside the patch, on its right edge (half outside), low inside: one sub-set each, at
    # the ball's centre and close to its area
    img, merged, disc = scene(where)
    col, row, rad = where
    assert merged[disc].all()  # colour alone gives one set
    r = shading_split(img, merged, CONTRAST, FLAT, MIN_PX)
    assert r is not None and r.flat_share >= FLAT
    assert abs(r.level - 240) <= 8  # the patch's R level
    (sub,) = r.subsets
    area = math.pi * rad * rad
    assert 0.75 * area < sub.m00 < 1.1 * area
    assert math.hypot(sub.col_c - col, sub.row_c - row) < 0.15 * rad + 0.5
    # the sub-set's mask is in window coordinates at (x, y)
    ys, xs = np.nonzero(sub.mask)
    assert sub.m00 == len(xs)
    assert (xs + sub.x).mean() == pytest.approx(sub.col_c)
    assert merged[ys + sub.y, xs + sub.x].all()  # only pixels of the merged set


def test_flat_patch_alone_has_no_sub_sets():
    img, patch, _ = scene(None)
    r = shading_split(img, patch, CONTRAST, FLAT, MIN_PX)
    assert r is not None and r.subsets == () and r.flat_share > 0.95


@pytest.mark.parametrize("rad", [6.0, 9.0, 14.0, 20.0])
def test_lone_shaded_ball_is_not_a_flat_patch(rad):
    img, ball, _ = scene((80.0, 60.0, rad), patch=False)
    assert shading_split(img, ball, CONTRAST, FLAT, MIN_PX) is None


def test_a_darker_patch_and_a_brighter_ball_also_split():
    # the level is the patch's, whatever it is: a patch darker than the ball's shadow side
    img = np.full((120, 160, 3), BACKGROUND, np.uint8)
    cv2.ellipse(img, (80, 60), (50, 35), 0, 0, 360, (10, 55, 125), -1, cv2.LINE_AA)
    draw_shaded_ball(img, 80.0, 60.0, 9.0)
    mask = cv2.inRange(cv2.cvtColor(img, cv2.COLOR_BGR2HSV), (3, 110, 70), (24, 255, 255))
    r = shading_split(img, (mask > 0).astype(np.uint8), CONTRAST, FLAT, MIN_PX)
    assert r is not None and len(r.subsets) == 1 and abs(r.level - 125) <= 3
    assert math.hypot(r.subsets[0].col_c - 80, r.subsets[0].row_c - 60) < 0.5


def test_thresholds_switch_it_off_and_bad_input_is_refused():
    img, merged, _ = scene((95.0, 55.0, 8.0))
    assert shading_split(img, merged, 0.0, FLAT, MIN_PX) is None  # contrast 0 = off
    # a flat share the merged set cannot reach: not a patch
    r = shading_split(img, merged, CONTRAST, FLAT, MIN_PX)
    assert shading_split(img, merged, CONTRAST, min(1.0, r.flat_share + 0.01), MIN_PX) is None
    # sub-sets under min_pixels are dropped
    assert shading_split(img, merged, CONTRAST, FLAT, 10 * MIN_PX).subsets == ()
    with pytest.raises(ValueError, match="differ"):
        shading_split(img[:-1], merged, CONTRAST, FLAT, MIN_PX)
    tiny = np.zeros_like(merged)
    tiny[10:14, 10:14] = 1
    assert shading_split(img, tiny, CONTRAST, FLAT, MIN_PX) is None  # no interior to judge


def test_a_set_without_interior_pixels_is_not_split_even_with_no_minimum():
    """min_m00 at 0 (the slider's end) made min_pixels 0: a set of 2 x 2 pixels or less,
    with nothing left after the erosion, divided by zero."""
    img = np.full((8, 8, 3), 90, np.uint8)
    mask = np.zeros((8, 8), np.uint8)
    mask[3:5, 3:5] = 255
    assert shading_split(img, mask, 0.06, 0.75, 0) is None
