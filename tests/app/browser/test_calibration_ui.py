"""The calibration wizard and the identification in the operator page (Debian's Chromium via
Playwright) against a served appliance on the real runtime (simulated rig): one calibration
procedure run from the page (result with value and quality shown, stored as a new version
that the version list shows, rolled back from the page) and one short identification (the
Bode plots drawn on the canvases, the fitted numbers and proposals shown, the predictor's
delay applied hot and the robot model -- the product's belief -- applied hot too, without
touching the physical robot, listed as robot model v1, drawn as the Bode model curve and
rolled back from the page). A screenshot goes to test-output/."""

from __future__ import annotations

import json

import pytest
from app_helpers import wait_for
from browser_helpers import OUT, api, served_appliance

from core.config import load_config

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def appliance(tmp_path_factory):
    with served_appliance(tmp_path_factory.mktemp("calui")) as pair:
        yield pair


def test_calibration_step_and_rollback(appliance, page):
    served, _ = appliance
    page.wait_for_selector('#wizard button[data-proc="image-distance"]', timeout=15000)
    assert page.is_checked("#calib-save")
    page.click('#wizard button[data-proc="image-distance"]')
    page.wait_for_selector('#calib-result[data-procedure="image-distance"]', timeout=20000)
    res = page.locator("#calib-result")
    assert res.get_attribute("data-accepted") == "true", res.text_content()
    value = json.loads(res.get_attribute("data-value"))
    text = res.text_content()
    assert "ACCEPTED" in text and "image_distance_px" in text and "quality" in text
    assert f"{value:.4f}" in text  # the value itself is shown
    truth = load_config().camera.image_distance_px  # the simulated camera's own
    assert abs(value - truth) / truth < 0.02
    # stored as version 1, active, in the page's version list and in the store
    assert res.get_attribute("data-saved-version") == "1"
    page.wait_for_selector('#calib-versions li[data-version="1"].active', timeout=10000)
    cal = api(served.url, "/api/calibration")
    assert cal["active"]["version"] == 1
    assert cal["active"]["image_distance_px"] == pytest.approx(value)
    wait_for(lambda: api(served.url, "/api/status")["calibration_version"] == 1, 15)
    # roll back from the page: version 0 active again, version 1 still listed (activatable)
    page.click("#rollback")
    page.wait_for_selector('#calib-versions li[data-version="0"].active', timeout=10000)
    assert api(served.url, "/api/calibration")["active"]["version"] == 0
    page.wait_for_selector('#calib-versions li[data-version="1"] button', timeout=5000)
    page.click('#calib-versions li[data-version="1"] button')
    page.wait_for_selector('#calib-versions li[data-version="1"].active', timeout=10000)
    assert api(served.url, "/api/calibration")["active"]["version"] == 1
    assert not page.js_errors, page.js_errors


