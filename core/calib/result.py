"""The common result of every calibration procedure, and the checks that refuse bad ones.

A procedure returns ``CalibrationResult(parameter, value, quality, accepted, reason)``:
``parameter`` names the ``CalibrationConfig`` field (or other config key) it calibrates,
``value`` the estimate (float or tuple), ``quality`` a figure of merit in the procedure's own
stated unit (usually an rms residual, lower is better; ``quality_unit`` says which),
``accepted`` whether it passed validation and ``reason`` why not (or a one-line summary).
A refused result never changes the active calibration; the caller (the calibration store)
applies only accepted ones. Degenerate input raises ``CalibrationError`` inside the
procedures; ``refuse_on_error`` turns that into a refused result with the reason.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any


class CalibrationError(ValueError):
    """Input a procedure cannot use (degenerate, missing, inconsistent); names the problem."""


@dataclass(frozen=True)
class CalibrationResult:
    parameter: str
    value: Any
    quality: float
    accepted: bool
    reason: str
    quality_unit: str = ""
    details: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = asdict(self)
        if isinstance(d["value"], tuple):
            d["value"] = list(d["value"])
        return d

    def summary(self) -> str:
        state = "ACCEPTED" if self.accepted else "REFUSED"
        return (f"{self.parameter} = {_fmt(self.value)}  (quality {self.quality:.4g} "
                f"{self.quality_unit})  {state}: {self.reason}")


def _fmt(v: Any) -> str:
    if isinstance(v, (tuple, list)):
        return "(" + ", ".join(_fmt(x) for x in v) + ")"
    if isinstance(v, float):
        return f"{v:.5g}"
    return str(v)


def judge(parameter: str, value: Any, quality: float, *, quality_unit: str,
          max_quality: float, bounds: tuple[float, float] | None = None,
          summary: str = "", details: dict | None = None) -> CalibrationResult:
    """Validate an estimate: finite, inside the plausible ``bounds`` (every component), and
    ``quality <= max_quality``. Returns an accepted result or a refused one with the reason."""
    vals = list(value) if isinstance(value, (tuple, list)) else [value]
    details = dict(details or {})
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals):
        return CalibrationResult(parameter, value, quality, False,
                                 f"estimate {_fmt(value)} is not finite", quality_unit, details)
    if bounds is not None:
        lo, hi = bounds
        bad = [v for v in vals if not lo <= v <= hi]
        if bad:
            return CalibrationResult(
                parameter, value, quality, False,
                f"implausible value {_fmt(value)}: outside [{lo:g}, {hi:g}]", quality_unit,
                details)
    if not math.isfinite(quality) or quality > max_quality:
        return CalibrationResult(
            parameter, value, quality, False,
            f"poor quality: {quality:.4g} {quality_unit} exceeds the limit {max_quality:g}",
            quality_unit, details)
    return CalibrationResult(parameter, value, quality, True, summary or "ok", quality_unit,
                             details)


def refused(parameter: str, why: str) -> CalibrationResult:
    """A refused result of ``parameter`` without a value, saying ``why``."""
    return CalibrationResult(parameter, None, float("nan"), False, why)


def refuse_on_error(parameter: str, fn: Callable[[], CalibrationResult]) -> CalibrationResult:
    """Run a procedure; a ``CalibrationError`` becomes a refused result with its message."""
    try:
        return fn()
    except CalibrationError as err:
        return refused(parameter, str(err))
