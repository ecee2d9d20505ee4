"""/api/procedures and /api/identify on a minimal app (the router alone, a fake loop)."""

from __future__ import annotations

import contextlib
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from app.calib_store import CalibrationStore, RobotModelStore
from app.routes import calibration, calibration_procs
from app.routes import mode as mode_routes
from core.config import load_config
from core.telemetry import Mode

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
        self.latest_status = None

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

    commands: tuple = ()

    def subscribe(self, fn):
        pass

    def unsubscribe(self, fn):
        pass

    def command(self, cmd, timeout_s=None):
        from app.supervisor import LoopUnavailable

        self.commands = (*self.commands, cmd)
        raise LoopUnavailable("loop process is stopped")


def _procs_app(sup, robot_store, calib_store=None) -> FastAPI:
    """The procedures router, with ``sup`` as the supervisor (and the calibration store's
    own routes when it is given: the two race)."""
    from app.preview import StillFrames
    from app.routes import preview

    app = FastAPI()
    app.include_router(calibration_procs.router)
    app.include_router(preview.router)  # GET /api/frame.png: the stills clicked on
    app.state.stills = StillFrames()
    app.state.settings = SimpleNamespace(operator_token=TOKEN)
    if calib_store is not None:
        app.include_router(calibration.router)
        app.state.calib_store = calib_store
    app.state.robot_store = robot_store
    app.state.supervisor = sup
    return app


@pytest.fixture
def client(tmp_path):
    cfg = load_config()
    cfg.sim.camera.render_background = False
    app = _procs_app(FakeSupervisor(cfg), RobotModelStore(tmp_path, cfg.robot_model),
                     CalibrationStore(tmp_path, cfg.calibration))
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
    _wait_identify_end(client, 120)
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
    # the simulated rig is let go once the run is over (~85 MB each run kept for good)
    assert client.app_state.identify_job.exp.rig is None
    # a later run that fails (stopped before it had enough data) keeps this report on
    first = rep["id"]
    assert client.post("/api/identify", json={"duration_s": 600, "axes": "x"},
                       headers=H).status_code == 202
    assert client.get("/api/identify/report").json()["id"] == first  # while it runs
    time.sleep(0.5)
    assert client.post("/api/identify/stop", headers=H).json()["state"] == "failed"
    assert client.get("/api/identify").json()["state"] == "failed"
    assert client.get("/api/identify/report").json()["id"] == first
    assert client.get("/api/identify/bode/x/H_robot").status_code == 200
    assert client.post("/api/procedures/delay", json={}, headers=H).json()["value"] == d[
        "value"]
    r = client.post("/api/identify/apply", json={"report": first + 1}, headers=H)
    assert r.status_code == 409 and f"not the last one ({first})" in r.json()["detail"]


class _SpyLock:
    """A lock (re-entrant like ``config_lock``, or not) that sets ``step`` when a thread
    finds it held by another and has to wait: a test forcing an interleaving waits for
    "the competitor finished, or is blocked on this lock", whichever the code does."""

    def __init__(self, step: threading.Event, reentrant: bool = True):
        self._lock = threading.RLock() if reentrant else threading.Lock()
        self.step = step

    def __enter__(self):
        if not self._lock.acquire(blocking=False):
            self.step.set()
            self._lock.acquire()
        return self

    def __exit__(self, *exc):
        self._lock.release()


def _competing(client, path: str, step: threading.Event, out: dict) -> threading.Thread:
    """POST ``path`` in a thread (its response in ``out["r"]``; ``step`` set when done)."""

    def go():
        try:
            out["r"] = client.post(path, json={"duration_s": 25, "axes": "x"}
                                   if path == "/api/identify" else None, headers=H)
        finally:
            step.set()

    t = threading.Thread(target=go)
    t.start()
    return t


def _history_app(tmp_path, section: str):
    """The calibration and procedures routers over a fake loop, ``section``'s store with
    the history [0, 1, 2, 3] (3 active, the loop running 3)."""
    from app.routes import calibration

    cfg = load_config()
    calib = CalibrationStore(tmp_path, cfg.calibration)
    robot = RobotModelStore(tmp_path, cfg.robot_model)
    store, field, values = ((calib, "image_distance_px", (900.0, 910.0, 920.0))
                            if section == "calibration"
                            else (robot, "plant_wn_hz", (9.0, 9.5, 9.8)))
    for v in values:
        store.save(store.validate({**store.base.model_dump(), field: v}))
    sup = FakeSupervisor(cfg.model_copy(update={section: store.active()}))
    app = _procs_app(sup, robot, calib)
    app.include_router(calibration.router)
    return app, sup, store


_ROLLBACKS = [("calibration", "/api/calibration/rollback"),
              ("robot_model", "/api/robot-model/rollback")]


@pytest.mark.parametrize("section, path", _ROLLBACKS)
def test_two_rollbacks_at_once_leave_the_store_and_the_loop_on_one_version(
        tmp_path, monkeypatch, section, path):
    """Two tabs roll back at once on the history [0, 1, 2, 3]: the target is worked out
    under the config lock, so they go one after the other (3 -> 2 -> 1) and the store and
    the loop end on the same version. (The target used to be read before the lock, both
    read 2, and the second commit worked the history out again: store 1, loop 2.) The
    competing roll-back is forced in between the first's reading of the target and its
    commit."""
    app, sup, store = _history_app(tmp_path, section)
    step, out = threading.Event(), {}
    sup.config_lock = _SpyLock(step)
    real_previous, threads = store.previous, []

    def previous():
        v = real_previous()
        if not threads:  # the first roll-back: the second one runs now
            threads.append(_competing(client, path, step, out))
            assert step.wait(30)  # it finished, or waits for the config lock we hold
        return v

    monkeypatch.setattr(store, "previous", previous)
    with TestClient(app) as client:
        first = client.post(path, headers=H)
        threads[0].join(30)
    second = out["r"]
    assert (first.status_code, second.status_code) == (200, 200), (first.text, second.text)
    assert {first.json()["active"]["version"], second.json()["active"]["version"]} == {1, 2}
    assert store.active_version == 1
    assert getattr(sup.config, section).version == 1  # the loop runs what the store says
    assert [getattr(c, section).version for c in sup.applied] == [2, 1]


@pytest.mark.parametrize("section, path", _ROLLBACKS)
def test_a_rollback_commits_exactly_the_version_the_loop_took(
        tmp_path, monkeypatch, section, path):
    """The history changes from outside while the loop takes the roll-back's target (e.g.
    ``pongbot calibrate --save`` activating a version): the store does not go to another
    version than the loop took (it used to work the history out again): 409, the loop is
    back on the previous one."""
    app, sup, store = _history_app(tmp_path, section)
    real_apply = sup.apply_config

    def apply_config(cfg):
        real_apply(cfg)
        if len(sup.applied) == 1:  # the roll-back's target, 2: then version 1 elsewhere
            store.activate(1)

    monkeypatch.setattr(sup, "apply_config", apply_config)
    with TestClient(app) as client:
        r = client.post(path, headers=H)
    assert r.status_code == 409 and "changed meanwhile" in r.json()["detail"], r.text
    assert [getattr(c, section).version for c in sup.applied] == [2, 3]  # put back
    assert getattr(sup.config, section).version == 3
    assert store.active_version == 1  # the outside activation stands, nothing else


