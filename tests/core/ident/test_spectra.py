import numpy as np
import pytest

from core.ident.spectra import (
    SpectralSettings,
    auto_spectrum,
    coherence,
    frequency_response,
    n_averages,
)

ST = SpectralSettings(fs_hz=50.0)


def test_settings_match_the_seed():
    assert ST.nperseg == 1024
    assert ST.noverlap == 922
    assert ST.resolution_hz == pytest.approx(50 / 1024)


def test_white_noise_spectrum_is_flat():
    rng = np.random.default_rng(1)
    w = rng.normal(0, 2.0, 20000)
    f, s = auto_spectrum(w, ST)
    # one-sided density of white noise = 2 sigma^2 / fs
    band = (f > 0.5) & (f < 24)
    assert np.median(s[band]) == pytest.approx(2 * 4.0 / 50, rel=0.05)


def test_coherence_of_a_linear_noiseless_system_is_one_and_of_independent_noise_small(plant):
    rng = np.random.default_rng(2)
    w = rng.normal(size=8000)
    y = plant(w, 50, 2.0, 0.5, 0.04)
    f, g = coherence(w, y, ST)
    assert np.all(g[(f > 0.1) & (f < 10)] > 0.99)
    _, g2 = coherence(w, rng.normal(size=8000), ST)
    assert np.median(g2) < 0.1


def test_frequency_response_recovers_a_known_gain_and_phase(plant):
    rng = np.random.default_rng(3)
    w = rng.normal(size=10000)
    y = plant(w, 50, 1.5, 0.7, 0.035)
    fr = frequency_response(w, w, y, ST, "H")
    k = np.argmin(np.abs(fr.f_hz - 1.5))
    # at wn the second-order magnitude is 1 / (2 zeta)
    assert abs(fr.h[k]) == pytest.approx(1 / 1.4, rel=0.05)
    assert fr.f_hz[0] > 0 and fr.h.dtype == np.complex128


def test_indirect_estimate_inside_a_feedback_loop():
    # x = w - K y (feedback), y = G x: S_wy / S_wx still gives G even though x correlates
    # with the output noise
    rng = np.random.default_rng(4)
    n = 12000
    w = rng.normal(size=n)
    e = rng.normal(scale=0.3, size=n)
    a = 0.8
    x = np.zeros(n)
    y = np.zeros(n)
    for k in range(1, n):
        y[k] = a * y[k - 1] + 0.5 * x[k - 1]
        x[k] = w[k] - 0.4 * (y[k] + e[k])
    fr = frequency_response(w, x, y, ST)
    z = np.exp(2j * np.pi * fr.f_hz / 50)
    g = 0.5 / (z - a)
    band = fr.f_hz < 20
    assert np.median(np.abs(fr.h[band] / g[band] - 1)) < 0.05


def test_bad_input_is_refused_with_a_reason():
    with pytest.raises(ValueError, match="shorter than one 1024-sample window"):
        auto_spectrum(np.zeros(500), ST)
    with pytest.raises(ValueError, match="equal length"):
        coherence(np.zeros(2000), np.zeros(1999), ST)
    x = np.zeros(2000)
    x[5] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        auto_spectrum(x, ST)


def test_number_of_averages():
    assert n_averages(1023, ST) == 0
    assert n_averages(1024, ST) == 1
    assert n_averages(1024 + 102 * 10, ST) == 11


def test_a_sensitivity_zero_at_dc_biases_its_lowest_two_bins():
    """Why S's coherence is checked from its third bin (core.ident.report): for a noise-free
    LTI loop z = S w with an integrator (S(0) = 0), the 1024-sample Hann estimate of
    gamma_wz^2 stays far below 1 in bins 1-2 however long the record (the seed's hour too),
    while from bin 3 on it is above 0.9: the window's main lobe (+-2 bins) spans |S| rising
    from 0, a resolution bias, not noise."""
    from scipy import signal

    rng = np.random.default_rng(1)
    a = np.zeros(4)
    a[:2] = 1.0, -1.0
    a[3] += 0.25  # 1 - q^-1 + C q^-3: the P = 0.25 loop around an integrator with a delay
    for n in (6000, 60000):
        w = rng.standard_normal(n)
        z = signal.lfilter([1.0, -1.0], a, w)
        _, g = coherence(w, z, ST)
        assert g[1] < 0.5 and g[2] < 0.95
        assert np.all(g[3:] > 0.9)
