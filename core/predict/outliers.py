"""Outlier rejection by innovation gating (SPEC section 8; the seed names occlusions as the main
error source of its predictions).

For a predicted measurement z_hat with innovation covariance S, the squared Mahalanobis
distance of a measurement z is

    d^2 = (z - z_hat)^T S^-1 (z - z_hat)

and the measurement is accepted when d <= gate_sigma. A rejected measurement does not update
the filter. ``max_consecutive`` rejections in a row mean the filter no longer describes the
ball (a new ball, or a bad start): the caller re-initialises from the latest measurement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def mahalanobis2(innovation: np.ndarray, s: np.ndarray) -> float:
    """d^2 = y^T S^-1 y (S symmetric positive definite)."""
    y = np.asarray(innovation, dtype=np.float64).reshape(-1)
    s = np.asarray(s, dtype=np.float64).reshape(y.size, y.size)
    try:
        # S^-1 y by Cholesky (cheaper and safer than an explicit inverse)
        c = np.linalg.cholesky(s)
        w = np.linalg.solve(c, y)
        return float(w @ w)
    except np.linalg.LinAlgError:
        return float(y @ np.linalg.pinv(s) @ y)


@dataclass
class GateDecision:
    accept: bool
    distance: float
    reinit: bool = False


class InnovationGate:
    """Chi-style gate on the innovation; counts rejections and consecutive rejections."""

    def __init__(self, gate_sigma: float, max_consecutive: int = 3, enabled: bool = True):
        if not gate_sigma > 0:
            raise ValueError(f"InnovationGate: gate_sigma must be > 0, got {gate_sigma}")
        self.gate_sigma = float(gate_sigma)
        self.max_consecutive = int(max_consecutive)
        self.enabled = bool(enabled)
        self.rejected = 0
        self.consecutive = 0

    def reset_run(self) -> None:
        """Forget the current run of rejections (after a re-initialisation)."""
        self.consecutive = 0

    def check(self, innovation: np.ndarray, s: np.ndarray) -> GateDecision:
        """Accept or reject; ``reinit`` is set on the max_consecutive-th rejection in a row."""
        d = float(np.sqrt(max(mahalanobis2(innovation, s), 0.0)))
        if not self.enabled or d <= self.gate_sigma:
            self.consecutive = 0
            return GateDecision(True, d)
        self.rejected += 1
        self.consecutive += 1
        reinit = self.consecutive >= self.max_consecutive
        if reinit:
            self.consecutive = 0
        return GateDecision(False, d, reinit)
