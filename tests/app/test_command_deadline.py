"""A command the web process stopped waiting for is not run by the loop later
(``app.loop_process``: the command's deadline): a loop slow to start (a real camera or CAN
adapter opening) took the commands queued meanwhile and ran them once it came up."""

from __future__ import annotations

import time

from app_helpers import TOKEN, make_settings, wait_for
from fake_runtime import FakeRuntime
from fastapi.testclient import TestClient

from app.api import create_app
from core.config import load_config

AUTH = {"X-Operator-Token": TOKEN}


class SlowStart(FakeRuntime):
    """The fake runtime, 3 s to start (named by the loop process: importable)."""

    def start(self):
        time.sleep(3.0)
        super().start()


def test_commands_queued_while_the_loop_starts_are_refused_not_run_later(tmp_path):
    app = create_app(make_settings(tmp_path), load_config(),
                     runtime_path="test_command_deadline:SlowStart")
    with TestClient(app) as c:
        sup = app.state.supervisor
        r = c.put("/api/mode", json={"mode": "ekf"}, headers=AUTH)
        assert r.status_code in (409, 503), r.text  # not answered in time, or refused late
        active = c.get("/api/calibration").json()["active"]
        body = {k: active[k] for k in ("image_distance_px", "kappa", "optical_axis_px",
                                       "lens_offset_m", "table_z_m")}
        r = c.post("/api/calibration", json={**body, "image_distance_px": 999.0},
                   headers=AUTH)
        assert r.status_code in (409, 503), r.text
        assert wait_for(lambda: sup.state == "running", 30)
        wait_for(lambda: sup.latest_telemetry is not None, 10)
        time.sleep(0.5)  # had they run, the loop would have said so by now
        assert sup.latest_telemetry.mode.value == "idle"
        assert app.state.calib_store.active_version == 0
        assert sup.config.calibration.image_distance_px == active["image_distance_px"]
        # the loop, up now, takes what it is sent
        assert c.put("/api/mode", json={"mode": "ekf"}, headers=AUTH).status_code == 200
        assert wait_for(lambda: sup.latest_telemetry.mode.value == "ekf", 5)
