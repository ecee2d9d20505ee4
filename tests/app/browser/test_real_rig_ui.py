"""The operator page on a rig with real hardware (a real camera source; the loop is the
runtime test double, which reads no device): the calibration wizard and the identification,
which render their data on the simulator, are disabled and the page says why."""

from __future__ import annotations

import pytest
from app_helpers import FAKE_RUNTIME
from browser_helpers import served_appliance

from core.config import OpenCVSource, load_config

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def appliance(tmp_path_factory):
    cfg = load_config()
    cfg.camera.source = OpenCVSource(type="opencv", device=0)
    with served_appliance(tmp_path_factory.mktemp("realui"), cfg,
                          runtime_path=FAKE_RUNTIME) as served_and_settings:
        yield served_and_settings


def test_the_simulator_procedures_are_disabled_and_the_identification_runs_live(appliance, page):
    page.wait_for_selector("#wizard-unavailable", timeout=20000)
    note = page.text_content("#wizard-unavailable")
    assert "simulated rig only" in note and "opencv" in note and "pongbot calibrate" in note
    buttons = {b.get_attribute("data-proc"): b
               for b in page.query_selector_all("#wizard button[data-proc]")}
    # only what takes its data from this rig: the bar in the live image, the delay from
    # the live identification (the colour table: by the clicks, not its button)
    usable = {name for name, b in buttons.items() if not b.is_disabled()}
    assert usable == {"image-distance", "delay", "delay-markers", "reference-survey",
                      "distortion", "offset", "optical-axis", "table-height", "table-bounce"}
    assert "bar of known length" in buttons["image-distance"].get_attribute("title")
    assert "image-distance" in note and "live identification" in note
    assert "optical-axis (a ball hanging still" in note
    assert "table-height (the robot parks low" in note
    assert "table-bounce (from the rebounds the EKF" in note
    assert "delay-markers (the robot sweeps" in note and "reference-survey (" in note
    # the identification runs live on this rig instead: enabled, and the page says how
    assert not page.is_disabled("#identify")
    assert page.is_visible("#ident-live-hint")
    assert "hang a ball still" in page.text_content("#ident-live-hint")
    assert "live on this rig" in page.get_attribute("#identify", "title")
    assert page.js_errors == []


def test_the_colour_table_from_clicks_works_on_a_real_camera(appliance, page):
    """"click ball" freezes a still of the camera's image in the preview; clicks on it are
    mapped to image pixels and sent with the colour procedure and the still's id, so the
    server trains on that very image (here the test double's black frame: ball and
    background alike, so the result is refused, with its reason)."""
    page.wait_for_function("document.getElementById('preview').naturalWidth >= 320",
                           timeout=30000)
    preview = page.locator("#preview")
    box = preview.bounding_box()
    page.click("#click-ball")
    page.wait_for_function("document.getElementById('preview').src.startsWith('blob:') && "
                           "document.getElementById('preview').naturalWidth >= 320",
                           timeout=15000)
    assert "still" in page.text_content("#calib-msg")
    preview.click(position={"x": box["width"] / 2, "y": box["height"] / 2})
    page.click("#click-background")
    preview.click(position={"x": box["width"] * 0.1, "y": box["height"] * 0.1})
    assert page.text_content("#click-count") == "ball 1 · background 1"
    with page.expect_request(lambda r: r.url.endswith("/api/procedures/colour")) as req:
        page.click("#click-train")
    body = req.value.post_data_json
    assert len(body["frame_id"]) == 8 and int(body["frame_id"], 16) >= 0
    (bc, br), = body["ball"]
    (gc, gr), = body["background"]
    assert abs(bc - 320) < 4 and abs(br - 240) < 4, body
    assert abs(gc - 64) < 4 and abs(gr - 48) < 4, body
    page.wait_for_function("document.getElementById('calib-result').dataset.procedure "
                           "=== 'colour'", timeout=15000)
    assert page.get_attribute("#calib-result", "data-accepted") == "false"
    # refused: the still and the clicks stay (to add to); "clear" goes back to live
    assert page.text_content("#click-count") == "ball 1 · background 1"
    assert page.get_attribute("#preview", "src").startswith("blob:")
    page.click("#click-clear")
    page.wait_for_function("document.getElementById('preview').src.includes('preview.mjpg')",
                           timeout=15000)
    assert page.text_content("#click-count") == "ball 0 · background 0"
    assert page.js_errors == []


