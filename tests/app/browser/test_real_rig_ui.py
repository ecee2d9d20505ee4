"""The operator page on a rig with real hardware (a real camera source; the loop is the
runtime test double, which reads no device): the calibration wizard and the identification,
which render their data on the simulator, are disabled and the page says why."""

from __future__ import annotations

import pytest
from app_helpers import FAKE_RUNTIME, ServedApp, make_settings, wait_for

from app.api import create_app
from core.config import OpenCVSource, load_config

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def appliance(tmp_path_factory):
    cfg = load_config()
    cfg.camera.source = OpenCVSource(type="opencv", device=0)
    settings = make_settings(tmp_path_factory.mktemp("realui"))
    app = create_app(settings, cfg, runtime_path=FAKE_RUNTIME)
    with ServedApp(app) as served:
        wait_for(lambda: app.state.supervisor.latest_telemetry is not None, 60)
        yield served, settings


def test_the_simulator_procedures_are_disabled_and_explained(appliance, page):
    page.wait_for_selector("#wizard-unavailable", timeout=20000)
    note = page.text_content("#wizard-unavailable")
    assert "simulated rig only" in note and "opencv" in note and "pongbot calibrate" in note
    buttons = page.query_selector_all("#wizard button[data-proc]")
    assert buttons and all(b.is_disabled() for b in buttons)
    assert page.is_disabled("#identify")
    assert page.js_errors == []
