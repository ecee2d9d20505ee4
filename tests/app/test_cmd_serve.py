"""``pongbot serve`` as the README runs it: starts on the simulated rig (real runtime),
prints the URLs and the development token, serves, and on SIGTERM parks the robot and
exits cleanly."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from app_helpers import free_port, wait_for

ROOT = Path(__file__).resolve().parents[2]


def test_serve_prints_urls_serves_and_stops_cleanly_on_sigterm(tmp_path):
    port, vport = free_port(), free_port()
    env = {**os.environ, "PONGBOT_DATA_DIR": str(tmp_path), "PYTHONUNBUFFERED": "1"}
    env.pop("PONGBOT_OPERATOR_TOKEN", None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--viser-port",
         str(vport)], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True)
    lines: list[str] = []
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30:
            line = proc.stdout.readline()
            lines.append(line)
            if line.startswith("Ctrl-C"):
                break
        out = "".join(lines)
        assert "development mode" in out
        assert f"http://127.0.0.1:{port}/" in out and f"http://127.0.0.1:{vport}/" in out
        token = next(ln.split(":", 1)[1].split()[0] for ln in lines
                     if "operator token:" in ln)
        assert len(token) >= 12

        def status():
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/status",
                                            timeout=5) as r:
                    return json.loads(r.read())
            except OSError:
                return None

        wait_for(lambda: (s := status()) and s["loop"] is not None, 60, 0.25)
        req = urllib.request.Request(f"http://127.0.0.1:{port}/api/mode", method="PUT",
                                     data=b'{"mode":"tracking"}',
                                     headers={"Content-Type": "application/json",
                                              "X-Operator-Token": token})
        assert json.loads(urllib.request.urlopen(req, timeout=10).read())["mode"] == "tracking"
        loop_pid = status()["process"]["pid"]
        # a page holds the endless preview stream: the stop must not wait for it
        preview = urllib.request.urlopen(f"http://127.0.0.1:{port}/api/preview.mjpg",
                                         timeout=30)
        assert preview.read(64)
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=30)
        tail = preview.read()  # the stream ended (EOF), it was not cut by a timeout
        assert tail is not None
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, rest
    assert f"pongbot loop (pid {loop_pid}): stopped, robot parked" in rest
    assert "pongbot serve: stopped." in rest
    # (uvicorn's words when its 3 s grace runs out with a response still going)
    assert "graceful shutdown exceeded" not in rest and "Traceback" not in rest, rest
    assert not Path(f"/proc/{loop_pid}").exists()


def test_serve_refuses_to_start_without_a_real_token_outside_dev_mode(tmp_path):
    env = {**os.environ, "PONGBOT_DATA_DIR": str(tmp_path), "PONGBOT_DEV_MODE": "false",
           "PONGBOT_OPERATOR_TOKEN": "changeme"}
    r = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--port", str(free_port())],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "refusing to start" in r.stderr and "PONGBOT_OPERATOR_TOKEN" in r.stderr


def _serve_with_active_version_1(data_dir, record_json: str):
    """``pongbot serve`` on a data dir whose active calibration is version 1 = the given
    record text; the finished process (it is expected to refuse)."""
    cal = data_dir / "calibration"
    cal.mkdir()
    (cal / "v0001.json").write_text(record_json)
    (cal / "active.json").write_text('{"active": 1, "history": [0, 1]}')
    env = {**os.environ, "PONGBOT_DATA_DIR": str(data_dir)}
    return subprocess.run([sys.executable, "-m", "app.cli", "serve", "--port",
                           str(free_port()), "--no-scene"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=60)


def test_serve_refuses_to_start_on_an_unreadable_active_calibration(tmp_path):
    """A stored calibration it cannot read is not replaced silently by another: serve exits
    with status 2 and one line naming the file, the problem and the way out."""
    r = _serve_with_active_version_1(tmp_path, '{"kappa": "much"}')
    assert r.returncode == 2, r.stdout + r.stderr
    cal = tmp_path / "calibration"
    assert "refusing to start" in r.stderr and str(cal / "v0001.json") in r.stderr
    assert "kappa" in r.stderr and "Traceback" not in r.stderr
    assert "operator page" not in r.stdout  # nothing was served


def test_serve_refuses_to_start_on_a_broken_colour_table(tmp_path):
    """The loop process loads the colour table; a corrupt one would restart it forever.
    serve checks it first: status 2 and one line naming the file."""
    bad = tmp_path / "lut.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    rig = tmp_path / "rig.toml"
    rig.write_text(f'[vision]\nclassifier_path = "{bad}"\n')
    env = {**os.environ, "PONGBOT_DATA_DIR": str(tmp_path)}
    r = subprocess.run([sys.executable, "-m", "app.cli", "--config", str(rig), "serve",
                        "--port", str(free_port()), "--no-scene"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "refusing to start" in r.stderr and str(bad) in r.stderr
    assert "not a colour classifier file" in r.stderr and "Traceback" not in r.stderr
    assert "operator page" not in r.stdout


def test_bad_settings_are_one_line_naming_the_flag_or_variable(tmp_path):
    env = {**os.environ, "PONGBOT_DATA_DIR": str(tmp_path), "PONGBOT_TELEMETRY_HZ": "10"}
    r = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--port", "99999"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "refusing to start" in lines[0]
    assert "--port: Input should be less than or equal to 65535" in lines[0]
    assert "PONGBOT_TELEMETRY_HZ: Input should be greater than or equal to 25" in lines[0]


def test_an_address_it_cannot_listen_on_is_refused_naming_the_flag(tmp_path):
    """viser's start hung on it (and ignored SIGTERM); without the scene uvicorn said only
    'Name or service not known'."""
    env = {**os.environ, "PONGBOT_DATA_DIR": str(tmp_path)}
    r = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--host", "999.1.1.1"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        "pongbot serve: refusing to start: --host (PONGBOT_HOST) '999.1.1.1' is not an "
        "address to listen on")


def test_serve_refuses_to_start_when_the_active_calibrations_colour_table_is_gone(tmp_path):
    """A stored calibration naming a colour table (from the colour clicks) whose file is
    gone: the loop would restart forever; serve refuses with the file and the way out."""
    gone = tmp_path / "calibration" / "colour_v1.npz"
    r = _serve_with_active_version_1(tmp_path, json.dumps(
        {"version": 1, "created": "test", "colour_table": str(gone)}))
    assert r.returncode == 2, r.stdout + r.stderr
    assert str(gone) in r.stderr and "active calibration, version 1" in r.stderr
    assert "Traceback" not in r.stderr and "operator page" not in r.stdout


def test_the_page_and_the_scene_on_one_port_is_refused(tmp_path):
    """viser took the port and uvicorn then failed with 'address already in use'."""
    env = {**os.environ, "PONGBOT_DATA_DIR": str(tmp_path)}
    r = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--port", "18008",
                        "--viser-port", "18008"], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2
    assert "the 3-D scene's port (--viser-port, PONGBOT_VISER_PORT) is the operator page's" \
        in r.stderr


def test_a_taken_scene_port_is_said_with_the_one_in_use(tmp_path, capsys):
    """viser moves on to the next free port; serve printed the one asked for."""
    import socket

    from app_helpers import FAKE_RUNTIME, free_port, make_settings
    from fastapi.testclient import TestClient

    from app.api import create_app
    from core.config import load_config

    taken = socket.socket()
    taken.bind(("127.0.0.1", free_port()))
    taken.listen()
    port = taken.getsockname()[1]
    try:
        settings = make_settings(tmp_path, scene=True, viser_port=port)
        app = create_app(settings, load_config(), runtime_path=FAKE_RUNTIME)
        with TestClient(app) as c:
            in_use = c.get("/api/status").json()["viser_port"]
        assert in_use != port
        assert f"port {port} was taken; the scene is on port {in_use} instead" in \
            capsys.readouterr().out
    finally:
        taken.close()
