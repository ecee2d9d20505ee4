"""The coverage area (core.vision.coverage) on synthetic balls with known coverage."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from core.vision.classify import HsvThreshold
from core.vision.coverage import coverage_area, sweep_length

BALL_BGR = np.array([20.0, 110.0, 240.0])
BALL_DIR = BALL_BGR / np.linalg.norm(BALL_BGR)
CLASSIFY = HsvThreshold((3, 110, 70), (24, 255, 255))


def _render(r: float, length: float, bg, *, noise: float = 3.0, shaded: bool = True,
            seed: int = 0, angle: float = 0.3) -> tuple[np.ndarray, float]:
    """A disc of radius r swept over ``length`` px (motion blur: coverage averaged over the
    sweep) composited over the background ``bg`` (a colour, or an H x W x 3 image) with
    Lambert-like shading; returns (uint8 image, the coverage integral = pi r^2 on the grid)."""
    size = int(2 * r + length + 40)
    rows, cols = np.mgrid[0:size, 0:size].astype(np.float64)
    n = max(1, math.ceil(length / 1.5))
    acc_a = np.zeros((size, size))
    acc_s = np.zeros((size, size))
    c0 = np.array([size / 2 + 0.3, size / 2 - 0.2])
    e = np.array([math.cos(angle), math.sin(angle)])
    for i in range(n):
        cx, cy = c0 + e * length * ((i / (n - 1) - 0.5) if n > 1 else 0.0)
        d = np.hypot(cols - cx, rows - cy)
        a = np.clip(r - d + 0.5, 0, 1)
        nz = np.sqrt(np.clip(1 - (d / r) ** 2, 0, 1))
        s = 0.62 + 0.38 * np.clip(0.6 * nz - 0.4 * (rows - cy) / r, 0, 1) if shaded else 1.0
        acc_a += a
        acc_s += a * s
    alpha = acc_a / n
    shade = np.where(acc_a > 1e-9, acc_s / np.maximum(acc_a, 1e-9), 0)
    back = np.broadcast_to(np.asarray(bg, np.float64), (size, size, 3))
    img = (1 - alpha[..., None]) * back + alpha[..., None] * shade[..., None] * BALL_BGR
    img += np.random.default_rng(seed).normal(0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8), float(alpha.sum())


def _measure(img: np.ndarray) -> tuple[float | None, float]:
    """(coverage area, classified set's m00) of the largest ball-coloured set."""
    mask = CLASSIFY.classify(img)
    n, lab, st, _ = cv2.connectedComponentsWithStats(mask)
    assert n > 1, "the synthetic ball was not classified"
    blob = lab == 1 + int(np.argmax(st[1:, cv2.CC_STAT_AREA]))
    return coverage_area(img, blob, mask > 0, BALL_DIR), float(blob.sum())


@pytest.mark.parametrize("bg", [(168, 177, 182), (60, 90, 40)])
@pytest.mark.parametrize("r,length", [(8, 0), (8, 8), (12, 0), (12, 8), (12, 16), (18, 16),
                                      (18, 28)])
def test_coverage_area_is_the_disc_area_blurred_or_not(bg, r, length):
    errs, m00_errs = [], []
    for seed in range(6):
        img, truth = _render(r, length, bg, seed=seed)
        a, m00 = _measure(img)
        m00_errs.append(m00 / truth - 1)
        if a is not None:
            errs.append(a / truth - 1)
    assert len(errs) >= 4, "the estimate refused a clean, uniform background"
    assert abs(np.mean(errs)) < 0.006 and np.std(errs) < 0.012
    if length >= 8:  # the classified set's own area is far off a blurred ball's disc
        assert abs(np.mean(m00_errs)) > 0.04


def test_shading_does_not_change_the_area():
    flat, truth = _render(12, 8, (168, 177, 182), shaded=False, noise=0.0)
    shaded, truth2 = _render(12, 8, (168, 177, 182), shaded=True, noise=0.0)
    assert truth == pytest.approx(truth2)
    a1, _ = _measure(flat)
    a2, _ = _measure(shaded)
    assert a1 == pytest.approx(truth, rel=0.003) and a2 == pytest.approx(truth, rel=0.003)


def test_a_wrong_ball_colour_biases_the_area():
    """The colour direction matters: mixed with 5 % of the background it inflates alpha."""
    bg = np.array([168.0, 177.0, 182.0])
    img, truth = _render(12, 8, bg, noise=0.0)
    mask = CLASSIFY.classify(img)
    _n, lab, st, _ = cv2.connectedComponentsWithStats(mask)
    blob = lab == 1 + int(np.argmax(st[1:, cv2.CC_STAT_AREA]))
    wrong = BALL_BGR / np.linalg.norm(BALL_BGR) + 0.05 * bg / np.linalg.norm(bg)
    a = coverage_area(img, blob, mask > 0, wrong / np.linalg.norm(wrong))
    assert a is not None and a / truth - 1 > 0.02


def _two_colour_background(size: int, angle_deg: float, shift: float) -> np.ndarray:
    """(size, size, 3): grey on one side of a straight, anti-aliased edge, dark brown on the
    other (the table's edge seen past the ball)."""
    rows, cols = np.mgrid[0:size, 0:size].astype(np.float64)
    n = np.array([math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
    d = (cols - size / 2) * n[0] + (rows - size / 2) * n[1] - shift
    t = np.clip(d + 0.5, 0, 1)[..., None]
    return (1 - t) * np.array([168.0, 177.0, 182.0]) + t * np.array([60.0, 40.0, 30.0])


@pytest.mark.parametrize("angle,shift", [(0, 3), (30, -6), (100, 10)])
def test_an_edge_between_two_background_colours_is_refused(angle, shift):
    """One background colour is the model: a table edge behind the ball leaves the area to
    the caller's other measures (the median colour would bias it)."""
    size = 2 * 12 + 8 + 40
    img, _truth = _render(12, 8, _two_colour_background(size, angle, shift))
    a, _m00 = _measure(img)
    assert a is None


def test_another_ball_coloured_set_in_the_band_is_refused():
    img, truth = _render(12, 0, (168, 177, 182))
    a, _m00 = _measure(img)
    assert a == pytest.approx(truth, rel=0.01)
    h, w = img.shape[:2]
    cv2.circle(img, (w // 2 + 17, h // 2), 3, tuple(int(v) for v in BALL_BGR), -1)
    a, _m00 = _measure(img)
    assert a is None


def test_a_background_of_the_balls_colour_is_refused():
    img, _truth = _render(12, 0, 0.55 * BALL_BGR + (10, 5, 0))
    mask = CLASSIFY.classify(img)
    blob = np.zeros(mask.shape, bool)
    h, w = mask.shape
    cv2.circle(blob.view(np.uint8), (w // 2, h // 2), 12, 1, -1)
    assert coverage_area(img, blob, blob, BALL_DIR) is None


@pytest.mark.parametrize("length", [0.0, 6.0, 14.0])
def test_sweep_length_of_a_stadium(length):
    m = np.zeros((80, 80), np.uint8)
    cv2.circle(m, (40 - int(length // 2), 40), 10, 1, -1)
    cv2.circle(m, (40 + int(length // 2), 40), 10, 1, -1)
    cv2.rectangle(m, (40 - int(length // 2), 30), (40 + int(length // 2), 50), 1, -1)
    assert sweep_length(m.astype(bool)) == pytest.approx(length, abs=1.2)
    assert sweep_length(np.zeros((5, 5), bool)) is None