def test_two_identifications_started_at_once_start_one(client, monkeypatch):
    """The running check and the new job are one step: a start while another is being
    built (~1 s) is the 409, not a second run no stop reaches. The competing start is
    forced into the first one's building of its job."""
    step, out, threads = threading.Event(), {}, []
    monkeypatch.setattr(calibration_procs, "_identify_lock",
                        _SpyLock(step, reentrant=False), raising=False)

    class Job:
        rig, report = "simulated", None

        def __init__(self, cfg, body):
            self.state = "running"
            if not threads:  # the first start: the second one runs now
                threads.append(_competing(client, "/api/identify", step, out))
                assert step.wait(30)  # it finished, or waits for the lock we hold

        def status(self):
            return {"state": self.state}

        def stop(self):
            self.state = "stopped"

    monkeypatch.setattr(calibration_procs, "_SimIdentJob", Job)
    first = client.post("/api/identify", json={"duration_s": 25, "axes": "x"}, headers=H)
    threads[0].join(30)
    assert sorted([first.status_code, out["r"].status_code]) == [202, 409]
    assert "already running" in out["r"].json()["detail"]
    job = client.app_state.identify_job
    assert client.post("/api/identify/stop", headers=H).json()["state"] == "stopped"
    assert job.state == "stopped"  # the one run there is was the one stopped


def test_an_unexpected_error_in_the_identification_fails_it_naming_the_error(
        client, monkeypatch, caplog):
    """Any exception in the run (not only ValueError / RuntimeError) ends it as "failed"
    with the error named and the traceback logged; it used to stay "running" for good,
    every new identification a 409 and the stop no help."""
    def broken(self):
        raise KeyError("no such axis")

    monkeypatch.setattr(calibration_procs._SimIdentJob, "_record", broken)
    r = client.post("/api/identify", json={"duration_s": 25, "axes": "x"}, headers=H)
    assert r.status_code == 202
    client.app_state.identify_job.thread.join(30)
    st = client.get("/api/identify").json()
    assert st["state"] == "failed" and "KeyError" in st["error"] and "no such axis" in st[
        "error"], st
    assert any(rec.exc_info and rec.exc_info[0] is KeyError for rec in caplog.records)
    monkeypatch.undo()
    r = client.post("/api/identify", json={"duration_s": 600, "axes": "x"}, headers=H)
    assert r.status_code == 202  # a new run starts
    assert client.post("/api/identify/stop", headers=H).json()["state"] == "failed"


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


def _wait_identify_end(client, timeout_s: float) -> None:
    """Until the identification job is no longer running (AssertionError after
    ``timeout_s``)."""
    from app_helpers import wait_for

    wait_for(lambda: client.get("/api/identify").json()["state"] != "running", timeout_s, 0.2)


def _run_identification(client, **body):
    r = client.post("/api/identify", json={"duration_s": 25, "axes": "x", **body}, headers=H)
    assert r.status_code == 202
    _wait_identify_end(client, 120)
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
    assert sup.config.robot_model == before.robot_model  # not asked for
    assert sup.config.robot == before.robot
    assert not sup.restarted  # hot: no restart
    # the robot model: refused by the loop -> nothing stored, the previous one stays
    store = client.app_state.robot_store
    sup.refuse = True
    cur = sup.config
    r = client.post("/api/identify/apply", json={"keys": ["robot_model.plant_wn_hz"]},
                    headers=H)
    assert r.status_code == 409 and "loop refuses" in r.json()["detail"]
    assert store.versions() == [0] and store.active_version == 0 and sup.config is cur
    sup.refuse = False
    # proposals read from an older run (a newer one replaced it) are refused
    rid = client.get("/api/identify/report").json()["id"]
    assert client.get("/api/identify").json()["id"] == rid
    r = client.post("/api/identify/apply", json={"report": rid + 1}, headers=H)
    assert r.status_code == 409 and "not the last one" in r.json()["detail"]
    assert store.versions() == [0] and sup.config is cur
    r = client.post("/api/identify/apply", headers=H)  # no body: every config proposal
    assert r.status_code == 200, r.text
    out = r.json()
    assert set(out["applied"]) == set(prop) - {"predictor.camera_robot_delay_intervals"}
    assert not sup.restarted  # the product's belief: taken hot, nothing restarted
    rm = sup.config.robot_model
    assert rm.plant_zeta == pytest.approx(prop["robot_model.plant_zeta"])
    assert rm.plant_delay_s == pytest.approx(prop["robot_model.plant_delay_s"])
    assert sup.config.robot == before.robot  # the physical robot untouched
    # stored as the new active robot model version, exactly what the loop runs
    assert out["robot_model"]["active"]["version"] == 1 and store.active_version == 1
    assert store.active() == rm
    assert store.active().plant_wn_hz == pytest.approx(prop["robot_model.plant_wn_hz"])
    lst = client.get("/api/robot-model").json()
    assert [v["version"] for v in lst["versions"]] == [0, 1] and lst["active"]["version"] == 1
    # Apply again: the active model already is this one, no second identical version
    r = client.post("/api/identify/apply", headers=H)
    assert r.status_code == 200 and r.json()["robot_model"]["active"]["version"] == 1
    assert store.versions() == [0, 1] and sup.config.robot_model == rm
    assert lst["active"]["plant_wn_hz"] == pytest.approx(prop["robot_model.plant_wn_hz"])
    assert client.post("/api/robot-model/rollback").status_code == 401
    r = client.post("/api/robot-model/rollback", headers=H)
    assert r.status_code == 200 and r.json()["active"]["version"] == 0
    assert sup.config.robot_model == before.robot_model and not sup.restarted
    r = client.post("/api/robot-model/activate/1", headers=H)
    assert r.status_code == 200 and store.active_version == 1
    assert sup.config.robot_model == rm
    assert client.post("/api/robot-model/activate/7", headers=H).status_code == 404
    # a store failure after the loop took it: the previous model is applied again
    import app.calib_store as cs

    def broken(*_a, **_k):
        raise OSError("disk full")

    orig = cs.atomic_write_text
    cs.atomic_write_text = broken
    try:
        r = client.post("/api/robot-model/activate/0", headers=H)
    finally:
        cs.atomic_write_text = orig
    assert r.status_code == 409 and "disk full" in r.json()["detail"]
    assert sup.config.robot_model == rm and store.active_version == 1


class SimRigSupervisor:
    """The loop process's side in-process: a real ``RigRuntime`` on the simulated rig
    (simulated time; its robot is ``SimRobotNode`` on a virtual CAN bus), taking configs
    the way the loop process does (``ApplyConfig``; a restart builds a new runtime)."""

    def __init__(self, cfg):
        self.config_lock = threading.RLock()
        self.runtime = None
        self._start(cfg)

    def _start(self, cfg):
        from core.runtime import RigRuntime

        if self.runtime is not None:
            self.runtime.stop()
        self.runtime = RigRuntime(cfg, realtime=False)
        self.runtime.start()
        self.config = cfg

    def restart_with_config(self, cfg, reason=""):
        self._start(cfg)

    def apply_config(self, cfg):
        from app.supervisor import CommandRefused
        from core.telemetry import ApplyConfig

        try:
            self.runtime.handle(ApplyConfig(config=cfg.model_dump(mode="json")))
        except ValueError as err:
            raise CommandRefused(str(err)) from None
        self.config = cfg

    def close(self):
        self.runtime.stop()


def _step_response(model, dx_m=0.1, t_end_s=0.6):
    """Paddle positions every 10 ms after a setpoint step of ``dx_m`` along X."""
    t0 = model.t_s
    model.command(model.paddle_xyz + np.array([dx_m, 0.0, 0.0]), t0)
    out = []
    for k in range(1, round(t_end_s / 0.01) + 1):
        model.advance(t0 + 0.01 * k)
        out.append(model.paddle_xyz.copy())
    return np.array(out)


