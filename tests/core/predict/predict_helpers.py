"""Helpers for the predictor tests: analytic drag-free tracks and observation feeds."""

from __future__ import annotations

import numpy as np

from core.config import load_config
from core.frames import GRAVITY_MPS2, BallObservation
from core.io.tracks import Track

G = GRAVITY_MPS2
_CAL = load_config()
#: the ball centre on the table the default rig's calibration believes in (-0.1503 + 0.02)
Z_TABLE = _CAL.calibration.table_z_m + _CAL.ball.radius_m


def parabola(p0, v0, t):
    """Drag-free flight p0 + v0 t - g t^2 / 2 z (no bounce)."""
    t = np.asarray(t, dtype=np.float64)[..., None]
    p = np.asarray(p0) + np.asarray(v0) * t
    p[..., 2] -= 0.5 * G * t[..., 0] ** 2
    return p


def analytic_crossing(p0, v0):
    """(t*, x*, z*) of the drag-free flight through Y = 0 (no bounce)."""
    t = -p0[1] / v0[1]
    p = parabola(p0, v0, [t])[0]
    return t, p[0], p[2]


def elastic_bounce_crossing(p0, v0, z_table=Z_TABLE, e=1.0):
    """(t*, x*, z*, t_bounce) for one bounce with restitution e on Z only (seed model)."""
    a, b, c = -0.5 * G, v0[2], p0[2] - z_table
    tb = (-b - np.sqrt(b * b - 4 * a * c)) / (2 * a)
    vz_b = v0[2] - G * tb
    t = -p0[1] / v0[1]
    dt = t - tb
    z = z_table - e * vz_b * dt - 0.5 * G * dt * dt
    return t, p0[0] + v0[0] * t, z, tb


def bounced_path(p0, v0, t, z_table=Z_TABLE, e=1.0):
    """Positions of the one-bounce flight at times t."""
    *_, tb = elastic_bounce_crossing(p0, v0, z_table, e)
    t = np.asarray(t, dtype=np.float64)
    out = parabola(p0, v0, t)
    vz_b = v0[2] - G * tb
    after = t > tb
    dt = t[after] - tb
    out[after, 2] = z_table - e * vz_b * dt - 0.5 * G * dt * dt
    return out


def feed(pred, ts, xyz, sigma=0.01):
    """Feed observations; return the list of impacts (one per observation)."""
    return [pred.update(BallObservation(float(t), np.asarray(p, dtype=np.float64), sigma))
            for t, p in zip(ts, xyz, strict=True)]


def make_track(track_id, p0, v0, t_end, rate_hz=500.0, bounce=False, e=1.0):
    ts = np.arange(0.0, t_end, 1.0 / rate_hz)
    pts = bounced_path(p0, v0, ts, e=e) if bounce else parabola(p0, v0, ts)
    return Track(track_id, ts, pts)
