"""Every route of app/api.py through TestClient, including the refusals: missing/wrong
token (401/403), out-of-range thresholds, unknown mode, malformed JSON - each a 4xx whose
message names the field - with the running state unchanged."""

from __future__ import annotations

import json

import numpy as np
import pytest
from app_helpers import wait_for

BAD = {"X-Operator-Token": "not-the-token-xxxxxx"}


def test_status_reports_loop_process_and_health(client):
    s = client.get("/api/status").json()
    assert s["process"]["state"] == "running" and s["process"]["alive"]
    assert s["dev_mode"] is True
    wait_for(lambda: client.get("/api/status").json()["loop"] is not None)
    loop = client.get("/api/status").json()["loop"]
    assert loop["fps"] > 0 and loop["camera_state"] == "ok"
    assert client.get("/api/status/health").json() == {"ok": True, "state": "running"}


# ------------------------------------------------------------------------------ access
OPERATOR_ROUTES = [
    ("PUT", "/api/mode", {"mode": "tracking"}),
    ("PATCH", "/api/tracer", {"min_fill": 0.7}),
    ("PUT", "/api/config", None),
    ("POST", "/api/calibration", {"image_distance_px": 880.0, "kappa": 0.08,
                                  "optical_axis_px": [41.5, 75.4],
                                  "lens_offset_m": [0, 0, 0.12], "table_z_m": -0.15}),
    ("POST", "/api/calibration/rollback", None),
    ("POST", "/api/calibration/activate/0", None),
    ("POST", "/api/fault/reset", None),
]


@pytest.mark.parametrize(("method", "path", "body"), OPERATOR_ROUTES)
def test_state_changes_need_the_operator_token(client, method, path, body):
    if path == "/api/config":
        body = client.get("/api/config").json()
    before = client.get("/api/status").json()["mode"]
    r = client.request(method, path, json=body)
    assert r.status_code == 401 and "X-Operator-Token" in r.json()["detail"]
    r = client.request(method, path, json=body, headers=BAD)
    assert r.status_code == 403 and "wrong operator token" in r.json()["detail"]
    assert client.get("/api/status").json()["mode"] == before


def test_openapi_declares_the_api_key_scheme(client):
    spec = client.get("/openapi.json").json()
    scheme = spec["components"]["securitySchemes"]["OperatorToken"]
    assert scheme == {"type": "apiKey", "in": "header", "name": "X-Operator-Token",
                      "description": scheme["description"]}
    assert spec["paths"]["/api/mode"]["put"]["security"] == [{"OperatorToken": []}]
    assert "security" not in spec["paths"]["/api/estop"]["post"]
    assert client.get("/docs").status_code == 200


# -------------------------------------------------------------------------------- mode
def test_mode_switch_round_trip(client, auth):
    r = client.put("/api/mode", json={"mode": "kalman"}, headers=auth)
    assert r.status_code == 200 and r.json()["mode"] == "kalman"
    assert client.get("/api/mode").json()["mode"] == "kalman"
    # the loop itself reports it on the next frames
    sup = client.app.state.supervisor
    wait_for(lambda: sup.latest_telemetry.mode == "kalman", 5)
    client.put("/api/mode", json={"mode": "idle"}, headers=auth)


def test_unknown_mode_is_refused_naming_the_field(client, auth):
    before = client.get("/api/mode").json()["mode"]
    r = client.put("/api/mode", json={"mode": "warp-speed"}, headers=auth)
    assert r.status_code == 422
    assert r.json()["detail"].startswith("body.mode:")
    assert client.get("/api/mode").json()["mode"] == before


@pytest.mark.parametrize("raw", ['{"mode": "kalman"', "not json", '["kalman"]', ""])
def test_malformed_json_is_a_4xx_naming_the_body(client, auth, raw):
    before = client.get("/api/mode").json()["mode"]
    r = client.put("/api/mode", content=raw,
                   headers={**auth, "Content-Type": "application/json"})
    assert r.status_code == 422
    assert r.json()["detail"].startswith("body")
    assert client.get("/api/mode").json()["mode"] == before


