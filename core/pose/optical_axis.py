"""The optical-axis pixel (seed section 4, appendix B): pure geometry, no I/O.

Moving the end effector forward along robot +Y makes every scene point's image slide
along a line through the *focus of expansion*: the pixel (u_n, v_n) whose ray through the
lens is parallel to robot Y. The seed finds (19, 34) px on its camera and takes it as the
new image origin.

``focus_of_expansion(before, after)``: least-squares intersection of the lines through
each point pair (undistorted first, see ``optical_axis_from_forward_move``), i.e. the q
minimising sum_i (n_i . (q - p_i))^2 with n_i the unit normal of pair i's motion.

The CCD rotation implied by it, in the model p_s = M p, M = Rz(-rz) Rx(-rx) (robot-parallel
lens coordinates p -> sensor coordinates p_s): the ray along +Y lands at undistorted
normalised (x_n, y_n) = (tan rz, tan rx / cos rz), hence

    rz = atan(x_n),   rx = atan(y_n cos rz)            (seed eq. 39: tan beta = u_n / lambda)
"""

from __future__ import annotations

import math

import numpy as np

from core.pose.distortion import distort, undistort


def focus_of_expansion(before: np.ndarray, after: np.ndarray) -> tuple[float, float]:
    """Least-squares common point of the lines p_i -> q_i ((N, 2) arrays, N >= 2)."""
    p = np.asarray(before, dtype=np.float64)
    q = np.asarray(after, dtype=np.float64)
    if p.shape != q.shape or p.ndim != 2 or p.shape[1] != 2 or len(p) < 2:
        raise ValueError(f"need two (N>=2, 2) point arrays, got {p.shape} and {q.shape}")
    d = q - p
    ln = np.linalg.norm(d, axis=1)
    ok = ln > 1e-9
    if ok.sum() < 2:
        raise ValueError("fewer than two points moved: no focus of expansion")
    n = np.column_stack([-d[ok, 1], d[ok, 0]]) / ln[ok, None]
    # normal equations of sum (n_i . q - n_i . p_i)^2
    a = n.T @ n
    b = n.T @ np.einsum("ij,ij->i", n, p[ok])
    if abs(np.linalg.det(a)) < 1e-12 * max(np.trace(a) ** 2, 1e-30):
        raise ValueError("point motions are parallel: focus of expansion undetermined")
    c = np.linalg.solve(a, b)
    return float(c[0]), float(c[1])


def optical_axis_from_forward_move(
    before_px: np.ndarray, after_px: np.ndarray, width: int, height: int, lam: float,
    kappa: float,
) -> tuple[float, float]:
    """(u_n, v_n): offset (col, row) of the optical-axis pixel from the image centre, from
    pixel positions of scene points before/after a forward move. Distortion is removed
    first (lines are straight only in undistorted coordinates); the result is a pixel of
    the distorted image, like ``CalibrationConfig.optical_axis_px``."""
    c0, r0 = width / 2.0, height / 2.0

    def und(px: np.ndarray) -> np.ndarray:
        px = np.asarray(px, dtype=np.float64)
        xu, yu = undistort((px[:, 0] - c0) / lam, (px[:, 1] - r0) / lam, kappa)
        return np.column_stack([xu, yu])

    xn, yn = focus_of_expansion(und(before_px), und(after_px))
    xd, yd = distort(xn, yn, kappa)
    return float(lam * xd), float(lam * yd)


def ccd_rotations_rad(u_n: float, v_n: float, lam: float, kappa: float) -> tuple[float, float]:
    """(rz, rx) in rad implied by the optical-axis offset (distorted px from the centre)."""
    xn, yn = undistort(u_n / lam, v_n / lam, kappa)
    rz = math.atan(float(xn))
    rx = math.atan(float(yn) * math.cos(rz))
    return rz, rx


def ccd_rotations_deg(u_n: float, v_n: float, lam: float, kappa: float) -> tuple[float, float]:
    rz, rx = ccd_rotations_rad(u_n, v_n, lam, kappa)
    return math.degrees(rz), math.degrees(rx)


def ccd_matrix(rz_rad: float, rx_rad: float) -> np.ndarray:
    """M = Rz(-rz) Rx(-rx): robot-parallel lens coordinates -> sensor coordinates."""
    cz, sz = math.cos(-rz_rad), math.sin(-rz_rad)
    cx, sx = math.cos(-rx_rad), math.sin(-rx_rad)
    rot_z = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    rot_x = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    return rot_z @ rot_x
