"""Stability margins and bandwidth of a loop L(f) = H(f) C(f) given on a frequency grid.

    gain crossover f_c:   |L(f_c)| = 1          -> phase margin PM = 180 + angle L(f_c) [deg]
    phase crossover f_180: angle L(f_180) = -180 -> gain margin GM = -20 log10 |L(f_180)| [dB]
    modulus margin        MM = min_f |1 + L(f)|  (distance of the Nyquist curve to -1);
                          the seed quotes it as the sensitivity peak Ms = -20 log10 MM [dB]
    bandwidth             the gain crossover frequency f_c (the seed's "bandwidth"), and the
                          closed-loop -3 dB frequency of T = L / (1 + L)

Crossings are located by linear interpolation between grid points (dB magnitude / unwrapped
phase); the first crossing counted from the lowest frequency is used.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Margins:
    crossover_hz: float
    phase_margin_deg: float
    phase_crossover_hz: float
    gain_margin_db: float
    modulus_margin: float
    sensitivity_peak_db: float
    closed_loop_bw_hz: float

    def as_dict(self) -> dict:
        return asdict(self)


def _first_crossing(f: np.ndarray, y: np.ndarray, level: float) -> float | None:
    d = y - level
    idx = np.flatnonzero((d[:-1] > 0) & (d[1:] <= 0))
    if idx.size == 0:
        return None
    i = idx[0]
    t = d[i] / (d[i] - d[i + 1])
    return float(f[i] + t * (f[i + 1] - f[i]))


def loop_margins(f_hz: np.ndarray, loop: np.ndarray) -> Margins:
    """Margins of the open loop ``loop`` = H C sampled at increasing frequencies ``f_hz``."""
    f = np.asarray(f_hz, dtype=np.float64)
    lo = np.asarray(loop, dtype=np.complex128)
    ok = np.isfinite(lo) & (np.abs(lo) > 0)
    f, lo = f[ok], lo[ok]
    if f.size < 3 or np.any(np.diff(f) <= 0):
        raise ValueError("need at least 3 finite loop values at increasing frequencies")
    mag_db = 20 * np.log10(np.abs(lo))
    ph = np.degrees(np.unwrap(np.angle(lo)))
    fc = _first_crossing(f, mag_db, 0.0)
    pm = float("nan")
    if fc is not None:
        pm = 180.0 + float(np.interp(fc, f, ph))
    f180 = _first_crossing(f, ph, -180.0)
    gm = float("inf")
    if f180 is not None:
        gm = -float(np.interp(f180, f, mag_db))
    mm = float(np.min(np.abs(1.0 + lo)))
    t_db = 20 * np.log10(np.abs(lo / (1.0 + lo)))
    t0 = t_db[0]
    fbw = _first_crossing(f, t_db, t0 - 3.0)
    return Margins(
        crossover_hz=float("nan") if fc is None else fc,
        phase_margin_deg=pm,
        phase_crossover_hz=float("nan") if f180 is None else f180,
        gain_margin_db=gm,
        modulus_margin=mm,
        sensitivity_peak_db=float(-20 * math.log10(mm)) if mm > 0 else float("inf"),
        closed_loop_bw_hz=float("nan") if fbw is None else fbw,
    )
