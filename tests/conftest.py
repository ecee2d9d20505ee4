"""Shared fixtures."""

from __future__ import annotations

import pytest

from core.config import RigConfig, load_config


@pytest.fixture
def rig() -> RigConfig:
    """The default rig configuration (configs/rig.toml), fresh per test."""
    return load_config()
