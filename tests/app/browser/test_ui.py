"""The operator page in Debian's Chromium (Playwright), against a served appliance on the
real runtime (simulated rig): the preview and the telemetry update, a mode switch, a
threshold slider read back through the API, the e-stop and its fault banner. A screenshot
goes to test-output/."""

from __future__ import annotations

import pytest
from app_helpers import free_port, wait_for
from browser_helpers import OUT, api, served_appliance

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def appliance(tmp_path_factory):
    with served_appliance(tmp_path_factory.mktemp("ui"), scene=True,
                          viser_port=free_port()) as pair:
        yield pair


def test_operator_page_end_to_end(appliance, page):
    served, _settings = appliance
    # the live preview shows frames (MJPEG decoded by the browser)
    page.wait_for_function(
        "document.getElementById('preview').naturalWidth >= 320", timeout=30000)
    # the telemetry updates
    page.wait_for_function("Number(document.getElementById('fps').dataset.seq) > 0",
                           timeout=20000)
    s1 = int(page.get_attribute("#fps", "data-seq"))
    page.wait_for_function(f"Number(document.getElementById('fps').dataset.seq) > {s1 + 5}",
                           timeout=10000)
    # the 3-D scene iframe points at the viser port
    page.wait_for_function("document.getElementById('scene').src.length > 0", timeout=10000)
    assert f":{served.app.state.scene.port}/" in page.get_attribute("#scene", "src")
    assert served.app.state.scene.updates > 0  # the 3-D scene is fed from the telemetry

    # the calibration wizard lists the procedures the appliance has
    page.wait_for_function(
        "document.querySelector('#wizard button[data-proc=\"optical-axis\"]') !== null",
        timeout=15000)

    # the loop's health table says what table bounce the EKF uses (no rebound learned yet:
    # the rig's calibrated one)
    page.wait_for_function(
        "document.getElementById('stages').textContent.includes('table bounce')", timeout=15000)
    assert "0.877 / 0.244 (" in page.text_content("#stages")

    # switch mode
    page.click("button[data-mode=kalman]")
    try:
        page.wait_for_function("document.getElementById('mode').textContent === 'kalman'",
                               timeout=15000)
    except Exception as err:
        raise AssertionError(f"mode not switched; page says {page.text_content('#msg')!r}, "
                             f"{page.text_content('#mode')!r}; API "
                             f"{api(served.url, '/api/status')['process']}") from err
    assert api(served.url, "/api/mode")["mode"] == "kalman"
    assert page.locator("button[data-mode=kalman]").get_attribute("class") == "active"

    # move a threshold slider; read the new value back through the API
    page.wait_for_selector("#sl-max_chi2")
    page.eval_on_selector("#sl-max_chi2", """el => { el.value = '7.5';
        el.dispatchEvent(new Event('input')); el.dispatchEvent(new Event('change')); }""")
    page.wait_for_function("document.getElementById('msg').textContent.includes('max_chi2')",
                           timeout=10000)
    wait_for(lambda: api(served.url, "/api/tracer")["tracer"]["max_chi2"] == 7.5, 10)
    assert page.text_content("#out-max_chi2") == "7.5"

    # e-stop: no token needed, the fault banner appears
    page.click("#estop")
    page.wait_for_selector("#fault:not(.hidden)", timeout=10000)
    assert "EMERGENCY STOP" in page.text_content("#fault-text")
    assert api(served.url, "/api/status")["estop_latched"] is True
    OUT.mkdir(exist_ok=True)
    page.screenshot(path=str(OUT / "operator_page.png"), full_page=True)
    assert (OUT / "operator_page.png").stat().st_size > 10_000

    # a mode change is refused while e-stopped, the page says why
    page.click("button[data-mode=poly]")
    page.wait_for_function("document.getElementById('msg').textContent.includes('409')",
                           timeout=10000)
    assert api(served.url, "/api/mode")["mode"] == "idle"
    # reset with the token clears the e-stop from the banner (other *current* faults, e.g. a
    # camera dropout on a busy machine, would rightly stay)
    page.click("#reset")
    try:
        page.wait_for_function(
            "document.getElementById('fault').classList.contains('hidden') || "
            "!document.getElementById('fault-text').textContent.includes('EMERGENCY STOP')",
            timeout=15000)
    except Exception as err:
        raise AssertionError(f"banner still says {page.text_content('#fault-text')!r}; "
                             f"message {page.text_content('#msg')!r}") from err
    assert api(served.url, "/api/status")["estop_latched"] is False


def test_an_estop_the_server_never_got_says_so_and_stays(appliance, page):
    """E-STOP pressed while the server is unreachable: the banner says it was NOT sent
    (not "requested"), and stays after the server answers again until an e-stop or a
    reset goes through."""
    served, _settings = appliance
    page.wait_for_function("Number(document.getElementById('fps').dataset.seq) > 0",
                           timeout=20000)
    page.route("**/api/estop", lambda route: route.abort())
    page.click("#estop")
    page.wait_for_selector("#fault:not(.hidden)", timeout=10000)
    assert "not sent" in page.text_content("#fault-text").lower()
    assert api(served.url, "/api/status")["estop_latched"] is False
    page.unroute("**/api/estop")
    # the page's status poll brings the server's state back: the warning stays on it
    page.wait_for_timeout(2500)
    assert "was NOT sent" in page.text_content("#fault-text")
    page.click("#estop")  # now it goes through
    page.wait_for_function(
        "document.getElementById('fault-text').textContent.includes('EMERGENCY STOP active')",
        timeout=10000)
    assert api(served.url, "/api/status")["estop_latched"] is True
    page.click("#reset")
    wait_for(lambda: api(served.url, "/api/status")["estop_latched"] is False, 15)
    assert not page.js_errors, page.js_errors