def test_applying_a_robot_model_never_changes_the_simulated_robot(tmp_path):
    """The applied robot model is the product's belief: on the simulated rig the robot the
    loop runs (its ``SimRobotNode``'s dynamics) stays the rig file's after an identified
    model with another plant_wn_hz is applied, and after the roll-back; the product's
    active model (GET /api/robot-model, the report's model numbers and the Bode model
    curve) reads the applied values."""
    from core.ident.report import model_responses
    from core.sim.robot import RobotModel

    rig = load_config()
    cfg = load_config()
    cfg.sim.camera.render_background = False
    sup = SimRigSupervisor(cfg)
    app = _procs_app(sup, RobotModelStore(tmp_path, cfg.robot_model))
    # the reference: the rig file's robot, and one whose plant is the applied model's
    wn_applied = 2.0
    truth = _step_response(RobotModel(rig))
    other = _step_response(RobotModel(rig.model_copy(update={"robot": rig.robot.model_copy(
        update={"plant_wn_hz": wn_applied})})))
    assert np.abs(truth - other).max() > 1e-3  # the step tells the two plants apart
    try:
        with TestClient(app) as c:
            _run_identification(c)
            b0 = c.get("/api/identify/bode/x/H_robot").json()
            # the identification found the sim's plant; the operator applies a model that
            # differs from it (as a real robot's would from the rig file)
            job = app.state.identify_job
            key = next(k for k in job.report["proposals"] if k.endswith("plant_wn_hz"))
            assert job.report["proposals"][key] == pytest.approx(rig.robot.plant_wn_hz,
                                                                 rel=0.1)
            job.report["proposals"][key] = wn_applied
            r = c.post("/api/identify/apply", headers=H)
            assert r.status_code == 200, r.text
            # the simulated robot: the rig file's dynamics, whatever the loop was given
            node = sup.runtime.node
            assert sup.config.robot == rig.robot and node.model.cfg.robot == rig.robot
            np.testing.assert_array_equal(_step_response(node.model), truth)
            # the product's belief: the applied model
            act = c.get("/api/robot-model").json()["active"]
            assert act["version"] == 1 and act["plant_wn_hz"] == wn_applied
            rep = c.get("/api/identify/report").json()
            assert rep["model"]["x"]["H_robot"]["wn_hz"] == wn_applied
            assert rep["model"]["x"]["robot_model_version"] == 1
            b1 = c.get("/api/identify/bode/x/H_robot").json()
            want = model_responses(sup.config, np.asarray(b1["f_hz"]))["H_robot"]
            np.testing.assert_allclose(b1["model"]["magnitude_db"],
                                       20 * np.log10(np.abs(want)), atol=1e-9)
            assert b1["model"]["version"] == 1
            assert np.abs(np.subtract(b1["model"]["magnitude_db"],
                                      b0["model"]["magnitude_db"])).max() > 1.0
            assert b1["magnitude_db"] == b0["magnitude_db"]  # the measurement is the same
            # roll back: the rig file's model believed again; the robot unchanged again
            r = c.post("/api/robot-model/rollback", headers=H)
            assert r.status_code == 200 and r.json()["active"]["version"] == 0
            assert sup.runtime.node is node  # taken hot: the same simulated robot
            assert node.model.cfg.robot == rig.robot
            assert sup.config.robot_model == rig.robot_model
            ref = RobotModel(rig)  # the same history: one step, then another
            _step_response(ref)
            np.testing.assert_array_equal(_step_response(node.model), _step_response(ref))
            assert c.get("/api/identify/bode/x/H_robot").json()["model"]["version"] == 0
            assert c.get("/api/identify/report").json()["model"]["x"]["H_robot"][
                "wn_hz"] == rig.robot_model.plant_wn_hz
    finally:
        sup.close()


def test_a_robot_model_switch_is_taken_hot_by_the_real_loop_and_a_refusal_keeps_it(
        tmp_path, monkeypatch):
    """A real Supervisor with a spawned loop (runtime test double): activating a stored
    robot model is taken by the running loop (no restart: same process, the latched
    e-stop untouched); a model the loop refuses leaves the previous one active, with the
    loop's own reason, and the store's active version unchanged."""
    from app_helpers import FAKE_RUNTIME, wait_for

    from app.supervisor import Supervisor

    cfg = load_config()
    store = RobotModelStore(tmp_path, cfg.robot_model)
    store.save(cfg.robot_model.model_copy(update={"plant_wn_hz": 1.6}))
    store.save(cfg.robot_model.model_copy(update={"plant_wn_hz": 1.7}))
    store.activate(0)
    monkeypatch.setenv("FAKE_RUNTIME_REFUSE_MODEL_WN_HZ", "1.7")  # seen by the spawned loop
    sup = Supervisor(cfg, runtime_path=FAKE_RUNTIME)
    app = _procs_app(sup, store)
    sup.start()
    try:
        wait_for(lambda: sup.latest_status is not None)
        assert sup.estop() is True
        pid0 = sup.status()["process"]["pid"]
        with TestClient(app) as c:
            r = c.post("/api/robot-model/activate/1", headers=H)
            assert r.status_code == 200, r.text
            st = sup.status()
            assert st["process"]["pid"] == pid0 and st["process"]["state"] == "running"
            assert sup.config.robot_model.plant_wn_hz == 1.6 and store.active_version == 1
            assert sup.config.robot == cfg.robot
            wait_for(lambda: sup.latest_status is not None
                     and sup.latest_status.robot_status == "estop", 5)
            r = c.post("/api/robot-model/activate/2", headers=H)
            assert r.status_code == 409, r.text
            assert "refused by the test double" in r.json()["detail"]
            assert sup.status()["process"]["pid"] == pid0
            assert sup.config.robot_model.plant_wn_hz == 1.6 and store.active_version == 1
    finally:
        sup.close()


def test_a_config_restart_keeps_the_estop_and_a_failed_start_is_undone(monkeypatch):
    """``Supervisor.restart_with_config`` (for changes the running loop cannot take, e.g.
    the physical robot's): the new loop starts with the e-stop still latched; a config the
    new loop fails to start with brings the previous one back, with the loop's reason."""
    from app_helpers import FAKE_RUNTIME, wait_for

    from app.supervisor import RestartFailed, Supervisor

    cfg = load_config()
    sup = Supervisor(cfg, runtime_path=FAKE_RUNTIME)
    sup.start()
    try:
        wait_for(lambda: sup.latest_status is not None)
        assert sup.estop() is True
        pid0 = sup.status()["process"]["pid"]
        new = cfg.model_copy(update={"robot": cfg.robot.model_copy(
            update={"watchdog_s": 0.2})})
        sup.restart_with_config(new, reason="robot firmware")
        st = sup.status()
        assert st["process"]["pid"] != pid0 and st["process"]["config_restart"]["state"] == "done"
        assert sup.config.robot.watchdog_s == 0.2
        wait_for(lambda: sup.latest_status is not None
                 and sup.latest_status.robot_status == "estop", 5)
        pid1 = st["process"]["pid"]
        monkeypatch.setenv("FAKE_RUNTIME_CRASH_IF_WN_HZ", "1.7")
        bad = cfg.model_copy(update={"robot": cfg.robot.model_copy(update={"plant_wn_hz": 1.7})})
        with pytest.raises(RestartFailed, match="refused by the test double"):
            sup.restart_with_config(bad, reason="robot")
        st = sup.status()
        assert st["process"]["config_restart"]["state"] == "failed" and st["process"]["alive"]
        assert st["process"]["pid"] not in (pid0, pid1)
        assert sup.config.robot.watchdog_s == 0.2 and sup.config.robot.plant_wn_hz == 1.5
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


