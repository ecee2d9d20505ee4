"""Hit command timing from the predicted impact time and the stroke latency."""

from __future__ import annotations

import pytest

from core.control.hit import HitTimer
from core.frames import Impact


def test_waits_while_the_next_frame_is_early_enough():
    h = HitTimer(stroke_latency_s=0.06, frame_period_s=0.02)
    assert h.update(Impact(0, 0, t_s=1.0), now_s=0.5) is None
    assert h.armed


def test_fires_on_the_last_frame_with_t_start_from_latency():
    h = HitTimer(stroke_latency_s=0.06, frame_period_s=0.02)
    cmd = h.update(Impact(0, 0, t_s=1.0), now_s=0.925)
    assert cmd is not None
    assert cmd.t_start_s == pytest.approx(0.94)
    assert h.strike_time(cmd) == pytest.approx(1.0)
    # once per ball
    assert h.update(Impact(0, 0, t_s=1.0), now_s=0.93) is None
    h.reset()
    assert h.update(Impact(0, 0, t_s=1.0), now_s=0.93) is not None


def test_late_estimate_starts_at_once_and_past_impacts_are_ignored():
    h = HitTimer(stroke_latency_s=0.06, frame_period_s=0.02)
    assert h.update(Impact(0, 0, t_s=1.0), now_s=1.01) is None
    cmd = h.update(Impact(0, 0, t_s=1.0), now_s=0.98)
    assert cmd.t_start_s == pytest.approx(0.98)
    assert h.update(None, 0.5) is None
