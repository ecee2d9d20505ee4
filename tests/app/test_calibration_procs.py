"""/api/procedures and /api/identify on a minimal app (the router alone, a fake loop)."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from app.calib_store import CalibrationStore
from app.routes import calibration_procs
from core.config import load_config

TOKEN = "procs-test-token"
H = {"X-Operator-Token": TOKEN}


class FakeSupervisor:
    def __init__(self, cfg, refuse=False):
        self.config = cfg
        self.applied = []
        self.refuse = refuse
        self.config_lock = threading.RLock()

    def apply_config(self, cfg):
        from app.supervisor import CommandRefused

        if self.refuse:
            raise CommandRefused("loop refuses")
        self.applied.append(cfg)
        self.config = cfg


@pytest.fixture
def client(tmp_path):
    cfg = load_config()
    cfg.sim.camera.render_background = False
    app = FastAPI()
    app.include_router(calibration_procs.router)
    app.state.settings = SimpleNamespace(operator_token=TOKEN)
    app.state.calib_store = CalibrationStore(tmp_path, cfg.calibration)
    app.state.supervisor = FakeSupervisor(cfg)
    with TestClient(app) as c:
        c.app_state = app.state
        yield c


def test_list_and_run_a_procedure(client):
    names = [p["name"] for p in client.get("/api/procedures").json()["procedures"]]
    assert "optical-axis" in names
    r = client.post("/api/procedures/optical-axis", json={}, headers=H)
    assert r.status_code == 200
    body = r.json()
    assert body["accepted"] and body["parameter"] == "optical_axis_px"
    assert body["saved_version"] is None
    assert client.app_state.calib_store.active_version == 0


def test_save_applies_then_stores(client):
    r = client.post("/api/procedures/table-height", json={"save": True}, headers=H)
    assert r.status_code == 200 and r.json()["saved_version"] == 1
    store = client.app_state.calib_store
    assert store.active_version == 1
    assert client.app_state.supervisor.applied[-1].calibration.version == 1


def test_refusals(client):
    assert client.post("/api/procedures/optical-axis", json={}).status_code == 401
    assert client.post("/api/procedures/nope", json={}, headers=H).status_code == 404
    assert client.post("/api/procedures/colour", json={"seed": -1},
                       headers=H).status_code == 422
    client.app_state.supervisor.refuse = True
    r = client.post("/api/procedures/table-height", json={"save": True}, headers=H)
    assert r.status_code == 409
    assert client.app_state.calib_store.active_version == 0  # nothing stored


def test_identification_runs_in_the_background_and_serves_bode_data(client):
    assert client.get("/api/identify").json()["state"] == "idle"
    assert client.get("/api/identify/report").status_code == 404
    r = client.post("/api/identify", json={"duration_s": 25, "axes": "x"}, headers=H)
    assert r.status_code == 202
    assert client.post("/api/identify", json={"duration_s": 25}, headers=H).status_code in (
        409, 202)
    end = time.monotonic() + 120
    while client.get("/api/identify").json()["state"] == "running":
        assert time.monotonic() < end
        time.sleep(0.2)
    st = client.get("/api/identify").json()
    assert st["state"] == "done", st
    assert "H_robot" in st["summary"]
    rep = client.get("/api/identify/report").json()
    assert 0.02 < rep["axes"]["x"]["H_robot"]["delay_s"] < 0.07
    b = client.get("/api/identify/bode/x/H_robot").json()
    assert len(b["f_hz"]) == len(b["magnitude_db"]) == len(b["coherence"])
    assert b["fit"] is not None and b["model"] is not None
    assert client.get("/api/identify/bode/z/H_robot").status_code == 404
    # the delay procedure takes the identified camera-vs-robot delay
    d = client.post("/api/procedures/delay", json={}, headers=H).json()
    assert d["accepted"] and 0.12 < d["value"] < 0.17


def test_delay_without_identification_refused(client):
    d = client.post("/api/procedures/delay", json={}, headers=H).json()
    assert not d["accepted"] and "identification first" in d["reason"]


def test_early_stop_with_too_little_data_fails_with_a_reason(client):
    r = client.post("/api/identify", json={"duration_s": 600, "axes": "x"}, headers=H)
    assert r.status_code == 202
    time.sleep(0.5)
    st = client.post("/api/identify/stop", headers=H).json()
    assert st["state"] == "failed" and "1024" in st["error"]
    assert client.post("/api/identify/stop", headers=H).status_code == 409


def _run_identification(client, **body):
    r = client.post("/api/identify", json={"duration_s": 25, "axes": "x", **body}, headers=H)
    assert r.status_code == 202
    end = time.monotonic() + 120
    while client.get("/api/identify").json()["state"] == "running":
        assert time.monotonic() < end
        time.sleep(0.2)
    assert client.get("/api/identify").json()["state"] == "done"


def test_apply_proposals_validated_and_refusal_keeps_the_config(client):
    sup = client.app_state.supervisor
    assert client.post("/api/identify/apply", json={}, headers=H).status_code == 404
    _run_identification(client)
    prop = client.get("/api/identify/report").json()["proposals"]
    before = sup.config
    assert client.post("/api/identify/apply", json={}).status_code == 401
    r = client.post("/api/identify/apply", json={"keys": ["robot.nope"]}, headers=H)
    assert r.status_code == 422 and "robot.nope" in r.json()["detail"]
    sup.refuse = True
    r = client.post("/api/identify/apply", json={}, headers=H)
    assert r.status_code == 409 and sup.config is before  # previous state kept
    sup.refuse = False
    r = client.post("/api/identify/apply", json={"keys": ["predictor.camera_robot_delay_s"]},
                    headers=H)
    assert r.status_code == 200, r.text
    assert sup.config.predictor.camera_robot_delay_s == pytest.approx(
        prop["predictor.camera_robot_delay_s"])
    assert sup.config.robot.plant_wn_hz == before.robot.plant_wn_hz  # not asked for
    r = client.post("/api/identify/apply", headers=H)  # no body: every config proposal
    assert r.status_code == 200, r.text
    assert set(r.json()["applied"]) == set(prop) - {"predictor.camera_robot_delay_intervals"}
    assert sup.config.robot.plant_zeta == pytest.approx(prop["robot.plant_zeta"])
    assert sup.config.robot.plant_delay_s == pytest.approx(prop["robot.plant_delay_s"])