@pytest.mark.parametrize("path, body, needle", [
    ("/api/procedures/table-height", {"sav": True}, "body.sav"),
    ("/api/procedures/table-height", {"save": "yes"}, "body.save"),
    ("/api/procedures/table-height", {"seed": "1"}, "body.seed"),
    ("/api/identify", {"duration_s": 25, "sed": 5}, "body.sed"),
    ("/api/identify", {"duration_s": "30"}, "body.duration_s"),
    ("/api/identify/apply", {"key": ["predictor.camera_robot_delay_s"]}, "body.key"),
])
def test_misspelt_and_loosely_typed_bodies_are_refused(client, path, body, needle):
    """A misspelt key must not run with the defaults (``{"key": [...]}`` on apply would
    apply every proposal and store a robot model)."""
    sup = client.app_state.supervisor
    r = client.post(path, json=body, headers=H)
    # (this minimal app has FastAPI's own error list; the appliance's names "body.key")
    locs = [".".join(map(str, e["loc"])) for e in r.json()["detail"]]
    assert r.status_code == 422 and needle in locs, r.text
    assert client.get("/api/identify").json()["state"] == "idle"
    assert sup.applied == [] and client.app_state.robot_store.versions() == [0]
    assert client.app_state.calib_store.versions() == [0]


def test_a_save_that_cannot_be_done_says_why(client):
    _run_identification(client)
    d = client.post("/api/procedures/delay", json={"save": True}, headers=H).json()
    assert d["accepted"] and d["saved_version"] is None
    assert "Apply proposals" in d["not_saved"] and "/api/identify/apply" in d["not_saved"]


def test_robot_model_versions_out_of_range_or_unreadable(client):
    store = client.app_state.robot_store
    huge = "1" + "0" * 300
    r = client.post(f"/api/robot-model/activate/{huge}", headers=H)
    assert r.status_code == 404 and "does not exist" in r.json()["detail"]
    rec = store.save(store.validate({"plant_wn_hz": 1.6}))
    store.rollback()
    store._path(rec.version).write_text("{broken")
    r = client.post(f"/api/robot-model/activate/{rec.version}", headers=H)
    assert r.status_code == 409 and store._path(rec.version).name in r.json()["detail"]
    assert store.active_version == 0


@pytest.mark.parametrize("source, interface", [("opencv", "virtual"), ("sim", "socketcan")])
def test_on_real_hardware_the_simulator_is_never_calibrated(client, source, interface):
    """The procedures and the simulated identification render their data on the simulator:
    on a rig with a real camera or a real bus they would store the simulator's values as
    this rig's calibration. They are refused (409, saying what to do instead); nothing is
    stored. The identification runs live there instead."""
    sup = client.app_state.supervisor
    from core.config import OpenCVSource

    cfg = sup.config.model_copy(deep=True)
    if source == "opencv":
        cfg.camera.source = OpenCVSource(type="opencv", device=0)
    cfg.can.interface = interface
    sup.config = cfg
    listing = client.get("/api/procedures").json()
    assert listing["simulated_rig"] is False and "pongbot calibrate" in listing["unavailable"]
    any_rig = {p["name"] for p in listing["procedures"] if p["on_any_rig"]}
    live = ("image-distance", "delay", "delay-markers", "reference-survey", "distortion",
            "offset", "optical-axis", "table-height", "table-bounce")
    assert any_rig == {"colour", *live}
    for name in [p["name"] for p in listing["procedures"]]:
        if name in live:
            continue  # from this rig's own data (below and in their own tests)
        r = client.post(f"/api/procedures/{name}", json={"save": True}, headers=H)
        assert r.status_code == 409, (name, r.text)
        assert "simulated rig only" in r.json()["detail"] and source in r.json()["detail"]
    for name in ("image-distance", "distortion", "offset", "optical-axis", "table-height"):
        r = client.post(f"/api/procedures/{name}", json={"live": False}, headers=H)
        assert r.status_code == 409 and "simulated rig only" in r.json()["detail"]
    # the delay comes from the last identification (live on this rig): none yet
    r = client.post("/api/procedures/delay", json={"save": True}, headers=H)
    assert r.status_code == 200 and not r.json()["accepted"]
    assert "run the identification first" in r.json()["reason"]
    r = client.post("/api/identify", json={"duration_s": 30, "rig": "simulated"}, headers=H)
    assert r.status_code == 409 and "simulated rig only" in r.json()["detail"]
    assert client.get("/api/identify").json()["state"] == "idle"
    # by default it runs live, in the loop process on this rig (here: no loop, 503)
    r = client.post("/api/identify", json={"duration_s": 30}, headers=H)
    assert r.status_code == 503 and "loop process is stopped" in r.json()["detail"]
    assert type(sup.commands[-1]).__name__ == "StartIdentification"
    assert client.get("/api/identify").json()["state"] == "idle"
    assert client.app_state.calib_store.active_version == 0 and not sup.applied


def test_the_table_bounce_from_the_loops_session_becomes_the_ekfs_prior(client):
    """The loop's rebounds this session (its newest status) judged and, with save, stored
    and applied; too few are refused by count, and nothing is stored."""
    from core.predict.bounce_learning import ReboundSummary
    from core.telemetry import TableBounce

    sup, store = client.app_state.supervisor, client.app_state.calib_store

    def post(**body):
        r = client.post("/api/procedures/table-bounce", json=body, headers=H)
        assert r.status_code == 200, r.text
        return r.json()

    def status(obs):
        sup.latest_status = SimpleNamespace(table_bounce=TableBounce(
            restitution=0.9, friction=0.2, rebounds=obs.rebounds, observed=obs))

    out = post(save=True)
    assert not out["accepted"] and "no loop status yet" in out["reason"]
    status(ReboundSummary(3, 0.86, 0.01, 3, 0.25, 0.01))
    out = post(save=True)
    assert not out["accepted"] and "only 3 rebound(s)" in out["reason"]
    assert out["not_saved"] == "the result was refused" and store.active_version == 0
    status(ReboundSummary(12, 0.86, 0.006, 10, 0.25, 0.012))
    out = post(save=True)
    assert out["accepted"] and out["value"] == [0.86, 0.25] and out["saved_version"] == 1
    assert store.active().table_bounce == (0.86, 0.25)
    assert sup.applied[-1].calibration.table_bounce == (0.86, 0.25)
    r = client.post("/api/procedures/table-bounce", json={"live": True}, headers=H)
    assert r.status_code == 422 and "live do(es) not go with table-bounce" in r.text


def test_the_simulated_rig_lists_its_procedures_as_available(client):
    listing = client.get("/api/procedures").json()
    assert listing["simulated_rig"] is True and listing["unavailable"] is None


def _scene():
    """A rendered camera image with the ball at a known pixel (the stand-in for the loop's
    newest raw frame)."""
    from core.sim.camera import CameraRenderer

    cfg = load_config()
    img, truth = CameraRenderer(cfg, 0).render(np.array([0.0, 1.0, 0.3]),
                                               np.array([0.0, 0.0, 0.32]), 0.0)
    c, r = truth.centre_px
    ball = [[c + dc, r + dr] for dc, dr in ((0, 0), (-4, 0), (4, 0), (0, -4), (0, 4))]
    g = np.random.default_rng(0).uniform([0, 0], [639, 479], (80, 2))
    bg = [list(p) for p in g[np.hypot(g[:, 0] - c, g[:, 1] - r) > 40]]
    return img, ball, bg


@pytest.mark.parametrize("real_camera", [False, True])
def test_colour_from_clicks_on_the_live_image_is_stored_and_applied(client, real_camera):
    """The operator clicks ball and background on the live image: the table is trained on
    the camera's newest frame (any rig, a real camera too), stored beside the calibration
    versions, named by the new version and taken by the loop."""
    from core.config import OpenCVSource

    sup = client.app_state.supervisor
    if real_camera:
        cfg = sup.config.model_copy(deep=True)
        cfg.camera.source = OpenCVSource(type="opencv", device=0)
        sup.config = cfg
    img, ball, bg = _scene()
    sup.snapshot = lambda: img
    r = client.post("/api/procedures/colour", json={"ball": ball, "background": bg,
                                                    "save": True}, headers=H)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["accepted"] and out["saved_version"] == 1
    store = client.app_state.calib_store
    path = store.active().colour_table
    assert path == out["colour_table"] and Path(path).name.startswith("colour_v1_")
    assert sup.applied[-1].calibration.colour_table == path
    from core.vision.classify import load_classifier

    assert load_classifier(path).bits >= 4


