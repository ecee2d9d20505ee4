"""Radial distortion model (seed eq. 11) and its inverse."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from core.pose.distortion import area_gain, distort, pixel_to_normalised, undistort


def test_forward_formula():
    xu, yu = undistort(0.3, -0.2, 0.08)
    k = 1 + 0.08 * (0.09 + 0.04)
    assert (xu, yu) == pytest.approx((0.3 * k, -0.2 * k))


@given(st.floats(-0.45, 0.45), st.floats(-0.35, 0.35), st.floats(-0.2, 0.3))
def test_inverse_roundtrip(x, y, kappa):
    xd, yd = distort(x, y, kappa)
    xu, yu = undistort(xd, yd, kappa)
    assert float(xu) == pytest.approx(x, abs=1e-10) and float(yu) == pytest.approx(y, abs=1e-10)


def test_area_gain_matches_numeric_jacobian():
    x, y, k, h = 0.3, 0.2, 0.08, 1e-6
    fx = (np.array(undistort(x + h, y, k)) - np.array(undistort(x - h, y, k))) / (2 * h)
    fy = (np.array(undistort(x, y + h, k)) - np.array(undistort(x, y - h, k))) / (2 * h)
    det = fx[0] * fy[1] - fx[1] * fy[0]
    assert area_gain(x, y, k) == pytest.approx(det, rel=1e-6)


def test_pixel_centre_convention():
    assert pixel_to_normalised(320, 240, 640, 480, 879.3) == (0.0, 0.0)
