"""Helpers shared by the appliance tests (``tests/app`` is on sys.path under pytest, and the
spawned loop process inherits that path, so ``fake_runtime`` imports there too)."""

from __future__ import annotations

import time

from app.settings import Settings
from core.config import load_config

#: a test double of the runtime contract (tests only); see fake_runtime.py
FAKE_RUNTIME = "fake_runtime:FakeRuntime"
TOKEN = "test-operator-token-1234"


def wait_for(pred, timeout_s: float = 20.0, period_s: float = 0.02):
    """Poll ``pred`` until it is truthy; AssertionError after ``timeout_s``."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(period_s)
    raise AssertionError(f"condition not met within {timeout_s} s")


def make_settings(tmp_path, **kw) -> Settings:
    cfg = load_config()
    base = {"operator_token": TOKEN, "data_dir": tmp_path, "scene": False, "dev_mode": True}
    return Settings(**{**base, **kw}).resolved(cfg)