def test_colour_clicks_train_on_the_still_they_were_made_on(client):
    """The page freezes a still (GET /api/frame.png, its X-Frame-Id) and the clicks are on
    it; by the time "train" is pressed the ball has flown on. With frame_id the table is
    trained on that still; without, on the newest image, where the ball clicks are wall."""
    from app.preview import StillFrames
    from core.sim.camera import CameraRenderer

    sup = client.app_state.supervisor
    img, ball, bg = _scene()
    bare, _ = CameraRenderer(load_config(), 0).render(None, np.array([0.0, 0.0, 0.32]), 0.0)
    sup.snapshot = lambda: img
    r = client.get("/api/frame.png")
    assert r.status_code == 200
    fid = r.headers["x-frame-id"]
    sup.snapshot = lambda: bare  # the camera's newest image: the ball is gone
    body = {"ball": ball, "background": bg}
    r = client.post("/api/procedures/colour", json={**body, "frame_id": fid}, headers=H)
    assert r.status_code == 200 and r.json()["accepted"], r.text
    r = client.post("/api/procedures/colour", json=body, headers=H)
    assert r.status_code == 200 and not r.json()["accepted"]
    # a still no longer kept, a malformed id, an id without clicks
    for _ in range(StillFrames.KEEP):
        client.get("/api/frame.png")
    r = client.post("/api/procedures/colour", json={**body, "frame_id": fid}, headers=H)
    assert r.status_code == 409 and f"frame_id {fid}" in r.json()["detail"]
    assert "take a new still" in r.json()["detail"]
    r = client.post("/api/procedures/colour", json={**body, "frame_id": "../x"}, headers=H)
    assert r.status_code == 422
    r = client.post("/api/procedures/colour", json={"frame_id": fid}, headers=H)
    assert r.status_code == 422 and "frame_id" in r.json()["detail"]


def test_colour_clicks_refused_or_not_applied_leave_nothing(client, tmp_path):
    sup = client.app_state.supervisor
    img, ball, bg = _scene()
    sup.snapshot = lambda: img
    store = client.app_state.calib_store
    for body, code in [({"ball": ball}, 422), ({"background": bg}, 422),
                       ({"ball": [[1e6, 0]], "background": bg}, 422)]:
        assert client.post("/api/procedures/colour", json=body, headers=H).status_code == code
    assert client.post("/api/procedures/table-height", json={"ball": ball, "background": bg},
                       headers=H).status_code == 422
    # ball clicks on the background: the colours overlap, refused, nothing stored
    r = client.post("/api/procedures/colour", json={"ball": bg[:5], "background": bg[5:],
                                                    "save": True}, headers=H)
    assert r.status_code == 200 and not r.json()["accepted"] and r.json()["not_saved"]
    # a loop that refuses the table: 409, nothing stored, no table file left behind
    sup.refuse = True
    r = client.post("/api/procedures/colour", json={"ball": ball, "background": bg,
                                                    "save": True}, headers=H)
    assert r.status_code == 409
    assert store.active_version == 0 and not list(Path(store.dir).glob("colour_*.npz"))
    sup.refuse = False
    sup.snapshot = lambda: None  # no camera frames
    r = client.post("/api/procedures/colour", json={"ball": ball, "background": bg},
                    headers=H)
    assert r.status_code == 503 and "camera" in r.json()["detail"]


def test_a_roll_back_while_a_colour_table_is_written_is_not_undone(client, monkeypatch):
    """The table file is slow to write (an SD card's fsync); a roll-back from another page
    lands meanwhile. The colour version is built on the calibration active after it, not
    on the one rolled back from."""
    import threading

    from core.vision import classify

    sup = client.app_state.supervisor
    store = client.app_state.calib_store
    img, ball, bg = _scene()
    sup.snapshot = lambda: img
    cal = client.get("/api/calibration").json()["active"]
    bad = {k: v for k, v in cal.items() if k not in ("version", "created")}
    bad["table_z_m"] = cal["table_z_m"] + 0.05
    assert client.post("/api/calibration", json=bad, headers=H).status_code == 201
    real_save = classify.ColourLUT.save

    in_save, rolled_back = threading.Event(), threading.Event()

    def slow_save(self, path):  # the roll-back lands while the table is being written
        in_save.set()
        assert rolled_back.wait(20), "the roll-back never came"
        return real_save(self, path)

    monkeypatch.setattr(classify.ColourLUT, "save", slow_save)
    got = {}
    saving = threading.Thread(target=lambda: got.setdefault("r", client.post(
        "/api/procedures/colour", json={"ball": ball, "background": bg, "save": True},
        headers=H)), daemon=True)
    saving.start()
    assert in_save.wait(20), "the colour procedure never reached its save"
    r = client.post("/api/calibration/rollback", headers=H)
    rolled_back.set()
    assert r.status_code == 200 and r.json()["active"]["version"] == 0
    saving.join(20)
    assert got["r"].status_code == 200 and got["r"].json()["saved_version"] == 2
    active = store.active()
    assert active.version == 2 and active.table_z_m == cal["table_z_m"]
    assert sup.applied[-1].calibration.table_z_m == cal["table_z_m"]
    assert Path(active.colour_table).name.startswith("colour_v2_")
    assert not list(Path(store.dir).glob("colour_new_*.npz"))


def test_image_distance_from_a_bar_in_the_cameras_image(client):
    """On real hardware image-distance measures the bar in the camera's newest image (here
    an image of a 0.6 m bar at 0.9 m as the rig's camera would take it): the rig's image
    distance comes out; without the bar's length and distance it says what it needs."""
    from core.config import OpenCVSource
    from core.sim.scene_objects import render_bar

    sup = client.app_state.supervisor
    cfg = sup.config.model_copy(deep=True)
    cfg.camera.source = OpenCVSource(type="opencv", device=0)
    sup.config = cfg
    sup.snapshot = lambda: render_bar(cfg, 0.6, 0.9, width_m=0.02, noise_sigma=2.0,
                                      seed=3).image
    r = client.post("/api/procedures/image-distance", json={"save": True}, headers=H)
    assert r.status_code == 422 and "length_m" in r.json()["detail"]
    r = client.post("/api/procedures/image-distance", headers=H,
                    json={"length_m": 0.6, "distance_m": 0.9, "save": True})
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["accepted"] and out["value"] == pytest.approx(cfg.calibration.image_distance_px,
                                                             rel=0.02)
    assert out["saved_version"] == 1
    # the bar said to be twice as far: twice the image distance, from the same image
    r = client.post("/api/procedures/image-distance", headers=H,
                    json={"length_m": 0.6, "distance_m": 1.8})
    assert r.json()["value"] == pytest.approx(2 * out["value"], rel=0.01)
    assert client.post("/api/procedures/table-height", json={"length_m": 0.6},
                       headers=H).status_code == 422
    sup.snapshot = lambda: None
    r = client.post("/api/procedures/image-distance", headers=H,
                    json={"length_m": 0.6, "distance_m": 0.9})
    assert r.status_code == 503 and "camera" in r.json()["detail"]


