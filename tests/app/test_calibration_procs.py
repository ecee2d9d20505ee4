"""/api/procedures and /api/identify on a minimal app (the router alone, a fake loop)."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from app.calib_store import CalibrationStore, RobotModelStore
from app.routes import calibration_procs
from core.config import load_config

TOKEN = "procs-test-token"
H = {"X-Operator-Token": TOKEN}


class FakeSupervisor:
    def __init__(self, cfg, refuse=False):
        self.config = cfg
        self.applied = []
        self.restarted = []
        self.refuse = refuse
        self.fail_restart = False
        self.config_lock = threading.RLock()

    def restart_with_config(self, cfg, reason=""):
        from app.supervisor import RestartFailed

        if self.fail_restart:
            raise RestartFailed(f"the loop did not start with the new {reason}: boom; the "
                                "previous configuration is running again")
        self.restarted.append((cfg, reason))
        self.config = cfg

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
    app.state.robot_store = RobotModelStore(tmp_path, cfg.robot)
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
    r = client.post("/api/identify/apply", json={"keys": ["predictor.camera_robot_delay_s"]},
                    headers=H)
    assert r.status_code == 409 and sup.config is before  # previous state kept
    sup.refuse = False
    r = client.post("/api/identify/apply", json={"keys": ["predictor.camera_robot_delay_s"]},
                    headers=H)
    assert r.status_code == 200, r.text
    assert sup.config.predictor.camera_robot_delay_s == pytest.approx(
        prop["predictor.camera_robot_delay_s"])
    assert sup.config.robot.plant_wn_hz == before.robot.plant_wn_hz  # not asked for
    assert r.json()["restarted"] is False and not sup.restarted  # hot: no restart
    # the robot model: a failed restart stores nothing and says why
    store = client.app_state.robot_store
    sup.fail_restart = True
    r = client.post("/api/identify/apply", json={"keys": ["robot.plant_wn_hz"]}, headers=H)
    assert r.status_code == 409 and "boom" in r.json()["detail"]
    assert store.versions() == [0] and store.active_version == 0
    assert sup.config.robot.plant_wn_hz == before.robot.plant_wn_hz
    sup.fail_restart = False
    r = client.post("/api/identify/apply", headers=H)  # no body: every config proposal
    assert r.status_code == 200, r.text
    out = r.json()
    assert set(out["applied"]) == set(prop) - {"predictor.camera_robot_delay_intervals"}
    assert out["restarted"] is True and len(sup.restarted) == 1
    assert "robot model v1" in sup.restarted[0][1]
    assert sup.config.robot.plant_zeta == pytest.approx(prop["robot.plant_zeta"])
    assert sup.config.robot.plant_delay_s == pytest.approx(prop["robot.plant_delay_s"])
    # stored as the new active robot model version; roll back restarts with the old one
    assert out["robot_model"]["active"]["version"] == 1 and store.active_version == 1
    assert store.active().robot.plant_wn_hz == pytest.approx(prop["robot.plant_wn_hz"])
    lst = client.get("/api/robot-model").json()
    assert [v["version"] for v in lst["versions"]] == [0, 1] and lst["active"]["version"] == 1
    assert client.post("/api/robot-model/rollback").status_code == 401
    r = client.post("/api/robot-model/rollback", headers=H)
    assert r.status_code == 200 and r.json()["active"]["version"] == 0
    assert sup.config.robot == before.robot and len(sup.restarted) == 2
    r = client.post("/api/robot-model/activate/1", headers=H)
    assert r.status_code == 200 and store.active_version == 1
    assert client.post("/api/robot-model/activate/7", headers=H).status_code == 404


def test_robot_model_switch_restarts_the_real_loop_and_a_failed_start_is_undone(
        tmp_path, monkeypatch):
    """A real Supervisor with a spawned loop (runtime test double): activating a stored
    robot model restarts the loop process with it, the latched e-stop kept; a model the new
    loop fails to start with brings the previous configuration back, with the loop's own
    reason, and the store's active version unchanged."""
    from app_helpers import FAKE_RUNTIME, wait_for

    from app.calib_store import RobotModelVersion
    from app.supervisor import Supervisor

    cfg = load_config()
    store = RobotModelStore(tmp_path, cfg.robot)
    store.save(RobotModelVersion(robot=cfg.robot.model_copy(update={"plant_wn_hz": 1.6})))
    store.save(RobotModelVersion(robot=cfg.robot.model_copy(update={"plant_wn_hz": 1.7})))
    store.activate(0)
    sup = Supervisor(cfg, runtime_path=FAKE_RUNTIME)
    app = FastAPI()
    app.include_router(calibration_procs.router)
    app.state.settings = SimpleNamespace(operator_token=TOKEN)
    app.state.robot_store = store
    app.state.supervisor = sup
    sup.start()
    try:
        wait_for(lambda: sup.latest_status is not None)
        assert sup.estop() is True
        pid0 = sup.status()["process"]["pid"]
        with TestClient(app) as c:
            r = c.post("/api/robot-model/activate/1", headers=H)
            assert r.status_code == 200, r.text
            st = sup.status()
            assert st["process"]["pid"] != pid0 and st["process"]["state"] == "running"
            assert st["process"]["config_restart"]["state"] == "done"
            assert sup.config.robot.plant_wn_hz == 1.6 and store.active_version == 1
            # the e-stop stays latched across the restart
            wait_for(lambda: sup.latest_status is not None
                     and sup.latest_status.robot_status == "estop", 5)
            pid1 = st["process"]["pid"]
            monkeypatch.setenv("FAKE_RUNTIME_CRASH_IF_WN_HZ", "1.7")
            r = c.post("/api/robot-model/activate/2", headers=H)
            assert r.status_code == 409, r.text
            msg = r.json()["detail"]
            assert "refused by the test double" in msg and "running again" in msg
            st = sup.status()
            assert st["process"]["config_restart"]["state"] == "failed" and st["process"]["alive"]
            assert st["process"]["pid"] not in (pid0, pid1)
            assert sup.config.robot.plant_wn_hz == 1.6 and store.active_version == 1
            wait_for(lambda: sup.latest_status is not None
                     and sup.latest_status.robot_status == "estop", 5)
    finally:
        sup.close()


def test_a_robot_model_switch_during_a_crash_backoff_leaves_one_loop():
    """The watcher's crash restart (after its back-off) does not spawn a second loop beside
    the one a planned restart started meanwhile."""
    import multiprocessing as mp
    import os
    import signal

    from app_helpers import FAKE_RUNTIME, wait_for

    from app.supervisor import Supervisor

    cfg = load_config()
    sup = Supervisor(cfg, runtime_path=FAKE_RUNTIME)
    sup.start()
    try:
        wait_for(lambda: sup.state == "running")
        os.kill(sup.status()["process"]["pid"], signal.SIGKILL)
        wait_for(lambda: sup.state == "restarting", 5)
        new = cfg.model_copy(update={"robot": cfg.robot.model_copy(
            update={"plant_wn_hz": 1.55})})
        sup.restart_with_config(new, reason="robot model v1")
        pid = sup.status()["process"]["pid"]
        time.sleep(2.0)  # past the 0.5 s back-off
        loops = [p for p in mp.active_children() if p.name == "pongbot-loop"]
        assert [p.pid for p in loops] == [pid]
        assert sup.status()["process"]["pid"] == pid and sup.state == "running"
        assert sup.config.robot.plant_wn_hz == 1.55
    finally:
        sup.close()
