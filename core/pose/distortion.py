"""Radial (barrel) distortion, the seed's first-order model (eq. 11), about the image centre.

Normalised coordinates x = (col - W/2) / lambda_p, y = (row - H/2) / lambda_p:

    x_u = x_d (1 + kappa r_d^2),   y_u = y_d (1 + kappa r_d^2),   r_d^2 = x_d^2 + y_d^2

kappa > 0 is barrel distortion. The product corrects only the focus centroid (cheap); the
inverse (``distort``) solves kappa r_d^3 + r_d - r_u = 0 by Newton (tests, calibration).
A small area element is magnified by the Jacobian determinant of the correction,

    dA_u / dA_d = (1 + kappa r_d^2)(1 + 3 kappa r_d^2),

which converts a blob's m00 (distorted pixels) into undistorted pixels.
"""

from __future__ import annotations

import numpy as np


def undistort(xd: float | np.ndarray, yd: float | np.ndarray, kappa: float):
    """(x_u, y_u) from distorted normalised coordinates."""
    k = 1.0 + kappa * (np.square(xd) + np.square(yd))
    return xd * k, yd * k


def distort(xu: float | np.ndarray, yu: float | np.ndarray, kappa: float):
    """Inverse of ``undistort`` (Newton on the radius; exact to ~1e-12 in the field of view)."""
    xu = np.asarray(xu, dtype=np.float64)
    yu = np.asarray(yu, dtype=np.float64)
    ru = np.hypot(xu, yu)
    rd = ru / (1.0 + kappa * ru * ru)
    for _ in range(10):
        # f(r) = kappa r^3 + r - r_u ; f'(r) = 3 kappa r^2 + 1
        rd = rd - (kappa * rd**3 + rd - ru) / (3.0 * kappa * rd * rd + 1.0)
    s = np.where(ru > 1e-15, rd / np.where(ru > 1e-15, ru, 1.0), 1.0)
    return xu * s, yu * s


def area_gain(xd: float, yd: float, kappa: float) -> float:
    """dA_u / dA_d = (1 + kappa r_d^2)(1 + 3 kappa r_d^2) at a distorted point."""
    r2 = xd * xd + yd * yd
    return (1.0 + kappa * r2) * (1.0 + 3.0 * kappa * r2)


def pixel_to_normalised(col: float, row: float, width: int, height: int, lam: float):
    """Distorted normalised coordinates of a pixel (principal point = (W/2, H/2))."""
    return (col - width / 2.0) / lam, (row - height / 2.0) / lam


def normalised_to_pixel(x: float, y: float, width: int, height: int, lam: float):
    return width / 2.0 + lam * x, height / 2.0 + lam * y