def test_distortion_from_board_views_captured_from_the_camera(client):
    """On real hardware distortion is computed from checkerboard views the operator
    captures one by one from the camera's image (here views as the rig's camera would take
    them); a view without the whole board is not kept, and fewer than 3 say so."""
    from app.cmd_calibrate import rendered_board_views
    from core.config import OpenCVSource

    sup = client.app_state.supervisor
    cfg = sup.config.model_copy(deep=True)
    cfg.camera.source = OpenCVSource(type="opencv", device=0)
    sup.config = cfg
    views = rendered_board_views(cfg, (9, 6), 0.025, seed=2)
    body = {"pattern": "9x6", "square_m": 0.025, "save": True}
    r = client.post("/api/procedures/distortion", json=body, headers=H)
    assert r.status_code == 422 and "0 view(s)" in r.json()["detail"]
    sup.snapshot = lambda: np.zeros_like(views[0])  # nothing in view
    r = client.post("/api/procedures/distortion/views", json={"pattern": "9x6"}, headers=H)
    assert r.status_code == 200 and r.json() == {
        "views": 0, "added": False, "reason": r.json()["reason"]}
    assert "whole board" in r.json()["reason"]
    for i, img in enumerate(views):
        sup.snapshot = lambda img=img: img
        r = client.post("/api/procedures/distortion/views", json={"pattern": "9x6"},
                        headers=H)
        assert r.json()["added"] and r.json()["views"] == i + 1
    assert client.post("/api/procedures/distortion/views", json={}).status_code == 401
    r = client.post("/api/procedures/distortion", json=body, headers=H)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["accepted"] and out["parameter"] == "kappa"
    assert out["value"] == pytest.approx(cfg.calibration.kappa, abs=0.15 * abs(
        cfg.calibration.kappa) + 1e-9)
    assert out["saved_version"] == 1
    assert client.delete("/api/procedures/distortion/views", headers=H).json()["views"] == 0
    r = client.post("/api/procedures/distortion", json={"pattern": "9x6"}, headers=H)
    assert r.status_code == 422 and "square_m" in r.json()["detail"]


class LiveRigSupervisor:
    """The loop process's side in-process for the live identification: a real ``RigRuntime``
    on the simulated rig in simulated time (camera images rendered, the robot a
    ``SimRobotNode`` on a virtual CAN bus) whose world holds a ball hanging still 1 m in
    front of the lens; commands go to ``runtime.handle``, records to the subscribers (as
    the supervisor's reader thread hands them: kind and JSON data)."""

    def __init__(self, cfg, still_ball: bool = True):
        from core.runtime import RigRuntime
        from core.sim.world import World

        self.config = cfg
        self.config_lock = threading.RLock()
        self.state = "running"
        world = None  # the launcher's shots
        if still_ball:
            lens = (np.asarray(cfg.workspace.park_xyz_m)
                    + np.asarray(cfg.calibration.lens_offset_m))
            world = World(cfg, gap_s=0.0)
            world.hang_ball(lens + np.array([0.0, 1.0, 0.0]), 0.0, 120.0)
        self.runtime = RigRuntime(cfg, realtime=False, seed=1, world=world)
        self.runtime.start()
        self.runtime.advance(1.0)
        self._subs = []
        self.handled = []  # the commands the runtime took, by type name

    def subscribe(self, fn):
        self._subs.append(fn)

    def unsubscribe(self, fn):
        if fn in self._subs:
            self._subs.remove(fn)

    def command(self, cmd, timeout_s=None):
        from app.supervisor import CommandRefused

        try:
            self.runtime.handle(cmd)
        except ValueError as err:
            raise CommandRefused(str(err)) from None
        self.handled.append(type(cmd).__name__)

    def apply_config(self, cfg):
        from core.telemetry import ApplyConfig

        self.command(ApplyConfig(config=cfg.model_dump(mode="json")))
        self.config = cfg

    def run_until(self, t_s):
        def post(rec):
            for fn in list(self._subs):
                fn(rec.kind, None, rec.model_dump(mode="json"))
        self.runtime.advance(t_s, on_record=post)


def test_the_identification_runs_live_on_the_rigs_own_camera_and_robot(tmp_path):
    """``"rig": "live"`` (the default on real hardware): the loop's runtime runs the
    experiment on its camera images and its robot over CAN, sends the recording back, and
    the web side analyses it: the robot's plant and the camera-robot delay come out as the
    simulated experiment finds them. A second start while it runs is refused; the report
    is served."""
    cfg = load_config()
    sup = LiveRigSupervisor(cfg)
    app = _procs_app(sup, RobotModelStore(tmp_path, cfg.robot_model))
    try:
        with TestClient(app) as c:
            r = c.post("/api/identify", json={"duration_s": 25, "axes": "x", "rig": "live"},
                       headers=H)
            assert r.status_code == 202, r.text
            assert r.json()["rig"] == "live" and r.json()["state"] == "running"
            r2 = c.post("/api/identify", json={"duration_s": 25, "rig": "live"}, headers=H)
            assert r2.status_code == 409
            sup.run_until(10.0)
            st = c.get("/api/identify").json()
            assert st["state"] == "running" and 0.2 < st["progress"] < 0.5
            assert sup.runtime.status().mode.value == "identification"
            sup.run_until(1.0 + 2.0 + 25.0 + 0.5)
            _wait_identify_end(c, 60)
            st = c.get("/api/identify").json()
            assert st["state"] == "done", st
            rep = c.get("/api/identify/report").json()
            x = rep["axes"]["x"]
            # as the simulated experiment finds (tests/core/ident/test_experiment.py): the
            # plant, SPEC's 35 ms, and 7 camera periods + the motor lag - the report age
            assert x["H_robot"]["wn_hz"] == pytest.approx(cfg.robot.plant_wn_hz, abs=0.1)
            assert x["H_robot"]["delay_s"] == pytest.approx(0.035, abs=0.01)
            delay = rep["proposals"]["predictor.camera_robot_delay_s"]
            assert delay == pytest.approx(7 * cfg.camera.frame_period_s, abs=0.01)
            assert sup.runtime.status().mode.value == "idle"  # back to the loop, parked
    finally:
        sup.runtime.stop()


def test_the_live_identification_through_the_loop_process(tmp_path):
    """The whole way on a spawned loop process in real time: the command over the pipe,
    the experiment on the runtime's rendered images and its robot over CAN, progress and
    the recording back through the outbox and the supervisor, the analysis here."""
    from app_helpers import STILL_BALL_RUNTIME, wait_for

    from app.supervisor import Supervisor

    cfg = load_config()
    sup = Supervisor(cfg, runtime_path=STILL_BALL_RUNTIME)
    app = _procs_app(sup, RobotModelStore(tmp_path, cfg.robot_model))
    app.include_router(mode_routes.router)
    sup.start()
    try:
        wait_for(lambda: _rig_ready(sup), 60)
        with TestClient(app) as c:
            # a mode switch to identification parked the robot silently: the loop refuses
            # it, naming what starts the experiment
            r = c.put("/api/mode", json={"mode": "identification"}, headers=H)
            assert r.status_code == 409 and "POST /api/identify" in r.json()["detail"]
            r = c.post("/api/identify", json={"duration_s": 25, "axes": "x"}, headers=H)
            assert r.status_code == 202, r.text  # the simulated rig: "rig" says which
            assert r.json()["rig"] == "simulated"
            c.post("/api/identify/stop", headers=H)
            r = c.post("/api/identify", json={"duration_s": 25, "axes": "x", "rig": "live"},
                       headers=H)
            assert r.status_code == 202, r.text
            # (it once stayed at or below 0.1 for 30 s in a full CI run, cause unknown: the
            # failure now shows the experiment's state and the appliance's fault line)
            wait_for(lambda: c.get("/api/identify").json()["progress"] > 0.1, 30,
                     why=lambda: (c.get("/api/identify").json(), sup.status()["fault"],
                                  (sup.latest_status.faults if sup.latest_status else None)))
            assert sup.mode == Mode.IDENTIFICATION
            wait_for(lambda: c.get("/api/identify").json()["state"] != "running", 120, 0.5)
            st = c.get("/api/identify").json()
            assert st["state"] == "done", st
            assert st["samples"] == 1250
            rep = c.get("/api/identify/report").json()
            assert rep["axes"]["x"]["H_robot"]["wn_hz"] == pytest.approx(1.5, abs=0.3)
            # 25 s in real time is 3 Welch averages: a delay fit the delay procedure would
            # refuse is withheld with its reason, never proposed (it once read -76 ms)
            delay = rep["proposals"].get("predictor.camera_robot_delay_s")
            if delay is None:
                assert "refuses it" in rep["withheld"]["predictor.camera_robot_delay_s"]
            else:
                assert 0.10 < delay < 0.20 and rep["withheld"] == {}
            # the sends stamped with their robot-cycle times: the link's limiter sees the
            # ramp's own steps, not the real-time tick's jitter, and changes none
            assert rep["experiment"]["link_changed"] == 0
        wait_for(lambda: sup.mode == Mode.IDLE, 10)
    finally:
        sup.close()


