"""Innovation gate: Mahalanobis distance, counts, re-initialisation."""

from __future__ import annotations

import numpy as np
import pytest

from core.predict.outliers import InnovationGate, mahalanobis2


def test_mahalanobis_distance():
    s = np.diag([4.0, 1.0, 0.25])
    assert mahalanobis2(np.array([2.0, 1.0, 0.5]), s) == pytest.approx(3.0)
    assert mahalanobis2(np.array([1.0, 0.0, 0.0]), np.zeros((3, 3))) == pytest.approx(0.0)


def test_gate_accepts_rejects_and_asks_for_reinit():
    g = InnovationGate(gate_sigma=3.0, max_consecutive=2)
    s = np.eye(3)
    assert g.check(np.array([2.9, 0, 0]), s).accept
    d = g.check(np.array([3.1, 0, 0]), s)
    assert not d.accept and not d.reinit and g.rejected == 1
    d = g.check(np.array([0, 5.0, 0]), s)
    assert not d.accept and d.reinit and g.rejected == 2
    assert g.check(np.array([5.0, 0, 0]), s).reinit is False  # a new run of rejections
    g.check(np.zeros(3), s)
    assert g.consecutive == 0


def test_disabled_gate_accepts_everything():
    g = InnovationGate(gate_sigma=1.0, enabled=False)
    assert g.check(np.array([100.0, 0, 0]), np.eye(3)).accept and g.rejected == 0


def test_bad_gate_refused():
    with pytest.raises(ValueError, match="gate_sigma"):
        InnovationGate(0.0)
