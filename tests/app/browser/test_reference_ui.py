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
    assert not page.js_errors, page.js_errors