def _rig_ready(sup) -> bool:
    """The loop process reports, and its camera's first image has come (it can come after
    the first status; the live experiments refuse to start without it, rightly)."""
    return sup.latest_status is not None and sup.latest_telemetry is not None


@contextlib.contextmanager
def _still_ball_rig(cfg, tmp_path):
    """A spawned loop process in real time with the still ball 1 m in front of the lens at
    park (StillBallRuntime), the procedures router on it: (client, calibration store); at
    the end the robot is back idle."""
    from app_helpers import STILL_BALL_RUNTIME, wait_for

    from app.supervisor import Supervisor

    sup = Supervisor(cfg, runtime_path=STILL_BALL_RUNTIME)
    store = CalibrationStore(tmp_path, cfg.calibration)
    app = _procs_app(sup, RobotModelStore(tmp_path, cfg.robot_model), store)
    sup.start()
    try:
        wait_for(lambda: _rig_ready(sup), 60)
        with TestClient(app) as c:
            yield c, store
        wait_for(lambda: sup.mode == Mode.IDLE, 10)
    finally:
        sup.close()


@contextlib.contextmanager
def _simulated_time_rig(cfg, tmp_path):
    """The procedures router on a ``LiveRigSupervisor`` (the launcher's shots, simulated
    time driven by the test): (client, supervisor, calibration store)."""
    sup = LiveRigSupervisor(cfg, still_ball=False)
    store = CalibrationStore(tmp_path, cfg.calibration)
    app = _procs_app(sup, RobotModelStore(tmp_path, cfg.robot_model), store)
    try:
        with TestClient(app) as c:
            yield c, sup, store
    finally:
        sup.runtime.stop()


def test_the_offset_on_a_running_rig_moves_the_robot_and_finds_the_camera(tmp_path):
    """``offset`` live (the default on real hardware): the loop process visits the poses
    with the robot over CAN in real time, measures the ball hanging still where the
    operator says it is (StillBallRuntime: 1 m in front of the lens at park), and the
    camera's offset from the paddle comes out as the rig's (camera.lens_offset_m)."""
    cfg = load_config()
    ball = (np.asarray(cfg.workspace.park_xyz_m) + np.asarray(cfg.calibration.lens_offset_m)
            + [0.0, 1.0, 0.0])
    with _still_ball_rig(cfg, tmp_path) as (c, store):
        r = c.post("/api/procedures/offset", json={"live": True}, headers=H)
        assert r.status_code == 422 and "ball_xyz_m" in r.json()["detail"]
        r = c.post("/api/procedures/offset", headers=H, json={
            "live": True, "ball_xyz_m": [float(v) for v in ball], "save": True})
        assert r.status_code == 200, r.text
        out = r.json()
        assert out["accepted"], out
        assert np.abs(np.asarray(out["value"]) - np.asarray(cfg.camera.lens_offset_m)
                      ).max() < 0.01
        assert out["saved_version"] == 1
        assert store.active().lens_offset_m == pytest.approx(out["value"])


def test_the_optical_axis_on_a_running_rig_moves_the_robot_forward(tmp_path):
    """``optical-axis`` live: the loop process moves the robot forward from four poses in
    real time with the still ball in view (StillBallRuntime), and the optical-axis pixel of
    the physical camera comes out (its CCD turned otherwise than the calibration says)."""
    from core.sim.camera import image_centre, optical_axis_pixel

    cfg = load_config()
    cfg.camera.ccd_rot_z_deg = 1.0
    truth = np.array(optical_axis_pixel(cfg.camera)) - np.array(image_centre(cfg.camera))
    with _still_ball_rig(cfg, tmp_path) as (c, store):
        r = c.post("/api/procedures/optical-axis", headers=H,
                   json={"live": True, "poses": [[0.0, 0.0, 0.2]] * 3})
        assert r.status_code == 422 and "at least 4" in r.json()["detail"]
        r = c.post("/api/procedures/optical-axis", json={"live": True, "save": True},
                   headers=H)
        assert r.status_code == 200, r.text
        out = r.json()
        assert out["accepted"], out
        assert np.linalg.norm(np.asarray(out["value"]) - truth) < 1.5
        assert out["details"]["forward_m"] == pytest.approx(0.2, abs=0.01)
        assert out["saved_version"] == 1
        assert store.active().optical_axis_px == pytest.approx(out["value"])


def test_the_table_height_on_a_running_rig_parks_low_and_watches_the_bounces(tmp_path):
    """``table-height`` live: the loop parks the robot low and watches the launcher's shots
    (simulated time here, the request waiting in its own thread) until the operator stops
    it; the bounces in the measured tracks give the physical table, not the
    calibration's."""
    from app_helpers import wait_for

    cfg = load_config()
    cfg.table.z_surface_m = -0.12
    with _simulated_time_rig(cfg, tmp_path) as (c, sup, store):
        r = c.post("/api/procedures/offset", json={"duration_s": 60}, headers=H)
        assert r.status_code == 422 and "duration_s" in r.json()["detail"]
        r = c.post("/api/procedures/stop", headers=H)
        assert r.status_code == 409 and "no procedure is running" in r.json()["detail"]
        box = {}
        req = threading.Thread(target=lambda: box.update(r=c.post(
            "/api/procedures/table-height", headers=H,
            json={"live": True, "duration_s": 100, "save": True})))
        req.start()
        # simulated time moves only once the watch has started (one thread at a time
        # on the runtime)
        wait_for(lambda: "StartTableWatch" in sup.handled, 30)
        sup.run_until(1.0 + 30.0)
        run = c.get("/api/procedures").json()["running"]
        assert run["experiment"] == "table_watch"
        assert run["progress"] == pytest.approx(0.3, abs=0.02) and run["samples"] > 5
        sup.run_until(1.0 + 60.0)
        # the operator has seen enough: stopped, the minute's tracks give the table
        assert c.post("/api/procedures/stop", headers=H).json() == {"stopped": True}
        sup.run_until(1.0 + 60.0 + 0.5)
        req.join(60)
        assert c.get("/api/procedures").json()["running"] is None
        r = box["r"]
        assert r.status_code == 200, r.text
        out = r.json()
        assert out["accepted"], out
        assert out["value"] == pytest.approx(-0.12, abs=0.01)
        assert out["details"]["n_bounces"] >= 4 and out["details"]["n_tracks"] > 15
        assert out["saved_version"] == 1
        assert store.active().table_z_m == pytest.approx(out["value"])


