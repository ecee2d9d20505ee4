"""The operator page on a rig with the fixed reference markers (configs/rig_reference.toml):
it says that the markers place the lens, and names why when they do not."""

from __future__ import annotations

import pytest
from browser_helpers import api, served_appliance

from core.config import CONFIG_DIR, load_config

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def appliance(tmp_path_factory):
    with served_appliance(tmp_path_factory.mktemp("ref"),
                          load_config(CONFIG_DIR / "rig_reference.toml")) as pair:
        yield pair


def test_the_page_says_the_markers_place_the_lens(appliance, page):
    served, _settings = appliance
    page.wait_for_function(
        "document.getElementById('ball').textContent.includes('lens by the markers')",
        timeout=30000)
    tel = api(served.url, "/api/telemetry")["data"]
    assert tel["lens_source"] == "reference" and tel["reference_reject"] is None
    # the health table: the share of the newest images the markers placed
    page.wait_for_function(
        "document.getElementById('stages').textContent.includes('lens by the markers')",
        timeout=15000)
    assert "100 % of" in page.text_content("#stages")
    assert not page.js_errors, page.js_errors


def test_the_delay_from_the_markers_runs_from_the_wizard_and_goes_to_the_loop(appliance, page):
    """The wizard's delay-markers button: the robot sweeps for 20 s (real time, the
    simulated rig), the page shows the delay, and with "save" the running loop takes it."""
    from core.config import CONFIG_DIR, load_config

    served, _settings = appliance
    sel = '#wizard button[data-proc="delay-markers"]'
    page.wait_for_selector(f"{sel}:not([disabled])", timeout=20000)
    assert page.is_checked("#calib-save")
    page.click(sel)
    page.wait_for_selector('#calib-result[data-procedure="delay-markers"]', timeout=60000)
    res = page.locator("#calib-result")
    assert res.get_attribute("data-accepted") == "true", res.text_content()
    value = float(res.get_attribute("data-value"))
    cam = load_config(CONFIG_DIR / "rig_reference.toml")
    assert value == pytest.approx(cam.camera.latency_s + cam.robot.motor_lag_s, abs=0.003)
    assert "applied to the running loop" in res.text_content()
    cfg = api(served.url, "/api/config")
    assert cfg["predictor"]["camera_robot_delay_s"] == pytest.approx(value)
    assert not page.js_errors, page.js_errors
