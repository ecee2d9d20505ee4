"""The operator page against a flaky link and odd server text (the loop is the runtime test
double): one failed look at a running procedure, or a procedure's lost answer, does not
make it look finished (the page says the status is unknown and asks again until a look
says nothing runs), and text from the server ("<...>" in a refusal reason, a fit's error, a
proposal) shows as it is, never as markup."""

from __future__ import annotations

import json

import pytest

pytestmark = pytest.mark.browser

RUNNING = {"experiment": "pose_survey", "progress": 0.3, "samples": 3}
MARKUP = "<u>markup</u>"


def procedures_route(look: dict):
    """GET /api/procedures as the server answers it, with ``RUNNING`` while
    ``look["running"]``, and no answer (a dropped request) while ``look["fail"]``."""

    def handle(route):
        if route.request.method != "GET":
            route.fallback()
            return
        if look["fail"]:
            route.abort()
            return
        resp = route.fetch()
        data = resp.json()
        data["running"] = RUNNING if look["running"] else None
        route.fulfill(response=resp, json=data)

    return handle


def wizard_disabled(pg) -> bool:
    return pg.evaluate("[...document.querySelectorAll('#wizard button')]"
                       ".every((b) => b.disabled)")


def msg_has(pg, text: str, timeout_ms: int = 10000) -> None:
    pg.wait_for_function(f"document.getElementById('calib-msg').textContent"
                         f".includes({json.dumps(text)})", timeout=timeout_ms)


def test_a_failed_look_does_not_end_a_running_procedure(appliance, fresh_page):
    """A survey under way when the page loads: a dropped poll keeps the progress, the
    disabled wizard and the stop button; only a look that says nothing runs ends it."""
    served, settings = appliance
    look = {"fail": False, "running": True}
    pg = fresh_page(f"{served.url}/#token={settings.operator_token}",
                    lambda p: p.route("**/api/procedures", procedures_route(look)))
    msg_has(pg, "pose survey: running… 30 %")
    look["fail"] = True
    msg_has(pg, "status unknown, retrying")
    pg.wait_for_timeout(2500)  # more failed looks
    assert wizard_disabled(pg)
    assert pg.is_visible("#calib-stop") and pg.is_visible("#progress")
    look["fail"] = False
    msg_has(pg, "pose survey: running… 30 %")
    look["running"] = False
    msg_has(pg, "pose survey: ended")
    assert not wizard_disabled(pg)
    assert pg.is_hidden("#calib-stop") and pg.is_hidden("#progress")
    assert pg.js_errors == []


def test_a_procedure_whose_answer_is_lost_is_followed_until_it_ends(appliance, fresh_page):
    """The procedure's own request fails on the network (its long answer lost): the page
    follows it until a look says nothing runs, instead of taking it as finished."""
    served, settings = appliance
    look = {"fail": False, "running": False}

    def setup(p):
        p.route("**/api/procedures", procedures_route(look))
        p.route("**/api/procedures/image-distance", lambda route: route.abort())

    pg = fresh_page(f"{served.url}/#token={settings.operator_token}", setup)
    button = '#wizard button[data-proc="image-distance"]'
    pg.wait_for_selector(button, timeout=20000)
    look["running"] = True  # (the rendered procedure has none; this stands for a live one)
    pg.click(button)
    msg_has(pg, "image-distance: no answer")
    msg_has(pg, "image-distance: running… 30 %")
    assert wizard_disabled(pg)
    assert pg.is_visible("#progress")
    look["fail"] = True
    msg_has(pg, "status unknown, retrying")
    look["fail"] = False
    look["running"] = False
    msg_has(pg, "image-distance: ended")
    assert not pg.is_disabled(button)
    assert pg.is_hidden("#progress")
    assert pg.js_errors == []