def _sweep_request(c, sup, name: str, duration_s: float, halfway=None):
    """POST a marker-sweep procedure (with save) in its own thread, drive simulated time
    through the sweep (``halfway()`` at its middle), return the response."""
    from app_helpers import wait_for

    box = {}
    req = threading.Thread(target=lambda: box.update(r=c.post(
        f"/api/procedures/{name}", headers=H, json={"duration_s": duration_s, "save": True})))
    req.start()
    wait_for(lambda: "StartMarkerSweep" in sup.handled, 30)
    if halfway is not None:
        sup.run_until(1.0 + duration_s / 2)
        halfway()
    sup.run_until(1.0 + duration_s + 1.0)
    req.join(60)
    return box["r"]


def test_the_delay_from_the_markers_sweeps_the_robot_and_reports_it(tmp_path, marker_rig):
    """``delay-markers`` on a running rig with the reference markers (simulated time, the
    request waiting in its own thread): the loop sweeps the robot, the markers place the
    lens, the delay is the camera path's whatever the product believed; saved, it goes to
    the running loop (a predictor setting, not the calibration)."""

    cfg = marker_rig
    cfg.predictor.camera_robot_delay_s = 0.2
    with _simulated_time_rig(cfg, tmp_path) as (c, sup, store):
        r = c.post("/api/procedures/delay-markers", json={"duration_s": 200}, headers=H)
        assert r.status_code == 422 and "5-120 s" in r.json()["detail"]
        r = c.post("/api/procedures/delay-markers", json={"live": True}, headers=H)
        assert r.status_code == 422 and "live" in r.json()["detail"]
        runs = []

        def halfway():
            runs.append(c.get("/api/procedures").json()["running"])

        r = _sweep_request(c, sup, "delay-markers", 10.0, halfway)
        assert runs[0]["experiment"] == "marker_sweep" and runs[0]["samples"] > 200
        assert r.status_code == 200, r.text
        out = r.json()
        assert out["accepted"], out
        truth = cfg.camera.latency_s + cfg.robot.motor_lag_s  # the simulator's
        assert out["value"] == pytest.approx(truth, abs=0.003)
        # save: a predictor setting, applied hot (the calibration store is not touched)
        assert out["saved_version"] is None and "applied to the running loop" in \
            out["not_saved"]
        assert "ApplyConfig" in sup.handled
        assert sup.config.predictor.camera_robot_delay_s == pytest.approx(out["value"])
        assert sup.runtime.cfg.predictor.camera_robot_delay_s == pytest.approx(out["value"])
        assert store.active().version == 0


def test_the_reference_survey_finds_the_markers_and_the_loop_takes_them(tmp_path,
                                                                         marker_rig):
    """``reference-survey`` on a running rig whose markers are configured 15-25 cm off (no
    lens fix is trusted then): the sweep's sightings give the places and the delay, and
    with save the running loop takes both, after which its images are placed by them."""

    cfg = marker_rig
    cfg.reference.markers_xyz_m = ((-0.4, 4.3, 0.5), (0.3, 3.9, 0.9))
    with _simulated_time_rig(cfg, tmp_path) as (c, sup, store):
        r = _sweep_request(c, sup, "reference-survey", 12.0)
        out = r.json()
        assert r.status_code == 200 and out["accepted"], out
        # where the hall has them, in the product's frame (its lens-offset calibration)
        truth = np.asarray(cfg.sim.reference.markers_xyz_m) + np.subtract(
            cfg.calibration.lens_offset_m, cfg.camera.lens_offset_m)
        np.testing.assert_allclose(out["value"], truth, atol=0.003)
        assert "reference.markers_xyz_m and predictor.camera_robot_delay_s" in \
            out["not_saved"]
        np.testing.assert_allclose(sup.config.reference.markers_xyz_m, truth, atol=0.003)
        assert sup.config.predictor.camera_robot_delay_s == \
            pytest.approx(out["details"]["delay_s"])
        assert store.active().version == 0
        recs = sup.runtime.advance(1.0 + 14.0)
        sources = {r.lens_source for r in recs if type(r).__name__ == "Telemetry"}
        assert sources == {"reference"}


def test_live_procedure_fields_are_checked_before_the_robot_moves(client):
    """Pairs of optical-axis poses that are no forward moves are refused before the survey
    (which would move the robot for minutes first); the live-only fields are refused with
    the rendered variant instead of ignored."""
    bad = [[x, 0.0, 0.2] for x in (-0.1, -0.1, 0.1, 0.1, 0.0, 0.0, 0.05, 0.05)]
    r = client.post("/api/procedures/optical-axis", json={"live": True, "poses": bad},
                    headers=H)
    assert r.status_code == 422 and "pair 0: the robot moved 0.000 m forward" in \
        r.json()["detail"]
    sideways = [[x, y, 0.2] for x in (-0.1, 0.1, 0.0, 0.05) for y in (0.0, 0.2)]
    sideways[1][0] += 0.05
    r = client.post("/api/procedures/optical-axis", json={"live": True, "poses": sideways},
                    headers=H)
    assert r.status_code == 422 and "pair 0" in r.json()["detail"] and "sideways" in \
        r.json()["detail"]
    for name, extra in (("table-height", {"duration_s": 30}),
                        ("optical-axis", {"poses": sideways}),
                        ("offset", {"ball_xyz_m": [0.0, 1.0, 0.3]})):
        r = client.post(f"/api/procedures/{name}", json={"live": False, **extra}, headers=H)
        assert r.status_code == 422 and "live procedure only" in r.json()["detail"], name
    r = client.post("/api/procedures/stop", headers=H)
    assert r.status_code == 409 and "POST /api/identify/stop" in r.json()["detail"]


@pytest.mark.parametrize("live", [True, False])
@pytest.mark.parametrize("pattern", ["1x1", "1x5", "0x5", "2x6", "9x2", "2x2"])
def test_a_board_of_fewer_than_3x3_corners_is_refused_rendered_or_live(client, live,
                                                                       pattern):
    """The rendered board raised out of the simulator (500) where the live path said 422;
    a side of 2 passed that and OpenCV's finder raised (500)."""
    r = client.post("/api/procedures/distortion", headers=H,
                    json={"pattern": pattern, "square_m": 0.02, "live": live})
    assert r.status_code == 422, r.text
    assert r.json()["detail"] == f"pattern {pattern!r}: at least 3x3 inner corners"


def test_a_board_view_of_fewer_than_3x3_corners_is_refused(client):
    """OpenCV's finder raised on a side of 2 (a 500)."""
    r = client.post("/api/procedures/distortion/views", json={"pattern": "2x6"}, headers=H)
    assert r.status_code == 422, r.text
    assert r.json()["detail"] == "pattern '2x6': at least 3x3 inner corners"


def test_find_corners_names_a_board_opencv_refuses():
    import numpy as np

    from core.calib.optical_axis import find_corners
    from core.calib.result import CalibrationError

    with pytest.raises(CalibrationError, match=r"2x6 checkerboard: OpenCV refused it"):
        find_corners(np.zeros((48, 64), np.uint8), (2, 6))


def test_a_rendered_procedure_the_configuration_cannot_run_is_a_409(client, monkeypatch):
    """A ball radius the running loop took left the simulated launcher without shots: the
    rendered table-height raised out of the route (a 500 after 32 s)."""
    import app.cmd_calibrate as cmd

    def no_shots(cfg, args):
        raise ValueError("the launcher found 0 of 4 shots in 405 candidates")

    monkeypatch.setattr(cmd, "run_procedure", no_shots)
    r = client.post("/api/procedures/table-height", headers=H, json={"live": False})
    assert r.status_code == 409, r.text
    assert r.json()["detail"] == ("the rendered table-height procedure cannot run on the "
                                  "running configuration: the launcher found 0 of 4 shots "
                                  "in 405 candidates")
