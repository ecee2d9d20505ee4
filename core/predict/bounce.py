"""Bounce models and the bounce detector shared by the predictors.

Detector (seed eq. 18) on the raw (accepted) heights, with non-uniform sampling allowed:

    Z'' ~= 2 [(Z_i - Z_{i-1}) / dt_1 - (Z_{i-1} - Z_{i-2}) / dt_0] / (dt_0 + dt_1)

(= (Z_i - 2 Z_{i-1} + Z_{i-2}) Fs^2 at a constant rate). In flight Z'' ~= -g; a bounce between
two images gives a large positive value. A bounce is declared when Z'' > threshold and the
lowest of the three heights is within ``band`` above the table.

Analytic bounce of a parabola (polynomial predictor, seed section 6.2.2): for
Z(t) = a t^2 + b t + c the bounce time solves Z(t_b) = Z_table; a fully elastic rebound keeps
|Z'| and flips its sign: the new parabola has the same a, passes Z_table at t_b with slope
-Z'(t_b).

Restitution + friction bounce (EKF): table normal +Z, contact point at -r z_hat. Contact
velocity v_c = v_t + omega x (-r z_hat) = (v_x - r w_y, v_y + r w_x). Normal: v_z' = -e v_z.
Tangential impulse (Coulomb): |J| / m <= mu (1 + e) |v_z|; it changes v_c by
(1 + m r^2 / I) J / m = 5/2 J / m for a thin hollow sphere (I = 2/3 m r^2), so rolling
(v_c' = 0) needs J / m = 2/5 |v_c|:

    dv_t = -min(mu (1 + e) |v_z|, 2/5 |v_c|) v_c / |v_c|,   d omega = 3 / (2 r) (dv_y, -dv_x, 0)
"""

from __future__ import annotations

import math

import numpy as np


def second_difference(t: np.ndarray, z: np.ndarray) -> float:
    """Z'' from the last three samples (seed eq. 18, non-uniform spacing)."""
    dt0 = t[-2] - t[-3]
    dt1 = t[-1] - t[-2]
    return 2.0 * ((z[-1] - z[-2]) / dt1 - (z[-2] - z[-3]) / dt0) / (dt0 + dt1)


def detect_bounce(t, z, z_table_m: float, threshold_mps2: float, band_m: float) -> bool:
    """Seed eq. 18 detector on the last three heights (True: a bounce between the last two)."""
    if len(t) < 3:
        return False
    t = np.asarray(t[-3:], dtype=np.float64)
    z = np.asarray(z[-3:], dtype=np.float64)
    return bool(second_difference(t, z) > threshold_mps2 and min(z) < z_table_m + band_m)


def parabola_bounce_time(a: float, b: float, c: float, z_table_m: float,
                         t_from: float) -> float | None:
    """Earliest t > t_from where Z(t) = a t^2 + b t + c falls through Z_table (Z' < 0)."""
    cc = c - z_table_m
    roots: list[float] = []
    if abs(a) < 1e-12:
        if abs(b) > 1e-12:
            roots = [-cc / b]
    else:
        disc = b * b - 4 * a * cc
        if disc < 0:
            return None
        sq = math.sqrt(disc)
        roots = [(-b - sq) / (2 * a), (-b + sq) / (2 * a)]
    best = None
    for r in roots:
        if r > t_from and 2 * a * r + b < 0 and (best is None or r < best):
            best = r
    return best


def reflect_parabola(a: float, b: float, t_b: float, z_table_m: float,
                     restitution: float = 1.0) -> tuple[float, float, float]:
    """Coefficients of the rebound parabola: same a, Z(t_b) = Z_table, Z'(t_b) = -e Z'_pre."""
    slope_pre = 2 * a * t_b + b
    slope_post = -restitution * slope_pre
    b2 = slope_post - 2 * a * t_b
    c2 = z_table_m - a * t_b * t_b - b2 * t_b
    return a, b2, c2


def table_bounce(v: np.ndarray | tuple, omega: np.ndarray | tuple, restitution: float,
                 friction: float, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and spin after a bounce on a horizontal table (restitution + Coulomb
    friction limited by rolling, thin hollow sphere)."""
    vx, vy, vz = (float(q) for q in v)
    wx, wy, wz = (float(q) for q in omega)
    e = float(restitution)
    vz_post = -e * vz
    # contact-point velocity v_c = v_t + omega x (-r z)
    vcx = vx - radius_m * wy
    vcy = vy + radius_m * wx
    vc = math.hypot(vcx, vcy)
    dvx = dvy = 0.0
    if vc > 1e-9:
        j = min(friction * (1.0 + e) * abs(vz), 0.4 * vc)
        dvx = -j * vcx / vc
        dvy = -j * vcy / vc
    k = 1.5 / radius_m
    return (np.array([vx + dvx, vy + dvy, vz_post]),
            np.array([wx + k * dvy, wy - k * dvx, wz]))
