"""The operator's changes kept across restarts of the appliance (``app.settings_store``):
kept over the rig file they were made on, set aside when that file changes, refused naming
the file when it cannot be used; and through the app, a slider's value after a restart."""

from __future__ import annotations

import json

import pytest
from app_helpers import FAKE_RUNTIME, TOKEN, make_settings, wait_for
from fastapi.testclient import TestClient

from app.api import create_app, open_stores
from app.settings_store import FILE_NAME, KeptSettingsError, SettingsStore
from core.config import load_config

AUTH = {"X-Operator-Token": TOKEN}


def _changed(cfg, min_fill=0.71, delay_s=0.15):
    return cfg.model_copy(update={
        "tracer": cfg.tracer.model_copy(update={"min_fill": min_fill}),
        "predictor": cfg.predictor.model_copy(update={"camera_robot_delay_s": delay_s})})


def test_changes_are_kept_over_the_same_rig_file_and_the_versioned_sections_are_not(tmp_path):
    base = load_config()
    store = SettingsStore(tmp_path, base)
    assert store.load() == base and store.note is None  # nothing kept yet
    run = _changed(base)
    run = run.model_copy(update={"calibration": run.calibration.model_copy(
        update={"image_distance_px": 700.0})})  # the calibration store's business
    store.save(run)
    doc = json.loads((tmp_path / FILE_NAME).read_text())
    assert "calibration" not in doc["config"] and "robot_model" not in doc["config"]
    again = SettingsStore(tmp_path, base)
    got = again.load()
    assert got.tracer.min_fill == 0.71 and got.predictor.camera_robot_delay_s == 0.15
    assert got.calibration == base.calibration and got.robot_model == base.robot_model
    assert "operator's changes" in again.note
    again.save(base)  # back to the rig file's own values: nothing to keep
    assert not (tmp_path / FILE_NAME).exists()


def test_an_edited_rig_file_wins_and_the_old_changes_are_set_aside(tmp_path):
    base = load_config()
    SettingsStore(tmp_path, base).save(_changed(base))
    edited = base.model_copy(update={"tracer": base.tracer.model_copy(
        update={"max_chi2": base.tracer.max_chi2 + 1.0})})
    store = SettingsStore(tmp_path, edited)
    assert store.load() == edited
    aside = list(tmp_path.glob("settings.set-aside-*.json"))
    assert len(aside) == 1 and not (tmp_path / FILE_NAME).exists()
    assert "rig file's settings changed" in store.note and str(aside[0]) in store.note
    assert json.loads(aside[0].read_text())["config"]["tracer"]["min_fill"] == 0.71


def test_changes_over_another_rig_file_that_cannot_be_moved_do_not_stop_the_start(
        tmp_path, monkeypatch):
    import app.settings_store as kept

    base = load_config()
    SettingsStore(tmp_path, base).save(_changed(base))
    edited = base.model_copy(update={"name": "another rig"})

    def read_only(*_a):
        raise OSError(30, "Read-only file system")

    monkeypatch.setattr(kept.os, "replace", read_only)
    store = SettingsStore(tmp_path, edited)
    assert store.load() == edited
    assert "could not be moved aside (Read-only file system)" in store.note
    assert (tmp_path / FILE_NAME).exists()


@pytest.mark.parametrize("text, why", [
    ("{not json", "not valid JSON"),
    ('["a list"]', "not a settings file"),
    # (a RecursionError and a bare ValueError escaped before: serve gave a traceback)
    ("[" * 100_000, r"not valid JSON \(nested too deeply\)"),
    ('{"base": ' + "1" * 4301 + "}", r"not valid JSON \(Exceeds the limit"),
    (None, "tracer.min_fill"),
    ("calibration", "own versioned store"),
])
def test_a_file_that_cannot_be_used_is_refused_naming_it(tmp_path, text, why):
    base = load_config()
    store = SettingsStore(tmp_path, base)
    store.save(_changed(base))
    path = tmp_path / FILE_NAME
    doc = json.loads(path.read_text())
    if text is None:
        doc["config"]["tracer"]["min_fill"] = 7.0
        text = json.dumps(doc)
    elif text == "calibration":
        doc["config"]["calibration"] = base.calibration.model_dump(mode="json")
        text = json.dumps(doc)
    path.write_text(text)
    with pytest.raises(KeptSettingsError, match=why) as err:
        SettingsStore(tmp_path, base).load()
    assert str(path) in str(err.value) and "to start from the rig file" in str(err.value)
    assert path.read_text() == text  # left as it was for the operator to look at


