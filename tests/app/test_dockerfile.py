"""The Dockerfile: slim Python 3.11, non-root, the README's install steps, a healthcheck on
a real status route, the ports, documented device passthrough, and a CMD that runs here."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, argument) with line continuations joined and comments dropped."""
    out, buf = [], ""
    for line in (ROOT / "Dockerfile").read_text().splitlines():
        s = line.strip()
        if not buf and (not s or s.startswith("#")):
            continue
        if s.startswith("#"):
            continue
        buf += " " + s.rstrip("\\").strip() if buf else s.rstrip("\\").strip()
        if not s.endswith("\\"):
            word, _, arg = buf.partition(" ")
            out.append((word.upper(), arg.strip()))
            buf = ""
    return out


def readme_run_command() -> list[str]:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"^\s+(bash \.ci/install && .*pongbot serve)\s*$", text, re.M)
    assert m, "README's run command not found"
    return [step.strip() for step in m.group(1).split("&&")]


def exec_form(arg: str) -> list[str]:
    return json.loads(arg) if arg.startswith("[") else shlex.split(arg)


def test_base_image_and_user():
    ins = instructions()
    assert ins[0][0] == "FROM" and re.fullmatch(r"python:3\.11-slim(-\w+)?", ins[0][1])
    users = [a for w, a in ins if w == "USER"]
    assert users and users[-1] not in ("root", "0")
    # the install runs as that user, not as root
    i_user = next(i for i, (w, _) in enumerate(ins) if w == "USER")
    i_install = next(i for i, (w, a) in enumerate(ins) if w == "RUN" and ".ci/install" in a)
    assert i_user < i_install


def test_install_steps_and_cmd_match_the_readme():
    steps = readme_run_command()
    install, serve = steps[:-1], steps[-1]
    runs = " && ".join(a for w, a in instructions() if w == "RUN")
    for step in install:
        assert step in runs, f"README step {step!r} missing from the Dockerfile's RUN steps"
    cmd = [a for w, a in instructions() if w == "CMD"][-1]
    assert exec_form(cmd) == shlex.split(serve)


def test_healthcheck_runs_against_the_port_and_host_serve_is_given(tmp_path):
    """The check's own command, run: healthy against an appliance on PONGBOT_PORT (it had
    127.0.0.1:8000 written in, wrong for any other port or a specific listen address), not
    healthy where nothing listens. Its route is a GET route of the app."""
    import sys

    from app_helpers import FAKE_RUNTIME, ServedApp, free_port, make_settings, wait_for

    from app.api import create_app
    from core.config import load_config

    hc = [a for w, a in instructions() if w == "HEALTHCHECK"]
    assert hc, "no HEALTHCHECK"
    cmd = exec_form(hc[0].split("CMD", 1)[1].strip())
    assert cmd[0] == ".venv/bin/python" and cmd[1] == "-c"
    path = re.search(r"(/api/[\w/.-]+)", cmd[2]).group(1)
    env = " ".join(a for w, a in instructions() if w == "ENV")
    assert "PONGBOT_PORT=" in env
    app = create_app(make_settings(tmp_path), load_config(), runtime_path=FAKE_RUNTIME)
    spec = app.openapi()
    assert path in spec["paths"] and "get" in spec["paths"][path]

    def check(port: int, host: str) -> int:
        return subprocess.run([sys.executable, "-c", cmd[2]], timeout=30, env={
            "PONGBOT_PORT": str(port), "PONGBOT_HOST": host}).returncode

    with ServedApp(app) as served:
        assert wait_for(lambda: check(served.port, "0.0.0.0") == 0, 20)
        assert check(served.port, "127.0.0.1") == 0
    assert check(free_port(), "0.0.0.0") != 0


def test_ports_and_device_passthrough_are_documented():
    exposed = {int(p) for w, a in instructions() if w == "EXPOSE" for p in a.split()}
    env = " ".join(a for w, a in instructions() if w == "ENV")
    http = int(re.search(r"PONGBOT_PORT=(\d+)", env).group(1))
    viser = int(re.search(r"PONGBOT_VISER_PORT=(\d+)", env).group(1))
    assert {http, viser} <= exposed
    assert "PONGBOT_HOST=0.0.0.0" in env
    text = (ROOT / "Dockerfile").read_text()
    assert "--device /dev/video0" in text and "--network host" in text
    assert "PONGBOT_OPERATOR_TOKEN" in text
    ignore = (ROOT / ".dockerignore").read_text().split()
    assert ".venv" in ignore and ".git" in ignore


def test_cmd_runs_help_in_this_venv():
    cmd = exec_form([a for w, a in instructions() if w == "CMD"][-1])
    exe = ROOT / cmd[0]
    if not exe.exists():
        pytest.fail(f"{exe} missing: install the package as the README says")
    r = subprocess.run([str(exe), *cmd[1:], "--help"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "usage: pongbot serve" in r.stdout and "--viser-port" in r.stdout


def _context_files() -> list[str]:
    """The tracked files a ``docker build .`` sends, with .dockerignore applied (its
    patterns are plain paths, globs and ``**/`` prefixes: matched per path component)."""
    import fnmatch

    pats = [p.strip().rstrip("/") for p in (ROOT / ".dockerignore").read_text().splitlines()
            if p.strip() and not p.startswith("#")]
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.split()

    def ignored(path: str) -> bool:
        parts = path.split("/")
        prefixes = ["/".join(parts[:i]) for i in range(1, len(parts) + 1)]
        for pat in pats:
            pat = pat.removeprefix("**/")
            if any(fnmatch.fnmatch(pre, pat) or fnmatch.fnmatch(pre.rsplit("/", 1)[-1], pat)
                   for pre in prefixes):
                return True
        return False

    return [f for f in tracked if not ignored(f)]


def test_the_build_context_holds_every_file_the_default_rig_loads():
    """A default image must start: the colour table and the CAN database the shipped
    configs name are in the build context (an ignored ``data`` once left the table out and
    ``serve`` refused to start in the image)."""
    from core.config import CONFIG_DIR, load_config

    files = set(_context_files())
    assert "pyproject.toml" in files and ".ci/install" in files
    rigs = sorted(p.name for p in CONFIG_DIR.glob("rig*.toml"))
    assert {"rig.toml", "rig_modern.toml", "rig_reference.toml"} <= set(rigs)
    for rig in rigs:
        cfg = load_config(CONFIG_DIR / rig)
        lut = (ROOT / cfg.vision.data_dir / cfg.vision.classifier_path).relative_to(ROOT)
        dbc = cfg.can.dbc_file().resolve().relative_to(ROOT)
        assert str(lut) in files and str(dbc) in files, (rig, lut, dbc)


def test_the_volume_is_where_the_appliance_writes_and_hides_no_shipped_file():
    env = " ".join(a for w, a in instructions() if w == "ENV")
    data_dir = re.search(r"PONGBOT_DATA_DIR=(\S+)", env).group(1)
    volumes = [v for w, a in instructions() if w == "VOLUME" for v in exec_form(a)]
    assert volumes == [data_dir]
    workdir = [a for w, a in instructions() if w == "WORKDIR"][-1]
    shipped = [f"{workdir}/{f}" for f in _context_files()]
    assert not [f for f in shipped if f.startswith(data_dir.rstrip("/") + "/")]
