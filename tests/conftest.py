"""Shared fixtures."""

from __future__ import annotations

import pytest

from core.config import RigConfig, load_config


@pytest.fixture
def rig() -> RigConfig:
    """The default rig configuration (configs/rig.toml), fresh per test."""
    return load_config()


@pytest.fixture
def marker_rig(rig: RigConfig) -> RigConfig:
    """The default rig with the fixed reference markers (SPEC 8): in the simulated hall at
    the surveyed places ``[reference]`` names, and used by the product."""
    cfg = rig.model_copy(deep=True)
    cfg.sim.reference.markers_xyz_m = cfg.reference.markers_xyz_m
    cfg.reference.enabled = True
    return cfg