def test_identification_draws_the_bode_plots(appliance, page):
    served, _ = appliance
    page.fill("#ident-duration", "25")  # simulated seconds: 1250 samples at 50 Hz
    page.select_option("#ident-axes", "x")
    # the modes bar's identification starts the same run as the card's #identify (the loop
    # refuses it as a mode switch); on the simulated rig it asks no confirmation (known
    # once the procedures are listed: before, the page would ask)
    page.wait_for_selector('#wizard button[data-proc="image-distance"]', timeout=15000)
    dialogs = []

    def dismiss(dialog):
        dialogs.append(dialog.message)
        dialog.dismiss()

    page.on("dialog", dismiss)  # the page is the module's: taken off again below
    page.click("#modes button[data-mode=identification]")
    try:
        page.wait_for_function(
            "Number(document.getElementById('bode').dataset.points || 0) > 100", timeout=45000)
    except Exception as err:
        raise AssertionError(f"no Bode plot; page says {page.text_content('#calib-msg')!r}, "
                             f"API {api(served.url, '/api/identify')}") from err
    assert page.get_attribute("#bode", "data-drawn") == "x/H_robot"
    page.remove_listener("dialog", dismiss)
    assert dialogs == []
    bode = api(served.url, "/api/identify/bode/x/H_robot")
    drawable = sum(f > 0 and m is not None
                   for f, m in zip(bode["f_hz"], bode["magnitude_db"], strict=True))
    assert int(page.get_attribute("#bode", "data-points")) == drawable  # every point drawn
    # every canvas has drawn pixels: the measured curve colour appears in magnitude/phase
    for cid in ("bode-mag", "bode-phase", "bode-coh"):
        lit = page.evaluate(f"""() => {{
            const c = document.getElementById('{cid}');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let blue = 0, any = 0;
            for (let i = 0; i < d.length; i += 4) {{
                if (d[i + 3] > 0) any++;
                if (d[i + 2] > 200 && d[i] < 140 && d[i + 3] > 100) blue++;
            }}
            return [any, blue, c.toDataURL().length];
        }}""")
        assert lit[0] > 2000 and lit[1] > 100 and lit[2] > 5000, (cid, lit)
    # the selector offers every identified system of the axis; switching redraws
    opts = page.eval_on_selector_all("#bode-select option", "os => os.map(o => o.value)")
    assert set(opts) == {"x/S", "x/H_tot", "x/H_robot", "x/H_camera"}
    page.select_option("#bode-select", "x/H_camera")
    page.wait_for_function("document.getElementById('bode').dataset.drawn === 'x/H_camera'")
    # hover read-out
    mag = page.locator("#bode-mag")
    mag.scroll_into_view_if_needed()
    box = mag.bounding_box()
    mag.hover(position={"x": box["width"] * 0.5, "y": box["height"] * 0.5})
    page.wait_for_function(
        "document.getElementById('bode-readout').textContent.startsWith('f = ')", timeout=5000)
    readout = page.text_content("#bode-readout")
    assert "f = " in readout and "Hz" in readout and "coherence" in readout, readout
    # the fitted numbers and the proposals
    numbers = page.text_content("#ident-numbers")
    for word in ("H_robot", "ωn", "ζ", "rod resonance", "PM", "GM"):
        assert word in numbers, (word, numbers)
    rep = api(served.url, "/api/identify/report")
    assert "predictor.camera_robot_delay_s" in page.text_content("#ident-proposals")
    OUT.mkdir(exist_ok=True)
    page.screenshot(path=str(OUT / "calibration_identification.png"), full_page=True)
    assert (OUT / "calibration_identification.png").stat().st_size > 10_000
    # apply the proposals (authenticated API). The predictor's delay alone: taken by the
    # running loop, no restart
    prop = rep["proposals"]
    before = api(served.url, "/api/config")
    pid0 = api(served.url, "/api/status")["process"]["pid"]
    for key in ("robot_model.plant_wn_hz", "robot_model.plant_zeta",
                "robot_model.plant_delay_s"):
        page.uncheck(f'#ident-proposals input[data-key="{key}"]')
    page.click("#apply-proposals")
    page.wait_for_function(
        "document.getElementById('apply-msg').dataset.state === 'applied'", timeout=15000)
    assert "robot model" not in page.text_content("#apply-msg")
    cfg = api(served.url, "/api/config")
    assert cfg["predictor"]["camera_robot_delay_s"] == pytest.approx(
        prop["predictor.camera_robot_delay_s"])
    assert cfg["predictor"]["camera_robot_delay_s"] != before["predictor"][
        "camera_robot_delay_s"]
    assert cfg["robot"] == before["robot"] and cfg["robot_model"] == before["robot_model"]
    assert api(served.url, "/api/status")["process"]["pid"] == pid0
    # the robot model (the product's belief): taken by the running loop, no restart, the
    # physical robot (the simulator's) untouched; it becomes robot model v1 and the Bode
    # plot's model curve is drawn from it
    page.wait_for_selector('#robot-versions li[data-version="0"].active', timeout=10000)
    assert "robot model v0" in page.text_content("#bode-legend")
    for key in ("robot_model.plant_wn_hz", "robot_model.plant_zeta",
                "robot_model.plant_delay_s"):
        page.check(f'#ident-proposals input[data-key="{key}"]')
    page.click("#apply-proposals")
    page.wait_for_function(
        "['applied', 'refused'].includes(document.getElementById('apply-msg').dataset.state)",
        timeout=60000)
    msg = page.text_content("#apply-msg")
    assert msg.startswith("applied") and "robot model v1 active" in msg, msg
    cfg = api(served.url, "/api/config")
    assert cfg["robot_model"]["plant_wn_hz"] == pytest.approx(prop["robot_model.plant_wn_hz"])
    assert cfg["robot_model"]["plant_delay_s"] == pytest.approx(
        prop["robot_model.plant_delay_s"])
    assert cfg["robot"] == before["robot"]
    assert api(served.url, "/api/status")["process"]["pid"] == pid0
    page.wait_for_selector('#robot-versions li[data-version="1"].active', timeout=10000)
    page.wait_for_function(
        "document.getElementById('bode-legend').textContent.includes('robot model v1')",
        timeout=10000)
    # roll back from the page: the rig file's robot model (v0) again, still no restart
    page.click("#robot-rollback")
    page.wait_for_selector('#robot-versions li[data-version="0"].active', timeout=60000)
    cfg = api(served.url, "/api/config")
    assert cfg["robot_model"] == before["robot_model"] and cfg["robot"] == before["robot"]
    assert "v0 active" in page.text_content("#robot-msg")
    assert api(served.url, "/api/status")["process"]["pid"] == pid0
    assert not page.js_errors, page.js_errors


