"""The e-stop and the page's warnings on the operator page (the loop is the runtime test
double): the fault banner and the message line stay in view however far the page is
scrolled, the header's E-STOP button shows a latched e-stop, a pending e-stop shows at once
and is given up after 2 s (use the robot's own), and a malformed ``#token=`` link or a
browser without storage leaves the page (and its E-STOP button) working."""

from __future__ import annotations

import json
import time
import urllib.request

import pytest
from app_helpers import wait_for
from browser_helpers import api

pytestmark = pytest.mark.browser

#: the element is shown, inside the window and on top there (nothing covers its middle)
IN_VIEW = """(sel) => {
  const e = document.querySelector(sel);
  if (!e || e.classList.contains('hidden')) return 'hidden';
  const r = e.getBoundingClientRect();
  if (r.top < 0 || r.bottom > innerHeight || r.height === 0) return `off-screen: top ${r.top}`;
  const top = document.elementFromPoint(r.left + r.width / 2, r.top + r.height / 2);
  return e.contains(top) ? 'in view' : `covered by ${top && top.tagName}#${top && top.id}`;
}"""


def post(served, settings, path: str) -> dict:
    req = urllib.request.Request(
        served.url + path, data=b"{}", method="POST",
        headers={"Content-Type": "application/json",
                 "X-Operator-Token": settings.operator_token})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def reset_estop(served, settings):
    post(served, settings, "/api/fault/reset")
    wait_for(lambda: api(served.url, "/api/status")["estop_latched"] is False, 15)


def test_the_banner_and_messages_stay_in_view_scrolled_down(appliance, page):
    served, _settings = appliance
    page.wait_for_selector("#calib-versions li", timeout=20000)
    page.locator("#rollback").scroll_into_view_if_needed()
    assert page.evaluate("scrollY") > 300  # the header's pills are far above
    page.click("#rollback")  # version 0 only: nothing to roll back to, refused
    page.wait_for_function(
        "document.getElementById('msg').textContent.startsWith('roll back: 4')",
        timeout=10000)
    assert page.evaluate(IN_VIEW, "#msg") == "in view"
    page.click("#estop")
    page.wait_for_function(
        "document.getElementById('fault-text').textContent.includes('EMERGENCY STOP active')",
        timeout=10000)
    assert page.evaluate("scrollY") > 300
    assert page.evaluate(IN_VIEW, "#fault") == "in view"
    assert page.evaluate(IN_VIEW, "#reset") == "in view"
    # the header says so too, where the pills still say the loop runs
    page.wait_for_function("document.getElementById('estop').dataset.state === 'latched'",
                           timeout=10000)
    assert page.text_content("#estop") == "E-STOP ACTIVE"
    assert "latched" in page.get_attribute("#estop", "class")
    # released from the banner, scrolled as it is
    page.click("#reset")
    wait_for(lambda: api(served.url, "/api/status")["estop_latched"] is False, 15)
    page.wait_for_function("document.getElementById('estop').textContent === 'E-STOP'",
                           timeout=10000)
    assert "latched" not in page.get_attribute("#estop", "class")
    assert not page.js_errors, page.js_errors


def test_an_estop_without_an_answer_shows_at_once_and_is_given_up(appliance, page):
    """The request hangs (a stalled link): "sending e-stop…" at once, and after 2 s the
    banner says it is not confirmed and to use the robot's own e-stop; the status feed
    keeps the warning until an e-stop goes through."""
    served, settings = appliance
    page.wait_for_function("Number(document.getElementById('fps').dataset.seq) > 0",
                           timeout=20000)
    held = []
    page.route("**/api/estop", held.append)  # never answered
    try:
        t0 = time.monotonic()
        page.click("#estop")
        page.wait_for_function(
            "!document.getElementById('fault').classList.contains('hidden') && "
            "document.getElementById('fault-text').textContent.includes('sending e-stop')",
            timeout=1000)
        assert page.text_content("#estop") == "SENDING…"
        page.wait_for_function(
            "document.getElementById('fault-text').textContent.includes('NOT CONFIRMED')",
            timeout=6000)
        assert time.monotonic() - t0 > 1.5
        assert held, "the e-stop request never left the page"
        assert "robot's own e-stop" in page.text_content("#fault-text")
        assert page.text_content("#estop") == "E-STOP"
    finally:
        page.unroute("**/api/estop")
    assert api(served.url, "/api/status")["estop_latched"] is False
    page.wait_for_timeout(2500)  # status updates meanwhile: the warning stays
    assert "may NOT have been sent" in page.text_content("#fault-text")
    page.click("#estop")  # now it goes through
    page.wait_for_function(
        "document.getElementById('fault-text').textContent.includes('EMERGENCY STOP active')",
        timeout=10000)
    reset_estop(served, settings)
    assert not page.js_errors, page.js_errors


def test_a_malformed_token_link_leaves_the_estop_working(appliance, fresh_page):
    served, settings = appliance
    pg = fresh_page(f"{served.url}/#token=abc%zz")
    try:
        pg.wait_for_function(
            "document.getElementById('msg').textContent.includes('malformed')", timeout=10000)
        assert pg.is_visible("#msg") and pg.is_visible("#readonly")
        assert pg.input_value("#token") == ""
        assert "#token" not in pg.url  # the bad link is gone from the address bar
        pg.wait_for_selector("#wizard button", timeout=20000)  # the rest of the page started
        pg.click("#estop")
        wait_for(lambda: api(served.url, "/api/status")["estop_latched"] is True, 10)
        pg.wait_for_function(
            "document.getElementById('fault-text').textContent.includes('EMERGENCY STOP')",
            timeout=10000)
        assert pg.js_errors == []
    finally:
        reset_estop(served, settings)


def test_a_browser_without_storage_keeps_the_token_for_the_page(appliance, fresh_page):
    served, settings = appliance

    def no_storage(pg):
        pg.add_init_script("""Object.defineProperty(window, 'localStorage', {
            get() { throw new DOMException('storage is off', 'SecurityError'); } });""")

    pg = fresh_page(f"{served.url}/#token={settings.operator_token}", no_storage)
    pg.wait_for_function(
        "document.getElementById('msg').textContent.includes('cannot be kept')", timeout=10000)
    assert pg.is_hidden("#readonly")
    assert pg.input_value("#token") == settings.operator_token
    pg.wait_for_selector("button[data-mode=kalman]", timeout=20000)
    pg.click("button[data-mode=kalman]")  # a change: the token goes with it
    wait_for(lambda: api(served.url, "/api/mode")["mode"] == "kalman", 10)
    pg.click("button[data-mode=idle]")
    wait_for(lambda: api(served.url, "/api/mode")["mode"] == "idle", 10)
    assert pg.js_errors == []