@pytest.mark.parametrize("raw, detail", [
    ('{"mode": ', "body: not valid JSON (Expecting value at character 9)"),
    ("not json", "body: not valid JSON (Expecting value at character 0)"),
])
def test_a_body_that_is_not_json_says_where_it_breaks(client, auth, raw, detail):
    r = client.put("/api/mode", content=raw,
                   headers={**auth, "Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["detail"] == detail


@pytest.mark.parametrize("path, method, raw, detail", [
    ("/api/mode", "PUT", b'{"mode": "\xff"}',
     "body: not valid JSON (not UTF-8 text: byte 0xff at 10)"),
    ("/api/mode", "PUT", b"[" * 100_000, "body: not valid JSON (nested too deeply)"),
    ("/api/tracer", "PATCH", b'{"min_fill": ' + b"1" * 5000 + b"}",
     "body: not valid JSON (Exceeds the limit (4300 digits) for integer string conversion: "
     "value has 5000 digits; use sys.set_int_max_str_digits() to increase the limit)"),
])
def test_a_body_json_cannot_read_says_why(client, auth, path, method, raw, detail):
    """FastAPI answers these 400 "There was an error parsing the body", naming nothing."""
    r = client.request(method, path, content=raw,
                       headers={**auth, "Content-Type": "application/json"})
    assert r.status_code == 400 and r.json()["detail"] == detail


def test_json_sent_as_another_content_type_says_so(client, auth):
    r = client.put("/api/mode", content='{"mode": "idle"}',
                   headers={**auth, "Content-Type": "text/plain"})
    assert r.status_code == 422
    assert r.json()["detail"] == ("body: sent as text/plain: send the JSON object with "
                                  "Content-Type: application/json")


def test_extra_fields_are_refused(client, auth):
    r = client.put("/api/mode", json={"mode": "idle", "turbo": True}, headers=auth)
    assert r.status_code == 422 and "body.turbo" in r.json()["detail"]


# ------------------------------------------------------------------------------ tracer
def test_tracer_threshold_change_reads_back_and_reaches_the_loop(client, auth):
    g = client.get("/api/tracer").json()
    assert set(g["ranges"]) == set(g["tracer"])
    r = client.patch("/api/tracer", json={"max_chi2": 3.5}, headers=auth)
    assert r.status_code == 200, r.text
    assert r.json()["tracer"]["max_chi2"] == 3.5
    assert client.get("/api/tracer").json()["tracer"]["max_chi2"] == 3.5
    assert client.get("/api/config").json()["tracer"]["max_chi2"] == 3.5


def test_every_slider_end_is_a_threshold_the_config_accepts():
    """Both ends of every operator slider validate (an open gt/lt bound sits one step
    inside), so no slider position produces a 422."""
    from app.routes.tracer import RANGES
    from core.config import TracerConfig
    for name, r in RANGES.items():
        if r.kind == "bool":
            continue
        for v in (r.min, r.max):
            TracerConfig(**{name: int(v) if r.kind == "int" else v})


@pytest.mark.parametrize(("field", "value", "needle"), [
    ("min_fill", 5.0, "min_fill"),            # TracerConfig: le=2
    ("min_trace_length", 3, "min_trace_length"),  # TracerConfig: ge=4 (chi2 needs 4)
    ("max_chi2", 1000.0, "max_chi2"),          # operator range: <= 50
    ("max_missed_frames", -1, "max_missed_frames"),
])
def test_out_of_range_thresholds_are_refused(client, auth, field, value, needle):
    before = client.get("/api/tracer").json()["tracer"]
    r = client.patch("/api/tracer", json={field: value}, headers=auth)
    assert r.status_code == 422
    assert needle in r.json()["detail"]
    assert client.get("/api/tracer").json()["tracer"] == before


def test_tracer_wrong_type_and_unknown_field(client, auth):
    r = client.patch("/api/tracer", json={"min_fill": "lots"}, headers=auth)
    assert r.status_code == 422 and "body.min_fill" in r.json()["detail"]
    r = client.patch("/api/tracer", json={"min_fil": 0.5}, headers=auth)
    assert r.status_code == 422 and "body.min_fil" in r.json()["detail"]


def test_tracer_put_replaces_all(client, auth):
    full = client.get("/api/tracer").json()["tracer"]
    full["min_m00_seed_px2"] = 20.0
    r = client.put("/api/tracer", json=full, headers=auth)
    assert r.status_code == 200 and r.json()["tracer"] == full


# ------------------------------------------------------------------------------ config
def test_config_get_put_and_refusal(client, auth):
    cfg = client.get("/api/config").json()
    assert cfg["camera"]["rate_hz"] > 0
    cfg["predictor"]["gate_sigma"] = 3.0
    r = client.put("/api/config", json=cfg, headers=auth)
    assert r.status_code == 200 and r.json()["predictor"]["gate_sigma"] == 3.0
    r = _put_edited(client, auth, cfg, lambda c: c["camera"].update(rate_hz=-5))
    assert r.status_code == 422 and "body.camera.rate_hz" in r.json()["detail"]
    r = _put_edited(client, auth, cfg, lambda c: c["camera"].update(rate_hzz=50))
    assert r.status_code == 422 and "rate_hzz" in r.json()["detail"]
    assert client.get("/api/config").json() == cfg


def _put_edited(client, auth, cfg: dict, edit):
    """PUT /api/config with a deep copy of ``cfg`` changed by ``edit(copy)``."""
    body = json.loads(json.dumps(cfg))
    edit(body)
    return client.put("/api/config", json=body, headers=auth)


def test_config_put_needs_the_whole_configuration_and_the_slider_ranges(client, auth):
    """A partial PUT would reset what it leaves out to the defaults; a tracer value beyond
    the sliders' range would lock every later slider change."""
    cfg = client.get("/api/config").json()
    r = _put_edited(client, auth, cfg, lambda c: c.pop("predictor"))
    assert r.status_code == 422 and "missing: predictor" in r.json()["detail"]
    r = _put_edited(client, auth, cfg, lambda c: c.update(predictor={}))
    assert r.status_code == 422 and "predictor.gate_sigma" in r.json()["detail"]
    r = _put_edited(client, auth, cfg, lambda c: c["tracer"].update(min_m00_seed_px2=1e6))
    assert r.status_code == 422 and "tracer.min_m00_seed_px2" in r.json()["detail"]
    nan = json.dumps(cfg).replace('"gate_sigma": ' + json.dumps(cfg["predictor"]["gate_sigma"]),
                                  '"gate_sigma": Infinity')
    r = client.put("/api/config", content=nan.encode(),
                   headers={**auth, "Content-Type": "application/json"})
    assert r.status_code == 422 and "finite" in r.json()["detail"]
    assert client.get("/api/config").json() == cfg


def test_tracer_put_needs_every_threshold_and_patch_refuses_null(client, auth):
    before = client.get("/api/tracer").json()["tracer"]
    r = client.put("/api/tracer", json={"min_fill": 0.7}, headers=auth)
    assert r.status_code == 422 and "body.max_chi2" in r.json()["detail"]
    r = client.patch("/api/tracer", json={"min_fill": None}, headers=auth)
    assert r.status_code == 422 and "body.min_fill: null is not a value" in r.json()["detail"]
    r = client.patch("/api/tracer", content=b'{"min_fill": NaN}',
                     headers={**auth, "Content-Type": "application/json"})
    assert r.status_code == 422 and "finite" in r.json()["detail"]
    assert client.get("/api/tracer").json()["tracer"] == before


def test_calibration_values_no_table_can_have_are_refused(client, auth):
    before = client.get("/api/calibration").json()
    for change, key in (({"table_z_m": 1e300}, "table_z_m"),
                        ({"lens_offset_m": [1e6, -1e6, 1e6]}, "lens_offset_m")):
        r = client.post("/api/calibration", json={**CAL, **change}, headers=auth)
        assert r.status_code == 422 and key in r.json()["detail"], r.text
    r = client.post(f"/api/calibration/activate/1{'0' * 300}", headers=auth)
    assert r.status_code == 404
    assert client.get("/api/calibration").json() == before


def test_a_pointer_at_a_missing_version_is_reported(client, auth):
    store = client.app.state.calib_store
    ptr = store.dir / "active.json"
    good = ptr.read_bytes() if ptr.exists() else None
    ptr.write_text('{"active": 777, "history": [0, 777]}')
    try:
        st = client.get("/api/status").json()
        assert st["calibration_version"] is None and "v0777.json" in st["calibration_error"]
        r = client.post("/api/calibration", json=CAL, headers=auth)
        assert r.status_code == 409 and not (store.dir / "v0778.json").exists()
    finally:
        if good is None:
            ptr.unlink()
        else:
            ptr.write_bytes(good)


def test_identify_nan_is_refused_as_not_finite(client, auth):
    r = client.post("/api/identify", content=b'{"duration_s": NaN}',
                    headers={**auth, "Content-Type": "application/json"})
    assert r.status_code == 422 and "body.duration_s: Input should be a finite number" in \
        r.json()["detail"]


def test_preview_stream_frame_count_must_be_positive(client):
    assert client.get("/api/preview.mjpg?max_frames=0").status_code == 422


def test_a_config_put_racing_a_calibration_change_cannot_undo_it(client, auth):
    """The versioned-section check and the apply are one step under the config lock: a
    calibration activated while a PUT waits makes the PUT a 409, it is never overwritten
    by the body's older calibration."""
    import threading

    cfg = client.get("/api/config").json()
    sup = client.app.state.supervisor
    out = {}
    with sup.config_lock:  # an activation in progress elsewhere holds the lock
        t = threading.Thread(target=lambda: out.update(
            r=client.put("/api/config", json=cfg, headers=auth)))
        t.start()
        t.join(0.5)  # the PUT waits for the lock
        assert t.is_alive()
        # what POST /api/calibration does under that lock: store a version, apply it
        store = client.app.state.calib_store
        body = {k: v for k, v in CAL.items() if k != "note"}
        rec = store.save(store.validate({**body, "kappa": 0.031}))
        sup.apply_config(sup.config.model_copy(update={"calibration": rec}))
    t.join(10)
    assert out["r"].status_code == 409 and "calibration" in out["r"].json()["detail"]
    active = client.get("/api/calibration").json()["active"]
    assert client.get("/api/config").json()["calibration"] == active
    # (the module's client is shared: back to the calibration the other tests expect)
    r = client.post("/api/calibration/rollback", headers=auth)
    assert r.status_code == 200 and r.json()["active"] == cfg["calibration"]


def test_config_put_refuses_changes_to_the_versioned_sections(client, auth):
    """calibration and robot_model have their own versioned stores: a PUT of the whole
    configuration that changes them is refused (409, naming the section and the way), and
    nothing of it is applied."""
    cfg = client.get("/api/config").json()
    for section, key, value, how in (("calibration", "kappa", 0.123, "POST /api/calibration"),
                                     ("robot_model", "plant_wn_hz", 2.5, "/api/identify")):
        bad = json.loads(json.dumps(cfg))
        bad[section][key] = value
        bad["predictor"]["gate_sigma"] = 4.5  # an allowed change in the same body
        r = client.put("/api/config", json=bad, headers=auth)
        assert r.status_code == 409, r.text
        detail = r.json()["detail"]
        assert f"body.{section}" in detail and "versioned" in detail and how in detail
        assert client.get("/api/config").json() == cfg


# ------------------------------------------------------------------------- calibration
CAL = {"image_distance_px": 900.0, "kappa": 0.07, "optical_axis_px": [40.0, 70.0],
       "lens_offset_m": [0.0, 0.0, 0.12], "table_z_m": -0.15, "note": "test"}


def test_calibration_versions_activate_and_roll_back(client, auth):
    """(Relative to what is active at its start: the module's client keeps the versions
    other tests stored.)"""
    c = client.get("/api/calibration").json()
    v0 = c["active"]["version"]
    r = client.post("/api/calibration", json=CAL, headers=auth)
    assert r.status_code == 201, r.text
    body = r.json()
    v = body["active"]["version"]
    assert v > v0 and body["active"]["image_distance_px"] == 900.0
    assert client.get("/api/config").json()["calibration"]["image_distance_px"] == 900.0
    r = client.post("/api/calibration/rollback", headers=auth)
    assert r.status_code == 200 and r.json()["active"]["version"] == v0
    assert client.get("/api/config").json()["calibration"]["version"] == v0
    r = client.post(f"/api/calibration/activate/{v}", headers=auth)
    assert r.status_code == 200 and r.json()["active"]["version"] == v
    versions = [x["version"] for x in r.json()["versions"]]
    assert versions[0] == 0 and v0 in versions and v in versions
    r = client.post("/api/calibration/activate/999", headers=auth)
    assert r.status_code == 404 and "999" in r.json()["detail"]


def test_bad_calibration_is_refused_and_nothing_changes(client, auth):
    before = client.get("/api/calibration").json()
    r = client.post("/api/calibration", json={**CAL, "kappa": 5.0}, headers=auth)
    assert r.status_code == 422 and "body.kappa" in r.json()["detail"]
    r = client.post("/api/calibration", json={**CAL, "lens_offset_m": [0, 0]}, headers=auth)
    assert r.status_code == 422 and "lens_offset_m" in r.json()["detail"]
    for key in ("kappa", "image_distance_px"):  # NaN said as NaN, not as a failed bound
        raw = json.dumps({**CAL, key: "@"}).replace('"@"', "NaN")
        r = client.post("/api/calibration", content=raw,
                        headers={**auth, "Content-Type": "application/json"})
        assert r.status_code == 422
        assert r.json()["detail"] == f"body.{key}: Input should be a finite number"
    assert client.get("/api/calibration").json() == before


def test_a_pointer_file_broken_while_serving_refuses_and_changes_nothing(client, auth):
    """active.json corrupted under a running appliance: the calibration routes say which
    file and why (409, not 500), the status page still answers, and a new calibration is
    neither applied to the loop nor written."""
    store = client.app.state.calib_store
    ptr = store.dir / "active.json"
    good = ptr.read_bytes() if ptr.exists() else None
    cfg_before = client.get("/api/config").json()["calibration"]
    files_before = sorted(p.name for p in store.dir.iterdir())
    ptr.write_text('{"active": 1, "hist')
    try:
        r = client.get("/api/calibration")
        assert r.status_code == 409 and "active.json" in r.json()["detail"]
        st = client.get("/api/status")
        assert st.status_code == 200
        assert st.json()["calibration_version"] is None
        assert "active.json" in st.json()["calibration_error"]
        r = client.post("/api/calibration", json={**CAL, "kappa": 0.03}, headers=auth)
        assert r.status_code == 409 and "active.json" in r.json()["detail"]
        assert client.get("/api/config").json()["calibration"] == cfg_before
        assert sorted(p.name for p in store.dir.iterdir()) == files_before
    finally:
        if good is None:
            ptr.unlink()
        else:
            ptr.write_bytes(good)
    assert client.get("/api/calibration").status_code == 200


# ------------------------------------------------------------------------------ safety
def test_estop_needs_no_token_and_blocks_until_reset(client, auth):
    r = client.post("/api/estop")
    assert r.status_code == 200
    assert r.json()["estop"] is True and r.json()["confirmed_by_loop"] is True
    assert client.get("/api/status").json()["estop_latched"] is True
    r = client.put("/api/mode", json={"mode": "kalman"}, headers=auth)
    assert r.status_code == 409 and "refused by the loop" in r.json()["detail"]
    assert client.get("/api/mode").json()["mode"] == "idle"
    assert client.post("/api/fault/reset").status_code == 401
    r = client.post("/api/fault/reset", headers=auth)
    assert r.status_code == 200
    assert client.get("/api/status").json()["estop_latched"] is False
    r = client.put("/api/mode", json={"mode": "kalman"}, headers=auth)
    assert r.status_code == 200
    client.put("/api/mode", json={"mode": "idle"}, headers=auth)


# ------------------------------------------------------------------- stats, telemetry
def test_hit_statistics(client):
    wait_for(lambda: client.get("/api/stats/hits").json()["balls"] >= 2)
    h = client.get("/api/stats/hits").json()
    assert 0 <= h["hits"] <= h["reachable"] <= h["balls"]
    if h["reachable"]:  # SPEC 2: the rate is over the reachable balls
        assert h["hit_rate"] == pytest.approx(h["hits"] / h["reachable"])
    assert h["recent"] and h["recent"][-1]["kind"] == "hit"


def test_latest_telemetry(client):
    r = client.get("/api/telemetry")
    assert r.status_code == 200
    msg = r.json()
    assert msg["type"] == "telemetry" and msg["data"]["seq"] > 0


def test_websocket_streams_telemetry_in_order(client):
    """25 telemetry records arrive, newest seq last, with the appliance status among them.
    (A liveness check with a generous deadline, not a rate: a rate asserted in wall time
    failed on a busy machine; the hub's thinning to telemetry_hz is tested in test_hub.)"""
    import time

    with client.websocket_connect("/ws/telemetry") as ws:
        t0 = time.monotonic()
        seqs, types = [], set()
        while len(seqs) < 25 and time.monotonic() - t0 < 15.0:
            msg = json.loads(ws.receive_text())
            types.add(msg["type"])
            if msg["type"] == "telemetry":
                seqs.append(msg["data"]["seq"])
        assert len(seqs) == 25
        assert seqs == sorted(seqs) and len(set(seqs)) == 25
        assert "appliance" in types
    assert wait_for(lambda: len(client.app.state.hub.clients) == 0, 5) is True


# ------------------------------------------------------------------------------ preview
def test_preview_snapshot_and_mjpeg(client):
    r = client.get("/api/preview.jpg")
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    assert r.content[:2] == b"\xff\xd8"
    wait_for(lambda: int(client.get("/api/preview.jpg").headers["x-frame-seq"]) >= 0, 10)
    with client.stream("GET", "/api/preview.mjpg?max_frames=2") as s:
        assert s.headers["content-type"].startswith("multipart/x-mixed-replace")
        data = b"".join(s.iter_bytes())
    assert data.count(b"--frame\r\n") == 2 and data.count(b"\xff\xd8") >= 2


def test_the_camera_frame_is_the_cameras_image_lossless_and_without_overlays(client):
    """GET /api/frame.png: what a real rig's calibration captures (the fake runtime's raw
    frame is all zeros; its preview paints the green channel)."""
    import cv2
    import numpy as np

    r = client.get("/api/frame.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    cfg = client.app.state.supervisor.config
    assert img.shape == (cfg.camera.height_px, cfg.camera.width_px, 3)
    assert int(img.max()) == 0  # no overlay, no preview paint: the frame as it came


def test_operator_page_is_served(client):
    r = client.get("/")
    assert r.status_code == 200 and "E-STOP" in r.text
    assert client.get("/static/app.js").status_code == 200


def test_a_calibration_posted_by_hand_keeps_the_colour_table(client, auth, tmp_path):
    """calibration.colour_table (the colour procedure's table from clicks) stays when a
    calibration is posted without it; an explicit null removes it."""
    from core.vision.classify import ColourLUT

    rng = np.random.default_rng(0)
    ball = np.clip(np.array((30, 120, 240)) + rng.normal(0, 4, (200, 3)), 0, 255)
    bg = np.clip(np.array((90, 100, 105)) + rng.normal(0, 4, (200, 3)), 0, 255)
    table = str(ColourLUT.train_from_pixels(ball, bg).save(tmp_path / "t.npz"))
    store = client.app.state.calib_store
    r = client.post("/api/calibration", json={**CAL, "colour_table": table}, headers=auth)
    assert r.status_code == 201, r.text
    assert store.active().colour_table == table
    r = client.post("/api/calibration", json={**CAL, "kappa": 0.079}, headers=auth)
    assert r.status_code == 201 and store.active().colour_table == table
    assert store.active().kappa == 0.079
    r = client.post("/api/calibration", json={**CAL, "colour_table": None}, headers=auth)
    assert r.status_code == 201 and store.active().colour_table is None


def test_a_calibration_posted_by_hand_keeps_the_table_bounce(client, auth):
    """calibration.table_bounce (the table-bounce procedure's) likewise: kept when left out,
    removed by null, refused out of range (nothing stored)."""
    store = client.app.state.calib_store
    r = client.post("/api/calibration", json={**CAL, "table_bounce": [0.86, 0.25]},
                    headers=auth)
    assert r.status_code == 201, r.text
    assert store.active().table_bounce == (0.86, 0.25)
    assert client.app.state.supervisor.config.calibration.table_bounce == (0.86, 0.25)
    r = client.post("/api/calibration", json={**CAL, "kappa": 0.079}, headers=auth)
    assert r.status_code == 201 and store.active().table_bounce == (0.86, 0.25)
    n = store.active_version
    r = client.post("/api/calibration", json={**CAL, "table_bounce": [1.3, 0.25]},
                    headers=auth)
    assert r.status_code == 422 and "table_bounce" in r.text
    assert store.active_version == n
    r = client.post("/api/calibration", json={**CAL, "table_bounce": None}, headers=auth)
    assert r.status_code == 201 and store.active().table_bounce is None


def test_a_store_failure_whose_rollback_the_loop_refuses_names_both_failures():
    """apply_then_commit: the loop took the new configuration, the store refused it, and the
    loop refuses the old one again. The error names both and says what runs; it used to be
    the rollback's bare refusal, with nothing about the store."""
    from fastapi import HTTPException

    from app.routes.deps import apply_then_commit
    from app.supervisor import LoopUnavailable

    class Sup:
        config = "old"

        def __init__(self):
            self.applied = []

        def apply_config(self, cfg):
            if cfg == "old":
                raise LoopUnavailable("loop process is stopped")
            self.applied.append(cfg)

    def commit():
        raise OSError("disk full")

    sup = Sup()
    with pytest.raises(HTTPException) as exc:
        apply_then_commit(sup, "new", commit, "calibration")
    assert sup.applied == ["new"] and exc.value.status_code == 503
    d = exc.value.detail
    assert "calibration not stored (disk full)" in d and "loop process is stopped" in d
    assert "the loop runs the new one" in d
