"""Setpoint safety: NaN refusal, workspace clamp, rate/acceleration limits, stopping margin."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.config import WorkspaceConfig
from core.control.limits import SetpointLimiter

WS = WorkspaceConfig()
TOL = 1e-9


def test_validate_names_nan_and_inf():
    with pytest.raises(ValueError, match="setpoint y is NaN"):
        SetpointLimiter.validate([0.0, float("nan"), 0.0])
    with pytest.raises(ValueError, match="setpoint z is infinite"):
        SetpointLimiter.validate([0.0, 0.0, float("-inf")])
    with pytest.raises(ValueError, match="3 components"):
        SetpointLimiter.validate([0.0, 0.0])


def test_clamp_position():
    lim = SetpointLimiter(WS)
    np.testing.assert_array_equal(lim.clamp_position([5.0, -1.0, 0.3]),
                                  [WS.x_max_m, WS.y_min_m, 0.3])


def test_velocity_limited_and_reaches_target():
    lim = SetpointLimiter(WS)
    lim.reset(np.zeros(3), 0.0)
    xs = [lim.apply(np.array([0.7, 0.0, 0.0]), 0.02 * k) for k in range(1, 100)]
    v = np.diff(np.array(xs)[:, 0]) / 0.02
    assert v.max() <= WS.v_max_mps + TOL
    assert xs[-1][0] == pytest.approx(0.7)


def test_stopping_margin_brakes_before_the_wall():
    lim = SetpointLimiter(WS)
    lim.reset(np.array([0.0, 0.0, 0.2]), 0.0)
    # ask for a point beyond the wall: it must stop *at* the wall, never beyond
    xs = [lim.apply(np.array([9.0, 0.0, 0.2]), 0.02 * k)[0] for k in range(1, 60)]
    assert max(xs) <= WS.x_max_m + TOL
    v = np.diff(xs) / 0.02
    assert np.max(np.abs(np.diff(v))) / 0.02 <= WS.a_max_mps2 + 1e-6
    assert xs[-1] == pytest.approx(WS.x_max_m, abs=1e-6)


def test_same_instant_does_not_move():
    lim = SetpointLimiter(WS)
    lim.reset(np.zeros(3), 1.0)
    np.testing.assert_array_equal(lim.apply(np.array([0.5, 0, 0]), 1.0), np.zeros(3))


coord = st.floats(min_value=-3.0, max_value=3.0, allow_nan=False)
step = st.tuples(coord, coord, coord, st.floats(min_value=0.001, max_value=0.1))


@settings(max_examples=150, deadline=None)
@given(st.lists(step, min_size=2, max_size=60))
def test_property_never_leaves_workspace_or_limits(seq):
    lim = SetpointLimiter(WS)
    lim.reset(np.array(WS.park_xyz_m), 0.0)
    t = 0.0
    x_prev, v_prev = lim.position, np.zeros(3)
    for x, y, z, dt in seq:
        t += dt
        x1 = lim.apply(np.array([x, y, z]), t)
        assert lim.inside(x1)
        v1 = (x1 - x_prev) / dt
        assert np.all(np.abs(v1) <= WS.v_max_mps + 1e-6)
        assert np.all(np.abs(v1 - v_prev) / dt <= WS.a_max_mps2 * (1 + 1e-6) + 1e-6)
        # stopping margin: from here it can still brake inside the workspace
        stop = x1 + np.sign(v1) * v1**2 / (2 * WS.a_max_mps2)
        assert lim.inside(stop, tol_m=1e-6)
        x_prev, v_prev = x1, v1
