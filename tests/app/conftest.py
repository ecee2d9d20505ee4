"""Fixtures for the appliance tests: an app served by TestClient around a real supervisor
and loop process. ``FAKE_RUNTIME`` is a test double of the runtime contract (tests only);
the browser and soak tests run the real ``core.runtime.RigRuntime``."""

from __future__ import annotations

import pytest
from app_helpers import FAKE_RUNTIME, make_settings, wait_for
from fastapi.testclient import TestClient

from app.api import create_app
from core.config import load_config


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    cfg = load_config()
    settings = make_settings(tmp_path_factory.mktemp("data"))
    app = create_app(settings, cfg, runtime_path=FAKE_RUNTIME)
    with TestClient(app) as c:
        wait_for(lambda: app.state.supervisor.latest_telemetry is not None)
        yield c


@pytest.fixture
def auth() -> dict:
    from app_helpers import TOKEN

    return {"X-Operator-Token": TOKEN}
