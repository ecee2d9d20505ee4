"""``pongbot calibrate``: each procedure on simulator-rendered data, refusals, --save."""

import json

import cv2
import numpy as np
import pytest

from app.cli import main


@pytest.mark.parametrize("proc,param", [
    ("image-distance", "image_distance_px"), ("distortion", "kappa"),
    ("optical-axis", "optical_axis_px"), ("table-height", "table_z_m"),
    ("colour", "colour_classifier"), ("offset", "lens_offset_m")])
def test_each_procedure_runs_on_the_simulator(proc, param, capsys):
    assert main(["calibrate", proc, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["parameter"] == param and out["accepted"]


def test_blank_image_refused_with_reason(tmp_path, capsys):
    p = tmp_path / "blank.png"
    cv2.imwrite(str(p), np.full((480, 640, 3), 80, np.uint8))
    assert main(["calibrate", "image-distance", "--image", str(p)]) == 3
    assert "REFUSED" in capsys.readouterr().out


def test_delay_from_an_identification_report(tmp_path, capsys):
    rep = tmp_path / "report.json"
    rep.write_text(json.dumps({"axes": {"x": {"H_camera": {"delay_s": 0.17},
                                              "H_robot": {"delay_s": 0.035}}}}))
    assert main(["calibrate", "delay", "--report", str(rep), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["value"] == pytest.approx(0.135)
    bad = tmp_path / "bad.json"
    for text, why in (("{}", "not an identification report"),
                      ('{"axes": {"x": 1', "not valid JSON"),
                      ('{"axes": {"x": {"H_camera": {"delay_s": "abc"}, '
                       '"H_robot": {"delay_s": 0.03}}}}', "H_camera.delay_s must be a finite")):
        bad.write_text(text)
        capsys.readouterr()
        assert main(["calibrate", "delay", "--report", str(bad)]) == 1
        err = capsys.readouterr().err
        assert str(bad) in err and why in err and "Traceback" not in err


def test_save_stores_a_new_version(tmp_path, capsys):
    assert main(["calibrate", "table-height", "--save", str(tmp_path)]) == 0
    assert "version 1" in capsys.readouterr().out
    from app.calib_store import CalibrationStore
    from core.config import load_config

    store = CalibrationStore(tmp_path, load_config().calibration)
    assert store.active_version == 1
    assert store.active().table_z_m == pytest.approx(-0.15, abs=0.01)
