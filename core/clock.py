"""Clocks injected into everything that steps in time.

``SimClock`` is advanced explicitly (simulated time: deterministic, faster than real time);
``MonotonicClock`` reads ``time.monotonic``. Both expose ``now() -> float`` in seconds.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float: ...


class MonotonicClock:
    """Wall clock (monotonic), seconds."""

    def now(self) -> float:
        return time.monotonic()


class SimClock:
    """Simulated time, advanced only by ``advance``/``set``; never goes backwards."""

    def __init__(self, t0_s: float = 0.0) -> None:
        self._t = float(t0_s)

    def now(self) -> float:
        return self._t

    def advance(self, dt_s: float) -> float:
        if dt_s < 0:
            raise ValueError(f"SimClock cannot go backwards (dt_s={dt_s})")
        self._t += dt_s
        return self._t

    def set(self, t_s: float) -> None:
        if t_s < self._t:
            raise ValueError(f"SimClock cannot go backwards ({t_s} < {self._t})")
        self._t = float(t_s)
