"""Fixtures for the predictor tests."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture
def shot():
    """A drag-free shot without a bounce before Y = 0: p0, v0."""
    return np.array([0.1, 2.5, 0.25]), np.array([0.3, -6.0, 2.0])


@pytest.fixture
def bounce_shot():
    """A drag-free shot that bounces once before Y = 0."""
    return np.array([0.1, 2.5, 0.2]), np.array([0.3, -6.0, 1.0])
