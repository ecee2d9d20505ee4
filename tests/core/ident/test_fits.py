import numpy as np
import pytest

from core.ident.fits import (
    closed_loop,
    find_resonance,
    fit_delay,
    fit_second_order,
    pd_controller,
    second_order_response,
)
from core.ident.spectra import FrequencyResponse, SpectralSettings, frequency_response

ST = SpectralSettings(fs_hz=50.0)
# a ZOH at 50 Hz on the input adds half a sample (10 ms) to the apparent delay
HOLD_S = 0.5 / 50


def _measure(plant, seed=5, n=12000, **kw):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=n)
    y = plant(w, 50, **kw) + rng.normal(scale=0.01, size=n)
    return frequency_response(w, w, y, ST, "H")


def test_pure_delay_from_the_phase_slope():
    f = np.linspace(0.05, 5, 100)
    fr = FrequencyResponse("d", f, np.exp(-2j * np.pi * f * 0.170), np.ones_like(f))
    d = fit_delay(fr, (0.1, 5))
    assert d.delay_s == pytest.approx(0.170, abs=1e-6)
    assert d.rms_deg < 1e-6


def test_second_order_plus_delay_recovered_from_noisy_identification(plant):
    fr = _measure(plant, wn_hz=1.5, zeta=0.7, delay_s=0.035)
    fit = fit_second_order(fr, (0.1, 5.0))
    assert fit.wn_hz == pytest.approx(1.5, rel=0.05)
    assert fit.zeta == pytest.approx(0.7, rel=0.1)
    assert fit.delay_s == pytest.approx(0.035 + HOLD_S, abs=0.005)
    # the seed's procedure: subtract the fitted dynamics, the rest is a pure delay
    d = fit_delay(fr, (0.1, 5.0), subtract=second_order_response(fr.f_hz, fit.wn_hz,
                                                                   fit.zeta))
    assert d.delay_s == pytest.approx(0.035 + HOLD_S, abs=0.005)


def test_fit_with_gain():
    f = np.geomspace(0.05, 10, 200)
    h = second_order_response(f, 3.3, 0.6, 0.02, gain=0.8)
    fit = fit_second_order(FrequencyResponse("x", f, h, np.ones_like(f)), (0.05, 8),
                           fit_gain=True)
    assert (fit.wn_hz, fit.zeta, fit.delay_s, fit.gain) == pytest.approx(
        (3.3, 0.6, 0.02, 0.8), rel=1e-3)


def test_resonance_of_a_rod_found_within_a_bin(plant):
    fr_cam = _measure(plant, wn_hz=1.5, zeta=0.7, delay_s=0.035, resonance_hz=7.5)
    fr_rob = _measure(plant, wn_hz=1.5, zeta=0.7, delay_s=0.035)
    r = find_resonance(fr_cam, (4.0, 15.0), reference=fr_rob.h)
    assert r.f_hz == pytest.approx(7.5, abs=0.1)
    assert r.peak_db > 15  # 1 / (2 zeta) = 10 -> 20 dB
    assert 5 < r.q_factor < 20


def test_no_resonance_inside_the_band_is_refused(plant):
    fr = _measure(plant, wn_hz=1.5, zeta=0.7, delay_s=0.035)
    with pytest.raises(ValueError, match="band edge"):
        find_resonance(fr, (4.0, 15.0))


def test_fit_needs_coherent_points():
    f = np.linspace(0.05, 5, 100)
    fr = FrequencyResponse("bad", f, np.ones_like(f) + 0j, np.full_like(f, 0.1))
    with pytest.raises(ValueError, match=r"coherence >= 0\.9"):
        fit_second_order(fr, (0.1, 3), min_coherence=0.9)


def test_closed_loop_of_a_known_loop_is_the_expected_second_order():
    # H = 1 / (s (s + 1)), C = 1 -> H C / (1 + H C) = 1 / (s^2 + s + 1): wn = 1 rad/s, zeta 0.5
    f = np.geomspace(0.005, 2, 300)
    s = 2j * np.pi * f
    cl = closed_loop(1 / (s * (s + 1)), np.ones_like(f))
    fit = fit_second_order(FrequencyResponse("cl", f, cl, np.ones_like(f)), (0.005, 1.0))
    assert fit.wn_hz == pytest.approx(1 / (2 * np.pi), rel=1e-3)
    assert fit.zeta == pytest.approx(0.5, rel=1e-3)
    assert fit.delay_s == pytest.approx(0.0, abs=1e-4)


def test_pd_controller_corner():
    c = pd_controller(np.array([0.5]), 0.57, 0.5)
    assert abs(c[0]) == pytest.approx(0.57 * np.sqrt(2))