def test_image_distance_takes_the_bar_from_the_page_and_the_rest_stays_off(appliance, page):
    """The bar's length and distance go with the request; the server measures it in the
    camera's image (the test double's black frame: no bar, refused with the reason); the
    procedures that would calibrate the simulator stay disabled after the run."""
    sel = "#wizard button[data-proc='image-distance']"
    page.wait_for_selector(f"{sel}:not([disabled])", timeout=20000)
    page.fill("#bar-length", "0.5")
    page.fill("#bar-distance", "1.2")
    with page.expect_request(
            lambda r: r.url.endswith("/api/procedures/image-distance")) as req:
        page.click(sel)
    body = req.value.post_data_json
    assert body["length_m"] == 0.5 and body["distance_m"] == 1.2
    page.wait_for_function("document.getElementById('calib-result').dataset.procedure "
                           "=== 'image-distance'", timeout=15000)
    assert page.get_attribute("#calib-result", "data-accepted") == "false"
    assert not page.is_disabled(sel)
    assert page.is_disabled("#wizard button[data-proc='colour']")  # by clicks, below
    # a checkerboard view: the black frame has no board, so it is not kept, and says why
    with page.expect_request(
            lambda r: r.url.endswith("/api/procedures/distortion/views")) as req:
        page.click("#board-capture")
    assert req.value.post_data_json == {"pattern": "9x6"}
    page.wait_for_function(
        "document.getElementById('calib-msg').textContent.includes('not kept')", timeout=10000)
    assert page.text_content("#board-views") == "0"
    # the offset sends where the still ball hangs (the test double refuses the survey),
    # once the operator has confirmed the workspace clear: the robot moves for it
    asked = []

    def accept(dialog):
        asked.append(dialog.message)
        dialog.accept()

    page.on("dialog", accept)  # the page is the module's: taken off again below
    page.fill("#offset-ball-y", "1.2")
    with page.expect_request(lambda r: r.url.endswith("/api/procedures/offset")) as req:
        page.click("#wizard button[data-proc='offset']")
    assert req.value.post_data_json["ball_xyz_m"] == [0.0, 1.2, 0.32]
    page.wait_for_function(
        "document.getElementById('calib-msg').textContent.startsWith('offset: ') && "
        "!document.getElementById('calib-msg').textContent.includes('running')",
        timeout=15000)
    page.wait_for_selector("#wizard button[data-proc='table-height']:not([disabled])",
                           timeout=20000)
    # the table height sends how long the robot watches from low
    page.fill("#watch-duration", "90")
    page.evaluate("""() => { const el = document.getElementById('calib-stop');
        window.stopShown = false;
        new MutationObserver(() => { if (!el.classList.contains('hidden'))
            window.stopShown = true; }).observe(el, { attributes: true }); }""")
    with page.expect_request(lambda r: r.url.endswith("/api/procedures/table-height")) as req:
        page.click("#wizard button[data-proc='table-height']")
    assert req.value.post_data_json["duration_s"] == 90
    page.wait_for_function(
        "document.getElementById('calib-msg').textContent.startsWith('table-height: ') && "
        "!document.getElementById('calib-msg').textContent.includes('running')",
        timeout=15000)
    # the stop button was shown while the robot watched, and is gone after
    assert page.evaluate("window.stopShown") and page.is_hidden("#calib-stop")
    page.remove_listener("dialog", accept)
    assert [m.split(":")[0] for m in asked] == ["offset", "table-height"], asked
    assert all("workspace clear" in m for m in asked), asked
    assert page.js_errors == []


def test_nothing_that_moves_the_robot_starts_unless_the_workspace_is_confirmed_clear(
        appliance, page):
    """A survey, a table watch and the identification (both its buttons) ask first on real
    hardware; answered no, no request goes out and the page says why."""
    page.wait_for_selector("#wizard button[data-proc='optical-axis']:not([disabled])",
                           timeout=20000)
    asked, sent = [], []

    def dismiss(dialog):
        asked.append(dialog.message)
        dialog.dismiss()

    def post(request):
        if request.method == "POST":
            sent.append(request.url)

    page.on("dialog", dismiss)
    page.on("request", post)
    try:
        _say_no_to_each(page)
    finally:
        page.remove_listener("dialog", dismiss)
        page.remove_listener("request", post)
    assert [m.split(":")[0] for m in asked] == ["offset", "optical-axis", "table-height",
                                               "identification", "identification"], asked
    assert "moves with white noise" in asked[-1]
    assert not [u for u in sent if "/api/procedures" in u or "/api/identify" in u], sent
    assert page.is_hidden("#calib-stop") and page.is_hidden("#progress")
    assert page.js_errors == []


def _say_no_to_each(page):
    for proc in ("offset", "optical-axis", "table-height"):
        page.click(f"#wizard button[data-proc='{proc}']")
        assert page.text_content("#calib-msg") == (
            f"{proc}: not started (the workspace was not confirmed clear)")
        assert not page.is_disabled(f"#wizard button[data-proc='{proc}']")
    page.click("#identify")
    page.wait_for_function("document.getElementById('calib-msg').textContent"
                           ".startsWith('identification: not started')", timeout=5000)
    page.click("#modes button[data-mode=identification]")
    page.wait_for_function("document.getElementById('msg').textContent"
                           ".startsWith('identification: not started')", timeout=5000)
    assert page.is_visible("#msg")
    page.wait_for_timeout(500)  # time for a request that should not go out


def test_a_survey_or_watch_under_way_is_followed_after_a_reload(appliance, page):
    """The page that asked has gone (a reload, another tab): a new page shows the live
    procedure's progress and the stop button until it ends, then gives the wizard back.
    (The loop is the test double here: the app's running procedure is set by hand.)"""
    from types import SimpleNamespace

    served, _ = appliance
    state = served.app.state
    state.live_procedure = SimpleNamespace(experiment="table_watch", progress=(0.4, 3))
    try:
        page.reload()
        page.wait_for_function(
            "document.getElementById('calib-msg').textContent.includes('40 % · 3 balls seen')",
            timeout=20000)
        assert page.is_visible("#calib-stop")
        assert page.is_disabled("#wizard button[data-proc='table-height']")
    finally:
        state.live_procedure = None
    page.wait_for_function(
        "document.getElementById('calib-msg').textContent.includes('table watch: ended')",
        timeout=20000)
    assert page.is_hidden("#calib-stop")
    assert not page.is_disabled("#wizard button[data-proc='table-height']")
    assert page.js_errors == []
