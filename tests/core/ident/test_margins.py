import numpy as np
import pytest

from core.ident.margins import loop_margins


def test_margins_of_an_integrator_with_delay_match_the_closed_form():
    # L = K / s e^(-s T): crossover wc = K, PM = 90 - wc T, phase crossover w180 = pi/(2T),
    # GM = -20 log10(K / w180)
    k, t = 2.0, 0.1
    f = np.geomspace(0.01, 20, 20000)
    s = 2j * np.pi * f
    m = loop_margins(f, k / s * np.exp(-s * t))
    assert m.crossover_hz == pytest.approx(k / (2 * np.pi), rel=1e-3)
    assert m.phase_margin_deg == pytest.approx(90 - np.degrees(k * t), abs=0.1)
    w180 = np.pi / (2 * t)
    assert m.phase_crossover_hz == pytest.approx(w180 / (2 * np.pi), rel=1e-3)
    assert m.gain_margin_db == pytest.approx(-20 * np.log10(k / w180), abs=0.05)
    assert 0 < m.modulus_margin < 1
    assert m.sensitivity_peak_db == pytest.approx(-20 * np.log10(m.modulus_margin))


def test_no_phase_crossover_gives_infinite_gain_margin():
    f = np.geomspace(0.01, 20, 2000)
    m = loop_margins(f, 1.0 / (2j * np.pi * f))
    assert m.gain_margin_db == float("inf")
    assert m.phase_margin_deg == pytest.approx(90, abs=0.1)
    # T = 1 / (s + 1): -3 dB at 1 rad/s
    assert m.closed_loop_bw_hz == pytest.approx(1 / (2 * np.pi), rel=0.01)


def test_bad_grid_refused():
    with pytest.raises(ValueError, match="increasing"):
        loop_margins(np.array([1.0, 0.5, 2.0]), np.ones(3) + 0j)
