"""The operator page stays current on a long day (the loop is the runtime test double):
when the WebSocket's status feed stops the page asks /api/status itself, and versions
stored elsewhere (another tab, the API, the command line) reach its lists within 15 s."""

from __future__ import annotations

import json
import urllib.request

import pytest
from app_helpers import TOKEN
from browser_helpers import api

pytestmark = pytest.mark.browser


def test_a_stalled_status_feed_is_replaced_by_polling(appliance, page):
    served, _ = appliance
    page.wait_for_function("document.getElementById('fps').dataset.seq > 0", timeout=20000)
    hub = served.app.state.hub
    fanout = hub._fanout
    hub._fanout = lambda kind, raw: None if kind == "appliance" else fanout(kind, raw)
    try:
        with page.expect_request(lambda r: r.url.endswith("/api/status"), timeout=10000):
            pass
    finally:
        hub._fanout = fanout


def test_a_version_stored_elsewhere_reaches_the_list(appliance, page):
    served, _ = appliance
    page.wait_for_selector("#calib-versions li", timeout=20000)
    n = len(page.query_selector_all("#calib-versions li"))
    cal = api(served.url, "/api/calibration")["active"]
    cal = {k: v for k, v in cal.items() if k not in ("version", "created", "colour_table")}
    req = urllib.request.Request(
        f"{served.url}/api/calibration", method="POST",
        data=json.dumps({**cal, "kappa": 0.081}).encode(),
        headers={"Content-Type": "application/json", "X-Operator-Token": TOKEN})
    assert urllib.request.urlopen(req, timeout=10).status == 201
    page.wait_for_function(
        f"document.querySelectorAll('#calib-versions li').length > {n}", timeout=20000)
