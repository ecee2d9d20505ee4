"""Parametric fits to identified frequency responses (seed section 5, appendix C).

* ``fit_delay``: a pure delay from the phase slope, phase_deg = -dt * f * 360 (seed eq. 13),
  fitted by weighted least squares over a band, optionally after subtracting the phase of
  a known / fitted dynamic part (the seed subtracts the delay and reads off a second-order
  phase).
* ``fit_second_order``: H(s) = K wn^2 / (s^2 + 2 zeta wn s + wn^2) e^(-s dt) (seed eq. 57)
  fitted to the complex response over a band: residual = log(H_meas / H_model) (real part:
  log-magnitude error, imaginary part: wrapped phase error), weighted by the coherence.
* ``find_resonance``: the peak of |H| (or of |H / H_ref|, e.g. H_camera / H_robot, which
  isolates the rod between the actuators and the camera) with parabolic interpolation of the
  dB magnitude around the peak bin.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy import optimize

from core.ident.spectra import FrequencyResponse


@dataclass(frozen=True, slots=True)
class SecondOrderFit:
    """K wn^2 / (s^2 + 2 zeta wn s + wn^2) e^(-s delay); rms: rms of the log residual."""

    wn_hz: float
    zeta: float
    delay_s: float
    gain: float
    rms: float
    band_hz: tuple[float, float]
    #: a parameter ended on its search bound (e.g. zeta -> 20: an overdamped, first-order-like
    #: response): the numbers do not describe a second-order system
    degenerate: bool = False

    def response(self, f_hz: np.ndarray) -> np.ndarray:
        return second_order_response(f_hz, self.wn_hz, self.zeta, self.delay_s, self.gain)

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True, slots=True)
class DelayFit:
    delay_s: float
    phase_offset_deg: float
    rms_deg: float
    band_hz: tuple[float, float]

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True, slots=True)
class Resonance:
    f_hz: float
    peak_db: float
    q_factor: float  # f / (-3 dB width), nan when the width cannot be measured

    def as_dict(self) -> dict:
        return asdict(self)


def second_order_response(f_hz: np.ndarray, wn_hz: float, zeta: float, delay_s: float = 0.0,
                          gain: float = 1.0) -> np.ndarray:
    """H(j 2 pi f) of the second-order-plus-delay model."""
    s = 2j * np.pi * np.asarray(f_hz, dtype=np.float64)
    wn = 2 * np.pi * wn_hz
    return gain * wn**2 / (s**2 + 2 * zeta * wn * s + wn**2) * np.exp(-s * delay_s)


def second_order_step(t_s: np.ndarray, wn_rad_s: float, zeta: float, delay_s: float = 0.0
                      ) -> np.ndarray:
    """Unit-step response of wn^2 / (s^2 + 2 zeta wn s + wn^2) e^(-s delay) (wn in rad/s):
    y(t) = 1 - e^(-zeta wn tau) (cos wd tau + zeta wn / wd sin wd tau), tau = max(t - delay, 0),
    wd = wn sqrt(1 - zeta^2) (complex for zeta > 1; zeta = 1 is nudged off the pole)."""
    tt = np.clip(np.asarray(t_s, dtype=np.float64) - delay_s, 0.0, None)
    zeta = zeta if abs(zeta - 1) > 1e-6 else 1 + 1e-6
    wd = wn_rad_s * np.sqrt(complex(1 - zeta * zeta))
    y = 1 - np.exp(-zeta * wn_rad_s * tt) * (np.cos(wd * tt)
                                             + zeta * wn_rad_s / wd * np.sin(wd * tt))
    return np.real(y)


def _band_mask(fr: FrequencyResponse, band_hz: tuple[float, float], min_coherence: float
               ) -> np.ndarray:
    m = fr.band(*band_hz) & np.isfinite(fr.h) & (np.abs(fr.h) > 0)
    m &= fr.coherence >= min_coherence
    if m.sum() < 4:
        raise ValueError(
            f"{fr.name}: only {int(m.sum())} frequencies in {band_hz[0]:g}-{band_hz[1]:g} Hz "
            f"with coherence >= {min_coherence:g}; need at least 4")
    return m


def fit_delay(fr: FrequencyResponse, band_hz: tuple[float, float], *,
              subtract: np.ndarray | None = None, through_origin: bool = True,
              min_coherence: float = 0.0) -> DelayFit:
    """Delay from the phase slope over ``band_hz``.

    phase(f) - phase_subtract(f) = offset - 360 dt f, least squares weighted by coherence.
    ``subtract``: complex response (same frequencies) whose phase is removed first.
    With ``through_origin`` the offset is the multiple of 360 deg nearest the free fit (a
    pure delay has zero phase at f = 0; the unwrapping may add whole turns).
    """
    m = _band_mask(fr, band_hz, min_coherence)
    h = fr.h if subtract is None else fr.h / subtract
    f = fr.f_hz[m]
    ph = np.degrees(np.unwrap(np.angle(h[m])))
    w = np.maximum(fr.coherence[m], 1e-6)
    a = np.stack([np.ones_like(f), -360.0 * f], axis=1)
    sw = np.sqrt(w)
    (off, dt), *_ = np.linalg.lstsq(a * sw[:, None], ph * sw, rcond=None)
    if through_origin:
        off = 360.0 * round(off / 360.0)
        dt = float(np.sum(w * (off - ph) * 360.0 * f) / np.sum(w * (360.0 * f) ** 2))
    res = ph - (off - 360.0 * dt * f)
    return DelayFit(delay_s=float(dt), phase_offset_deg=float(off),
                    rms_deg=float(np.sqrt(np.average(res**2, weights=w))),
                    band_hz=(float(band_hz[0]), float(band_hz[1])))


def fit_second_order(fr: FrequencyResponse, band_hz: tuple[float, float], *,
                     fit_gain: bool = False, fit_delay_too: bool = True,
                     min_coherence: float = 0.0) -> SecondOrderFit:
    """Least-squares second-order(+delay) fit on the complex response over ``band_hz``."""
    m = _band_mask(fr, band_hz, min_coherence)
    f = fr.f_hz[m]
    h = fr.h[m]
    w = np.sqrt(np.maximum(fr.coherence[m], 1e-6))

    def unpack(p: np.ndarray) -> tuple[float, float, float, float]:
        wn, zeta = math.exp(p[0]), math.exp(p[1])
        i = 2
        dt = 0.0
        if fit_delay_too:
            dt = p[i]
            i += 1
        k = math.exp(p[i]) if fit_gain else 1.0
        return wn, zeta, dt, k

    def resid(p: np.ndarray) -> np.ndarray:
        wn, zeta, dt, k = unpack(p)
        r = np.log(h / second_order_response(f, wn, zeta, dt, k))
        # wrap the phase error to (-pi, pi]
        r = r.real + 1j * (np.angle(np.exp(1j * r.imag)))
        return np.concatenate([w * r.real, w * r.imag])

    # initial delay from the raw phase slope (dynamics included: an upper bound)
    best = None
    for wn0 in np.geomspace(max(f[0], 0.05), max(f[-1], 0.1) * 2, 8):
        for z0 in (0.3, 0.7, 1.2):
            p0 = [math.log(wn0), math.log(z0)]
            if fit_delay_too:
                p0.append(0.02)
            if fit_gain:
                p0.append(math.log(max(np.median(np.abs(h[: max(3, len(h) // 10)])), 1e-9)))
            lo = [math.log(0.01), math.log(0.005)] + ([-0.1] if fit_delay_too else [])
            hi = [math.log(200.0), math.log(20.0)] + ([2.0] if fit_delay_too else [])
            if fit_gain:
                lo.append(math.log(1e-9))
                hi.append(math.log(1e9))
            p0 = np.clip(np.array(p0), np.array(lo) + 1e-9, np.array(hi) - 1e-9)
            try:
                sol = optimize.least_squares(resid, p0, bounds=(lo, hi), max_nfev=400)
            except (ValueError, FloatingPointError, OverflowError):
                continue
            if best is None or sol.cost < best.cost:
                best = sol
    if best is None:
        raise ValueError(f"{fr.name}: second-order fit did not converge")
    wn, zeta, dt, k = unpack(best.x)
    rms = float(np.sqrt(np.mean(best.fun**2)))
    degenerate = not (0.0105 < wn < 199.0 and 0.0051 < zeta < 19.9)
    return SecondOrderFit(wn_hz=wn, zeta=zeta, delay_s=float(dt), gain=k, rms=rms,
                          band_hz=(float(band_hz[0]), float(band_hz[1])),
                          degenerate=degenerate)


def find_resonance(fr: FrequencyResponse, band_hz: tuple[float, float], *,
                   reference: np.ndarray | None = None) -> Resonance:
    """The highest peak of |H| (or |H / reference|) in ``band_hz``.

    The peak frequency is refined by a parabola through the dB magnitude of the peak bin and
    its neighbours; Q = f_peak / (width at peak - 3 dB) where both sides are in the band.
    """
    h = fr.h if reference is None else fr.h / reference
    m = fr.band(*band_hz) & np.isfinite(h)
    idx = np.flatnonzero(m)
    if idx.size < 3:
        raise ValueError(f"{fr.name}: fewer than 3 frequencies in {band_hz} Hz")
    mag = 20 * np.log10(np.maximum(np.abs(h), 1e-300))
    k = idx[np.argmax(mag[idx])]
    f_pk, pk = fr.f_hz[k], mag[k]
    if idx[0] < k < idx[-1]:
        y0, y1, y2 = mag[k - 1], mag[k], mag[k + 1]
        den = y0 - 2 * y1 + y2
        if den < 0:
            d = 0.5 * (y0 - y2) / den
            df = fr.f_hz[k + 1] - fr.f_hz[k]
            f_pk = fr.f_hz[k] + d * df
            pk = y1 - 0.25 * (y0 - y2) * d
    else:
        raise ValueError(
            f"{fr.name}: the largest magnitude in {band_hz[0]:g}-{band_hz[1]:g} Hz is at the "
            "band edge; no resonance peak inside the band")
    # -3 dB width
    lo = k
    while lo > idx[0] and mag[lo] > pk - 3:
        lo -= 1
    hi = k
    while hi < idx[-1] and mag[hi] > pk - 3:
        hi += 1
    q = float("nan")
    if mag[lo] <= pk - 3 and mag[hi] <= pk - 3 and hi > lo:
        q = float(f_pk / (fr.f_hz[hi] - fr.f_hz[lo]))
    return Resonance(f_hz=float(f_pk), peak_db=float(pk), q_factor=q)


def closed_loop(h_plant: np.ndarray, c: np.ndarray) -> np.ndarray:
    """H_cl = H C / (1 + H C) (seed eq. 56)."""
    l_ = h_plant * c
    return l_ / (1.0 + l_)


def position_feedback_closed_loop(h_plant: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The robot position loop as ``core.control.robot_pid`` implements it (seed Fig. 12):
    the setpoint is the fed-back position plus the controller output, u = r + C (t - r), so
    r = H u gives H_cl = H C / (1 - H + H C); its loop gain is L = H (C - 1)."""
    return h_plant * c / (1.0 - h_plant + h_plant * c)