def test_server_text_shows_as_text_not_markup(appliance, fresh_page):
    """The loop table's marker refusal (status over the WebSocket), the fitted numbers'
    errors and the proposals (an identification report) with "<...>" in them."""
    served, settings = appliance
    report = {
        "id": "r1", "model": {},
        "axes": {"x": {"rod_resonance": {"error": f"no peak {MARKUP}"},
                       "tracking_loop": {"margins": {"error": f"unstable {MARKUP}"}}}},
        "proposals": {f"predictor.{MARKUP}": f"value {MARKUP}",
                      "predictor.camera_robot_delay_intervals": 3},
        "withheld": {"predictor.camera_robot_delay_s": f"refused {MARKUP}"},
    }

    def add_reference(status: dict) -> dict:
        loop = status.get("loop") or {}
        status["loop"] = {**loop, "reference": {
            "share": 0.5, "images": 10, "last_reject": f"too few markers {MARKUP}"}}
        return status

    def with_reference(ws):
        server = ws.connect_to_server()

        def to_page(message):
            msg = json.loads(message)
            if msg.get("type") == "appliance":
                add_reference(msg["data"])
            ws.send(json.dumps(msg))

        server.on_message(to_page)

    def status_with_reference(route):
        # the page also asks /api/status (at its start, and when the socket's status feed
        # pauses for 3 s): that status must carry it too, or it redraws the table without
        # it between the wait and the checks below (seen once in CI)
        resp = route.fetch()
        route.fulfill(response=resp, json=add_reference(resp.json()))

    def setup(p):
        p.route_web_socket("**/ws/telemetry*", with_reference)
        p.route("**/api/status", status_with_reference)
        p.route("**/api/identify", lambda route: route.fulfill(
            json={"state": "done", "summary": f"summary {MARKUP}", "progress": 1.0}))
        p.route("**/api/identify/report", lambda route: route.fulfill(json=report))
        p.route("**/api/identify/bode/**", lambda route: route.fulfill(
            status=404, json={"detail": "none"}))

    pg = fresh_page(f"{served.url}/#token={settings.operator_token}", setup)
    pg.wait_for_function("document.getElementById('stages').textContent"
                         ".includes('too few markers')", timeout=20000)
    pg.wait_for_function("document.getElementById('ident-proposals').textContent"
                         ".includes('predictor.')", timeout=20000)
    for table in ("#stages", "#ident-numbers", "#ident-proposals"):
        assert MARKUP in pg.text_content(table), table
        assert pg.query_selector(f"{table} u") is None, table
    assert f"too few markers {MARKUP}" in pg.text_content("#stages")
    numbers = pg.text_content("#ident-numbers")
    assert f"no peak {MARKUP}" in numbers and f"unstable {MARKUP}" in numbers
    assert pg.text_content("#ident-numbers b") == "X"  # the axis heading stays bold
    # the proposal's checkbox carries its key as it is; the information-only one has none
    boxes = pg.eval_on_selector_all("#ident-proposals input[data-key]",
                                    "(els) => els.map((e) => [e.dataset.key, e.checked])")
    assert boxes == [[f"predictor.{MARKUP}", True]]
    assert f"value {MARKUP}" in pg.text_content("#ident-proposals")
    assert "3 (information)" in pg.text_content("#ident-proposals")
    # a withheld proposal is shown with its reason, nothing to tick
    assert (f"predictor.camera_robot_delay_snot proposed: refused {MARKUP}"
            in pg.text_content("#ident-proposals"))
    assert not pg.is_disabled("#apply-proposals")
    assert pg.js_errors == []


def test_a_refused_token_says_the_appliance_may_have_restarted(appliance, fresh_page):
    """A page left open across a restart in development mode holds the old token: the first
    change is refused (403). The page says why and how to go on, and shows itself view-only
    (it used to look fully live, with a bare "403 wrong operator token")."""
    served, _ = appliance
    pg = fresh_page(f"{served.url}/#token=an-old-token-from-the-last-run")
    pg.wait_for_selector("button[data-mode=kalman]", timeout=15000)
    assert pg.is_hidden("#readonly")
    pg.click("button[data-mode=kalman]")
    pg.wait_for_function("document.getElementById('msg').textContent.includes('403')",
                         timeout=10000)
    text = pg.text_content("#msg")
    assert "if the appliance restarted, it has a new one" in text and "#token=" in text
    assert pg.is_visible("#readonly") and "refused" in pg.get_attribute("#readonly", "title")
    assert pg.js_errors == []


def test_a_marker_sweep_on_the_simulated_rig_can_be_stopped_and_says_the_robot_is_idle(
        appliance, fresh_page):
    """The marker sweeps move the robot live on the simulated rig too: the page that starts
    one shows the stop button while it runs (it hid it there, E-STOP the only way out), and
    its result says the robot is idle afterwards."""
    served, _ = appliance
    held = []

    def setup(pg):
        pg.route("**/api/procedures/reference-survey", lambda route: held.append(route))

    pg = fresh_page(f"{served.url}/#token={appliance[1].operator_token}", setup)
    sel = '#wizard button[data-proc="reference-survey"]'
    pg.wait_for_selector(f"{sel}:not([disabled])", timeout=15000)
    pg.click(sel)
    pg.wait_for_function("!document.getElementById('calib-stop').classList.contains('hidden')",
                         timeout=10000)
    for _ in range(100):
        if held:
            break
        pg.wait_for_timeout(50)
    held[0].fulfill(json={"parameter": "reference.markers_xyz_m", "value": None,
                          "accepted": False, "reason": "no markers in view",
                          "quality": None, "saved_version": None})
    msg_has(pg, "the robot is idle now: pick a mode to play again")
    assert pg.is_hidden("#calib-stop")
    assert pg.js_errors == []
