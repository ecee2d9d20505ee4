"""The tracer card's "Back to the rig file's settings" (the runtime test double): a slider
moved from the page (kept across restarts in settings.json) goes back to the rig file's
value after the operator confirms, and the kept file is gone."""

from __future__ import annotations

import pytest
from app_helpers import wait_for
from browser_helpers import api

from app.settings_store import FILE_NAME
from core.config import load_config

pytestmark = pytest.mark.browser


def test_a_moved_slider_goes_back_to_the_rig_files_value(appliance, page):
    served, settings = appliance
    rig_value = load_config().tracer.min_fill
    slider = page.wait_for_selector("#sl-min_fill", timeout=20000)
    moved = round(rig_value - 0.1, 2)
    slider.evaluate(f"(el) => {{ el.value = {moved}; el.dispatchEvent(new Event('change')); }}")
    wait_for(lambda: api(served.url, "/api/tracer")["tracer"]["min_fill"] == moved, 10)
    # the running value is served as the loop takes it; the file follows (an fsync later)
    wait_for(lambda: (settings.data_dir / FILE_NAME).exists(), 10)
    page.wait_for_function("document.getElementById('settings-state').textContent"
                           ".includes('changed')", timeout=10000)
    dialogs = []
    page.once("dialog", lambda d: (dialogs.append(d.message), d.accept()))
    page.click("#config-reset")
    wait_for(lambda: api(served.url, "/api/tracer")["tracer"]["min_fill"] == rig_value, 10)
    page.wait_for_function(
        f"Number(document.getElementById('sl-min_fill').value) === {rig_value}", timeout=10000)
    assert "rig file's settings" in dialogs[0]
    wait_for(lambda: not (settings.data_dir / FILE_NAME).exists(), 10)
    page.wait_for_function("document.getElementById('settings-state').textContent"
                           ".includes('the rig file')", timeout=10000)
    assert not page.js_errors