def test_a_result_that_is_not_stored_says_why(appliance, page):
    page.wait_for_selector('#wizard button[data-proc="colour"]', timeout=15000)
    assert page.is_checked("#calib-save")
    page.click('#wizard button[data-proc="colour"]')
    page.wait_for_selector('#calib-result[data-procedure="colour"]', timeout=60000)
    text = page.text_content("#calib-result")
    assert "not stored: " in text and "not a calibration field" in text, text
    assert not page.js_errors, page.js_errors


def test_a_run_started_elsewhere_is_followed(appliance, page):
    """An identification started by another tab (here: the API) shows its progress on this
    page within a few seconds; stopped early it ends: analysed ("stopped") when the
    simulated experiment got far enough for the spectra's window before the stop came (how
    far depends on the machine's speed: 48 % on a fast one), else "failed" with the
    reason."""
    import urllib.request

    served, settings = appliance

    def post(path: str, body: dict | None = None) -> dict:
        req = urllib.request.Request(
            served.url + path, data=json.dumps(body or {}).encode(), method="POST",
            headers={"Content-Type": "application/json",
                     "X-Operator-Token": settings.operator_token})
        with urllib.request.urlopen(req, timeout=30) as r:
            return json.loads(r.read())

    page.wait_for_selector('#wizard button[data-proc="colour"]', timeout=15000)
    page.wait_for_function("document.getElementById('fps').dataset.seq > 0", timeout=20000)
    page.wait_for_timeout(2000)  # the page's start-up (its own look at /api/identify) is over
    post("/api/identify", {"duration_s": 60, "axes": "x"})
    page.wait_for_selector("#progress:not(.hidden)", timeout=15000)
    assert page.is_disabled("#identify")
    post("/api/identify/stop")
    page.wait_for_function(
        "/identification: (stopped|failed) /.test(document.getElementById('calib-msg')"
        ".textContent)", timeout=20000)
    text = page.text_content("#calib-msg")
    job = json.loads(urllib.request.urlopen(served.url + "/api/identify", timeout=30).read())
    assert job["state"] in ("stopped", "failed") and f"identification: {job['state']} " in text
    if job["state"] == "failed":
        assert job["error"] and job["error"] in text, text  # with the reason
    assert not page.is_disabled("#identify")
    assert not page.js_errors, page.js_errors
