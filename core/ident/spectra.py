"""Auto and cross power spectra, frequency-response estimates and coherence (seed app. C).

Welch averaging with scipy.signal: a Hann window of ``nperseg`` samples (1024), 90 % overlap,
linear detrend per segment, fs = the camera rate (frequency resolution fs / nperseg).

    S_xy(f) = E[X*(f) Y(f)] / T                      (seed eq. 47; scipy.signal.csd(x, y))
    gamma_xy^2(f) = |S_xy|^2 / (S_xx S_yy)           (seed eq. 48)
    H_xy(f) = S_wy / S_wx  for a common excitation w  (seed eqs. 50, 52, 55)

With an external excitation w the ratio S_wy / S_wx is the frequency response from x to y
even when x is inside a feedback loop (the indirect / "sensitivity" method), because the
loop's own noise is uncorrelated with w.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

DEFAULT_NPERSEG = 1024
DEFAULT_OVERLAP = 0.90


@dataclass(frozen=True, slots=True)
class SpectralSettings:
    fs_hz: float
    nperseg: int = DEFAULT_NPERSEG
    overlap: float = DEFAULT_OVERLAP

    @property
    def noverlap(self) -> int:
        return round(self.nperseg * self.overlap)

    @property
    def resolution_hz(self) -> float:
        return self.fs_hz / self.nperseg


@dataclass(frozen=True, slots=True)
class FrequencyResponse:
    """An estimated frequency response with its coherence, on frequencies ``f_hz`` (> 0)."""

    name: str
    f_hz: np.ndarray
    h: np.ndarray  # complex
    coherence: np.ndarray

    @property
    def magnitude_db(self) -> np.ndarray:
        return 20.0 * np.log10(np.maximum(np.abs(self.h), 1e-300))

    @property
    def phase_deg(self) -> np.ndarray:
        """Unwrapped phase in degrees (unwrapped from the lowest frequency)."""
        return np.degrees(np.unwrap(np.angle(self.h)))

    def band(self, f_lo_hz: float, f_hi_hz: float) -> np.ndarray:
        """Boolean mask of the frequencies in [f_lo, f_hi]."""
        return (self.f_hz >= f_lo_hz) & (self.f_hz <= f_hi_hz)


def _check(x: np.ndarray, y: np.ndarray, st: SpectralSettings) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 1 or y.ndim != 1 or x.shape != y.shape:
        raise ValueError(f"signals must be 1-D of equal length, got {x.shape} and {y.shape}")
    if x.size < st.nperseg:
        raise ValueError(
            f"{x.size} samples is shorter than one {st.nperseg}-sample window "
            f"({st.nperseg / st.fs_hz:.1f} s at {st.fs_hz:g} Hz)")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("signals contain NaN or inf")
    return x, y


def cross_spectrum(x: np.ndarray, y: np.ndarray, st: SpectralSettings) -> tuple[np.ndarray,
                                                                               np.ndarray]:
    """(f_hz, S_xy): Welch cross spectral density, conj(X) Y convention (scipy.signal.csd)."""
    x, y = _check(x, y, st)
    f, s = signal.csd(x, y, fs=st.fs_hz, window="hann", nperseg=st.nperseg,
                      noverlap=st.noverlap, detrend="linear", scaling="density")
    return f, s


def auto_spectrum(x: np.ndarray, st: SpectralSettings) -> tuple[np.ndarray, np.ndarray]:
    """(f_hz, S_xx): Welch power spectral density (real)."""
    x, _ = _check(x, x, st)
    f, s = signal.welch(x, fs=st.fs_hz, window="hann", nperseg=st.nperseg,
                        noverlap=st.noverlap, detrend="linear", scaling="density")
    return f, s


def n_averages(n_samples: int, st: SpectralSettings) -> int:
    """Number of Welch segments used for ``n_samples`` samples."""
    step = st.nperseg - st.noverlap
    return 0 if n_samples < st.nperseg else 1 + (n_samples - st.nperseg) // step


def coherence(x: np.ndarray, y: np.ndarray, st: SpectralSettings) -> tuple[np.ndarray,
                                                                          np.ndarray]:
    """(f_hz, gamma_xy^2) = |S_xy|^2 / (S_xx S_yy), in [0, 1]."""
    f, sxy = cross_spectrum(x, y, st)
    _, sxx = auto_spectrum(x, st)
    _, syy = auto_spectrum(y, st)
    den = sxx * syy
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(den > 0, np.abs(sxy) ** 2 / den, 0.0)
    return f, np.clip(g, 0.0, 1.0)


def frequency_response(w: np.ndarray, x: np.ndarray, y: np.ndarray, st: SpectralSettings,
                       name: str = "H") -> FrequencyResponse:
    """x -> y frequency response from a common excitation w: H = S_wy / S_wx.

    With x = w this is the plain H1 estimate S_xy / S_xx. The coherence returned is that of
    the excitation with the output, gamma_wy^2 (how much of y is explained by w).
    The DC bin is dropped.
    """
    f, swx = cross_spectrum(w, x, st)
    _, swy = cross_spectrum(w, y, st)
    _, gam = coherence(w, y, st)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = np.where(np.abs(swx) > 0, swy / swx, np.nan + 0j)
    keep = f > 0
    return FrequencyResponse(name=name, f_hz=f[keep], h=h[keep], coherence=gam[keep])
