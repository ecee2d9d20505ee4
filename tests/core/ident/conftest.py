"""Known systems for the identification tests: continuous second-order plants with a delay
(and an optional lightly damped resonance), driven by white noise held at the sampling rate,
simulated at 1 kHz and sampled at fs."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

FINE_HZ = 1000.0


def simulate_plant(u: np.ndarray, fs_hz: float, wn_hz: float, zeta: float, delay_s: float,
                   resonance_hz: float | None = None, res_zeta: float = 0.05) -> np.ndarray:
    """y[k] of H(s) = wn^2/(s^2+2 zeta wn s+wn^2) [* wr^2/(s^2+2 zr wr s+wr^2)] e^(-s delay)
    for u held (ZOH) between samples at fs; the output is sampled at the same instants."""
    up = round(FINE_HZ / fs_hz)
    uf = np.repeat(u, up)
    wn = 2 * np.pi * wn_hz
    num, den = [wn**2], [1, 2 * zeta * wn, wn**2]
    if resonance_hz is not None:
        wr = 2 * np.pi * resonance_hz
        num = np.polymul(num, [wr**2])
        den = np.polymul(den, [1, 2 * res_zeta * wr, wr**2])
    sysd = signal.cont2discrete((num, den), 1 / FINE_HZ, method="bilinear")
    yf = signal.lfilter(np.ravel(sysd[0]), sysd[1], uf)
    d = round(delay_s * FINE_HZ)
    yf = np.concatenate([np.zeros(d), yf[: len(yf) - d]])
    return yf[::up]


@pytest.fixture
def plant():
    """The known-plant simulator ``simulate_plant``."""
    return simulate_plant
