"""The wheel is a working install without the checkout: it carries configs/, static/ and
the shipped colour table as data files (``<prefix>/share/pongbot``, found by
``core.config._resource_root``); before, only the packages went in, and every command
failed on ``configs/rig.toml: no such config file``."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_the_wheel_installed_without_the_checkout_runs(tmp_path):
    import shutil

    src = tmp_path / "src"  # a copy: setuptools builds in the source tree (its build/)
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, src / name)
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "calibration", "robot_model",
                                  "settings*.json")
    for name in ("core", "app", "configs", "static", "data"):
        shutil.copytree(ROOT / name, src / name, ignore=skip)
    whl_dir = tmp_path / "whl"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w",
                    str(whl_dir), str(src)], check=True, timeout=600, cwd=tmp_path)
    (whl,) = whl_dir.glob("pongbot-*.whl")
    names = zipfile.ZipFile(whl).namelist()
    for f in ("configs/rig.toml", "configs/robot.dbc", "static/index.html", "static/app.js",
              "data/colour_lut_sim.npz"):
        assert any(n.endswith(f"/data/share/pongbot/{f}") for n in names), f
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True,
                   timeout=120)
    subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"),
                    "install", "-q", "--no-deps", str(whl)], check=True, timeout=300)
    # the dependencies from this environment (its site-packages on PYTHONPATH: its .pth
    # files, the editable install's among them, are not read from there)
    import sysconfig

    env = {**os.environ, "PYTHONPATH": sysconfig.get_paths()["purelib"]}
    work = tmp_path / "elsewhere"
    work.mkdir()
    code = ("import core.config as c, app.api as a; "
            "print(c.REPO_ROOT, c.CONFIG_DIR.is_dir(), a.STATIC_DIR.is_dir())")
    out = subprocess.run([str(venv / "bin" / "python"), "-c", code], env=env, cwd=work,
                         capture_output=True, text=True, timeout=120, check=True).stdout
    assert out.split() == [str(venv / "share" / "pongbot"), "True", "True"]
    r = subprocess.run([str(venv / "bin" / "pongbot"), "sim-tracks", "--n", "2", "--out",
                        str(work / "t.csv")], env=env, cwd=work, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([str(venv / "bin" / "pongbot"), "eval", str(work / "t.csv"), "--mode",
                        "ekf"], env=env, cwd=work, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "ekf" in r.stdout
