"""The operator page stays current on a long day (the loop is the runtime test double):
when the WebSocket's status feed stops the page asks /api/status itself; versions stored
elsewhere (another tab, the API, the command line), calibration and robot model alike,
reach its lists within 15 s and at once when the socket comes back; a slider the operator
clicked follows changes made elsewhere; and a server gone shows on the telemetry pill."""

from __future__ import annotations

import json
import urllib.request

import pytest
from app_helpers import TOKEN, wait_for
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


def store_robot_model_elsewhere(served) -> None:
    """A robot model version stored beside the page (as the command line would), the
    running one staying active."""
    store = served.app.state.robot_store
    active = store.active_version
    store.save(store.active(), "stored elsewhere")
    store.activate(active)


def robot_versions(page) -> int:
    return len(page.query_selector_all("#robot-versions li"))


def test_a_robot_model_stored_elsewhere_reaches_the_list(appliance, page):
    served, _ = appliance
    page.wait_for_selector("#robot-versions li", timeout=20000)
    n = robot_versions(page)
    store_robot_model_elsewhere(served)
    page.wait_for_function(
        f"document.querySelectorAll('#robot-versions li').length > {n}", timeout=20000)


def _page_with_a_telemetry_switch(fresh_page, url: str):
    """A page whose telemetry socket goes through a switch: ``link["up"] = False`` and
    closing ``link["routes"][-1]`` cut it (and refuse reconnects) until set True again."""
    link = {"up": True, "routes": []}

    def telemetry(ws):
        if not link["up"]:
            ws.close()
            return
        link["routes"].append(ws)
        ws.connect_to_server()

    pg = fresh_page(f"{url}/", lambda p: p.route_web_socket("**/ws/telemetry*", telemetry))
    return pg, link


def test_a_robot_model_stored_while_disconnected_shows_on_reconnect(appliance, fresh_page):
    """Stored while the page's socket is down: the list has it as soon as the socket is
    back (not only at the next 15 s refresh)."""
    served, _ = appliance
    pg, link = _page_with_a_telemetry_switch(fresh_page, served.url)
    pg.wait_for_selector("#robot-versions li", timeout=20000)
    pg.wait_for_function("document.getElementById('conn').textContent === 'live'",
                         timeout=20000)
    pg.wait_for_timeout(1000)  # the page's start-up looks are over
    n = robot_versions(pg)
    link["up"] = False
    link["routes"][-1].close()
    pg.wait_for_function("document.getElementById('conn').textContent === 'disconnected'",
                         timeout=5000)
    store_robot_model_elsewhere(served)
    pg.wait_for_timeout(1000)
    link["up"] = True
    pg.wait_for_function("document.getElementById('conn').textContent === 'live'",
                         timeout=15000)
    pg.wait_for_function(
        f"document.querySelectorAll('#robot-versions li').length > {n}", timeout=5000)
    assert pg.js_errors == []


def test_a_slider_the_operator_clicked_follows_changes_made_elsewhere(appliance, page):
    """A range input keeps the focus after the operator lets go of it: the page still
    takes the running value (another tab, the API) at its next refresh."""
    served, _ = appliance
    page.wait_for_selector("#sl-max_chi2", timeout=20000)
    page.click("#sl-max_chi2")  # pointer down and up on the track: the thumb jumps there
    assert page.evaluate("document.activeElement.id") == "sl-max_chi2"
    wait_for(lambda: api(served.url, "/api/tracer")["tracer"]["max_chi2"]
             == float(page.input_value("#sl-max_chi2")), 10)  # the click's change landed
    tracer = api(served.url, "/api/tracer")
    lo, step = tracer["ranges"]["max_chi2"]["min"], tracer["ranges"]["max_chi2"]["step"]
    moved = round(lo + 3 * step, 6)
    assert moved != tracer["tracer"]["max_chi2"]
    req = urllib.request.Request(
        f"{served.url}/api/tracer", method="PATCH",
        data=json.dumps({"max_chi2": moved}).encode(),
        headers={"Content-Type": "application/json", "X-Operator-Token": TOKEN})
    assert urllib.request.urlopen(req, timeout=10).status == 200
    page.wait_for_function(
        f"Number(document.getElementById('sl-max_chi2').value) === {moved}", timeout=15000)
    assert page.text_content("#out-max_chi2") == str(moved)
    assert page.evaluate("document.activeElement.id") == "sl-max_chi2"


def test_a_server_gone_shows_on_the_telemetry_pill(appliance, fresh_page):
    served, _ = appliance
    pg, link = _page_with_a_telemetry_switch(fresh_page, served.url)
    pg.wait_for_function("Number(document.getElementById('fps').dataset.seq) > 0",
                         timeout=20000)
    assert "bad" not in pg.get_attribute("#fps", "class")
    link["up"] = False
    link["routes"][-1].close()
    pg.wait_for_function(
        "document.getElementById('fps').classList.contains('bad') && "
        "document.getElementById('fps').textContent.includes('disconnected')", timeout=5000)
    pg.wait_for_timeout(2500)
    assert "no telemetry for " in pg.text_content("#fps")  # how long, counting
    link["up"] = True
    pg.wait_for_function("!document.getElementById('fps').classList.contains('bad')",
                         timeout=20000)
    assert pg.text_content("#fps").startswith("telemetry ")
    assert pg.js_errors == []