def robot_pid_lead(f_hz: np.ndarray, p: float, d_hz: float, rolloff: float) -> np.ndarray:
    """C(j w) = P (1 + j w / wd) / (1 + j w / (rolloff wd)), wd = 2 pi D: the lead of
    ``core.control.robot_pid.RobotPID`` (its default form, no explicit integral)."""
    jf = 1j * np.asarray(f_hz, dtype=np.float64)
    return p * (1.0 + jf / d_hz) / (1.0 + jf / (rolloff * d_hz))


def pd_controller(f_hz: np.ndarray, p: float, d_hz: float) -> np.ndarray:
    """C(j w) = P (1 + j w / (2 pi D)), D the derivative corner in Hz (seed's P, D [Hz])."""
    return p * (1.0 + 1j * np.asarray(f_hz) / d_hz)


def pd_controller_discrete(f_hz: np.ndarray, p: float, d_hz: float, period_s: float
                           ) -> np.ndarray:
    """The tracking PD as implemented per camera frame (core.control.tracking), backward
    difference: C = P (1 + T_d (1 - e^(-j w T)) / T), T_d = 1 / (2 pi D)."""
    td = 1.0 / (2 * np.pi * d_hz)
    zi = np.exp(-2j * np.pi * np.asarray(f_hz, dtype=np.float64) * period_s)
    return p * (1.0 + td * (1.0 - zi) / period_s)


def pid_controller(f_hz: np.ndarray, p: float, i_hz: float, d_hz: float) -> np.ndarray:
    """C(j w) = P (1 + 2 pi I / (j w) + j w / (2 pi D)), I and D corners in Hz."""
    jf = 1j * np.asarray(f_hz, dtype=np.float64)
    return p * (1.0 + i_hz / jf + jf / d_hz)
