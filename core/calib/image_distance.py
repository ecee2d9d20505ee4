"""Image distance lambda_p and angle of view from a bar of known length (seed section 4).

A bar of length L_c parallel to the CCD at distance Y_c from the lens projects to L'_c px:

    lambda_p = L'_c Y_c / L_c                       (seed eq. 5)
    alpha    = 2 atan(L_c / (2 Y_c))  when the bar spans the full image width (seed eq. 6);
               in general the horizontal angle of view is 2 atan(W / (2 lambda_p)).

``measure_bar_px`` finds the bar in an image: the largest connected region contrasting with
the background (Otsu threshold on grey levels, either polarity) that is shaped like a bar
(at least BAR_MIN_ELONGATION times as long as wide, filling at least BAR_MIN_FILL of its
smallest enclosing rectangle), refused when it touches the image border (a bar cut off, or
scenery such as the table running out of view); its two extreme points along the principal
axis; with a known ``kappa`` the end points are undistorted first
(x_u = x_d (1 + kappa r_d^2) about the image centre, normalised by ``lambda_guess_px``).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from core.calib.result import CalibrationError, CalibrationResult, judge

#: Plausible range of lambda_p (px) for any camera we expect (about 150 deg .. 2 deg wide).
LAMBDA_BOUNDS_PX = (50.0, 20000.0)
#: A bar's shape: its length over its width, and its area over its smallest enclosing
#: rectangle's (a rendered bar fills ~1; the table's trapezoid at the image bottom 0.89).
BAR_MIN_ELONGATION = 4.0
BAR_MIN_FILL = 0.8


def measure_bar_px(image: np.ndarray, *, kappa: float = 0.0, lambda_guess_px: float = 0.0
                   ) -> tuple[tuple[float, float], tuple[float, float]]:
    """(end_a, end_b) of the bar in (col, row), undistorted when kappa != 0."""
    if image is None or image.ndim not in (2, 3) or image.size == 0:
        raise CalibrationError("bar image is empty or not an image")
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if float(grey.std()) < 5.0:
        raise CalibrationError("bar image has no contrast (blank or uniform image)")
    best = None
    hh, ww = grey.shape
    for flag in (cv2.THRESH_BINARY, cv2.THRESH_BINARY_INV):
        _, mask = cv2.threshold(grey, 0, 255, flag | cv2.THRESH_OTSU)
        n, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        for i in range(1, n):
            x, y, w, h, area = (int(v) for v in stats[i])
            if area < 50 or max(w, h) < BAR_MIN_ELONGATION * min(w, h):
                continue
            region = lab == i
            (_, _), (rw, rl), _ = cv2.minAreaRect(cv2.findNonZero(region.astype(np.uint8)))
            if max(rw, rl) < BAR_MIN_ELONGATION * min(rw, rl) \
                    or area < BAR_MIN_FILL * rw * rl:
                continue
            if best is None or area > best[0]:
                touches = x == 0 or y == 0 or x + w == ww or y + h == hh
                best = (area, region, touches, (x, y, w, h))
    if best is None:
        raise CalibrationError("no bar found in the image (no region contrasting with the "
                               f"background is {BAR_MIN_ELONGATION:g} times as long as wide "
                               "and solid)")
    if best[2]:
        x, y, w, h = best[3]
        raise CalibrationError(
            f"the bar (the largest bar-shaped region, {w}x{h} px at ({x}, {y})) touches the "
            "image border: its full length is not visible (or it is not the bar: hold the "
            "bar whole in view, in front of a plain background)")
    ys, xs = np.nonzero(best[1])
    pts = np.stack([xs, ys], axis=1).astype(np.float64)
    mean = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - mean, full_matrices=False)
    proj = (pts - mean) @ vt[0]
    a = mean + vt[0] * (proj.min() - 0.5)
    b = mean + vt[0] * (proj.max() + 0.5)
    h, w = grey.shape
    for e in (a, b):
        if e[0] < 1 or e[0] > w - 2 or e[1] < 1 or e[1] > h - 2:
            raise CalibrationError(
                "the bar touches the image border: its full length is not visible")
    if kappa != 0.0:
        if lambda_guess_px <= 0:
            raise CalibrationError("undistorting the bar needs a lambda guess")
        c0 = np.array([w / 2.0, h / 2.0])
        out = []
        for e in (a, b):
            d = (e - c0) / lambda_guess_px
            out.append(c0 + lambda_guess_px * d * (1 + kappa * float(d @ d)))
        a, b = out
    return (float(a[0]), float(a[1])), (float(b[0]), float(b[1]))


def image_distance(length_px: float, bar_length_m: float, distance_m: float,
                   width_px: int, *, max_tilt_deg: float = 3.0, tilt_deg: float = 0.0
                   ) -> CalibrationResult:
    """lambda_p = L'_c Y_c / L_c, plus the horizontal angle of view; validated."""
    if not (bar_length_m > 0 and distance_m > 0):
        raise CalibrationError(
            f"bar length ({bar_length_m} m) and distance ({distance_m} m) must be positive")
    if not (length_px > 0 and math.isfinite(length_px)):
        raise CalibrationError(f"projected length {length_px} px is not positive")
    lam = length_px * distance_m / bar_length_m
    fov = math.degrees(2 * math.atan(width_px / (2 * lam)))
    # quality: relative half-pixel quantisation error of the measured length (%)
    q = 100.0 * 1.0 / length_px
    details = {"angle_of_view_deg": fov, "length_px": length_px,
               "bar_length_m": bar_length_m, "distance_m": distance_m,
               "bar_angle_deg": tilt_deg}
    if abs(tilt_deg) > max_tilt_deg:
        return CalibrationResult("image_distance_px", lam, q, False,
                                 f"the bar is tilted {tilt_deg:.1f} deg in the image (limit "
                                 f"{max_tilt_deg:g}); hold it parallel to the image rows",
                                 "% length", details)
    return judge("image_distance_px", lam, q, quality_unit="% length", max_quality=2.0,
                 bounds=LAMBDA_BOUNDS_PX, details=details,
                 summary=f"lambda_p {lam:.1f} px, angle of view {fov:.1f} deg")


def image_distance_from_image(image: np.ndarray, bar_length_m: float, distance_m: float, *,
                              kappa: float = 0.0, lambda_guess_px: float = 0.0
                              ) -> CalibrationResult:
    """Measure the bar in ``image`` and compute lambda_p (see module docstring)."""
    a, b = measure_bar_px(image, kappa=kappa, lambda_guess_px=lambda_guess_px)
    dx, dy = b[0] - a[0], b[1] - a[1]
    tilt = math.degrees(math.atan2(dy, dx))
    tilt = (tilt + 90) % 180 - 90
    return image_distance(math.hypot(dx, dy), bar_length_m, distance_m, image.shape[1],
                          tilt_deg=tilt)