def test_a_slider_moved_on_the_page_is_still_there_after_a_restart(tmp_path):
    """PATCH /api/tracer, then the appliance ends and starts again on the same data
    directory and rig file: the threshold is the operator's, not the rig file's."""
    cfg = load_config()
    settings = make_settings(tmp_path)
    app = create_app(settings, cfg, runtime_path=FAKE_RUNTIME)
    with TestClient(app) as c:
        wait_for(lambda: app.state.supervisor.latest_telemetry is not None)
        r = c.patch("/api/tracer", json={"min_fill": 0.66}, headers=AUTH)
        assert r.status_code == 200, r.text
    assert (tmp_path / FILE_NAME).exists()
    assert open_stores(settings, cfg).run_cfg.tracer.min_fill == 0.66
    app = create_app(settings, cfg, runtime_path=FAKE_RUNTIME)
    with TestClient(app) as c:
        wait_for(lambda: app.state.supervisor.latest_telemetry is not None)
        assert c.get("/api/tracer").json()["tracer"]["min_fill"] == 0.66
        assert c.get("/api/config").json()["tracer"]["min_fill"] == 0.66


def test_a_change_that_cannot_be_kept_runs_and_says_so(tmp_path):
    cfg = load_config()
    app = create_app(make_settings(tmp_path), cfg, runtime_path=FAKE_RUNTIME)
    with TestClient(app) as c:
        sup = app.state.supervisor
        wait_for(lambda: sup.latest_telemetry is not None)

        def full(_cfg):
            raise OSError(28, "No space left on device")

        sup.keep_config = full
        assert c.patch("/api/tracer", json={"min_fill": 0.64}, headers=AUTH).status_code == 200
        assert c.get("/api/tracer").json()["tracer"]["min_fill"] == 0.64
        fault = c.get("/api/status").json()["fault"]
        assert "will not last a restart" in fault and "No space left" in fault
        sup.keep_config = app.state.kept_settings.save
        assert c.patch("/api/tracer", json={"min_fill": 0.65}, headers=AUTH).status_code == 200
        assert c.get("/api/status").json()["fault"] is None


def test_the_rig_files_settings_come_back_on_request(tmp_path):
    """POST /api/config/reset: the running configuration is the rig file's again (the
    active calibration version stays), and nothing is kept any more."""
    cfg = load_config()
    app = create_app(make_settings(tmp_path), cfg, runtime_path=FAKE_RUNTIME)
    with TestClient(app) as c:
        wait_for(lambda: app.state.supervisor.latest_telemetry is not None)
        cal = {k: v for k, v in c.get("/api/calibration").json()["active"].items()
               if k not in ("version", "created", "colour_table")}
        assert c.post("/api/calibration", json={**cal, "kappa": 0.081},
                      headers=AUTH).status_code == 201
        assert c.get("/api/status").json()["settings_changed"] is False
        assert c.patch("/api/tracer", json={"min_fill": 0.66}, headers=AUTH).status_code == 200
        assert (tmp_path / FILE_NAME).exists()
        assert c.get("/api/status").json()["settings_changed"] is True
        assert c.post("/api/config/reset").status_code == 401
        r = c.post("/api/config/reset", headers=AUTH)
        assert r.status_code == 200, r.text
        assert r.json()["tracer"] == cfg.tracer.model_dump(mode="json")
        assert r.json()["calibration"]["kappa"] == 0.081
        assert c.get("/api/tracer").json()["tracer"]["min_fill"] == cfg.tracer.min_fill
        assert not (tmp_path / FILE_NAME).exists()
        assert c.get("/api/status").json()["settings_changed"] is False



def test_set_aside_moves_the_kept_settings_and_says_where(tmp_path):
    """What the supervisor does with kept settings a loop cannot start with."""
    base = load_config()
    store = SettingsStore(tmp_path, base)
    assert store.set_aside() == "no settings were kept"
    store.save(_changed(base))
    text = (tmp_path / FILE_NAME).read_text()
    where = store.set_aside()
    (aside,) = tmp_path.glob("settings.set-aside-*.json")
    assert where == f"those changes are in {aside}"
    assert aside.read_text() == text and not (tmp_path / FILE_NAME).exists()
    assert store.load() == base
