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


@pytest.mark.parametrize("argv, words", [
    (["optical-axis", "--before", "nosuch.png"], "give --before and --after together"),
    (["colour", "--ball", "x,y", "--background", "3,4"],
     "--ball / --background are clicks on --image"),
    (["image-distance", "--images", "a.png", "b.png"],
     "image-distance: --images do(es) not go with this procedure"),
    (["table-height", "--report", "r.json"], "--report do(es) not go with"),
])
def test_data_the_procedure_would_not_read_is_refused(tmp_path, capsys, argv, words):
    """Each used to run on the simulator's rendered data, say ACCEPTED and (with --save)
    store the result, the data given never read."""
    store = tmp_path / "store"
    assert main(["calibrate", *argv, "--save", str(store)]) == 1
    assert words in capsys.readouterr().err
    assert not store.exists() or not list(store.rglob("v*.json"))


def test_blank_image_refused_with_reason(tmp_path, capsys):
    p = tmp_path / "blank.png"
    cv2.imwrite(str(p), np.full((480, 640, 3), 80, np.uint8))
    assert main(["calibrate", "image-distance", "--image", str(p)]) == 3
    assert "REFUSED" in capsys.readouterr().out


def _report_axis(d_s=0.105, rob_s=0.035, rms_deg=2.0):
    """One axis of an identification report as the delay procedure reads it."""
    return {"camera_robot_delay_s": d_s, "H_robot": {"delay_s": rob_s},
            "H_camera": {"delay_s": 0.17},  # the rod-pulled fit: not what is used
            "camera_robot_delay_fit": {"delay_s": d_s, "rms_deg": rms_deg,
                                       "band_hz": [0.3, 3.0]}}


def _with_fit(**fit) -> str:
    axis = _report_axis()
    axis["camera_robot_delay_fit"] = {**axis["camera_robot_delay_fit"], **fit}
    return json.dumps({"axes": {"x": axis}})


def test_delay_from_an_identification_report(tmp_path, capsys):
    """The page's figure: the phase slope of H_camera / H_robot over the axes (the first
    axis's second-order fits before); its fit residual and the axes' spread the quality."""
    rep = tmp_path / "report.json"
    rep.write_text(json.dumps({"axes": {"x": _report_axis(0.104), "z": _report_axis(0.106)}}))
    assert main(["calibrate", "delay", "--report", str(rep), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["value"] == pytest.approx(0.105) and out["accepted"]
    assert out["quality"] == pytest.approx(max(0.002, 2.0 / (360 * 3.0)))
    rep.write_text(json.dumps({"axes": {"x": _report_axis(0.10, rms_deg=40.0)}}))
    assert main(["calibrate", "delay", "--report", str(rep), "--json"]) == 3  # refused
    assert "poor quality" in json.loads(capsys.readouterr().out)["reason"]
    bad = tmp_path / "bad.json"
    for text, why in (("{}", "not an identification report"),
                      ('{"axes": {"x": 1', "not valid JSON"),
                      ("[" * 100_000, "not valid JSON (nested too deeply)"),
                      ('{"axes": ' + "1" * 4301 + "}", "not valid JSON (Exceeds the limit"),
                      (json.dumps({"axes": {"x": {**_report_axis(),
                                                  "camera_robot_delay_s": "abc"}}}),
                       "not an identification report"),
                      (json.dumps({"axes": {"x": _report_axis(float("nan"))}}),
                       "no axis with finite delays"),
                      # a band top of 0 divided by zero; a negative one, or a negative
                      # residual, made the quality negative and a bad fit was accepted
                      (_with_fit(band_hz=[0.5, 0]), "band_hz [0.5, 0] must be 0 <= low < high"),
                      (_with_fit(band_hz=[0.5, -3], rms_deg=500.0),
                       "band_hz [0.5, -3] must be 0 <= low < high"),
                      (_with_fit(rms_deg=-40.0), "rms_deg -40 must be >= 0")):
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


def test_table_bounce_from_shots_played_through_the_whole_chain(tmp_path, capsys):
    """150 launcher shots in ekf mode (rendered images, vision, EKF, robot over CAN): the
    EKF's rebounds give the table's bounce; stored, it is the EKF's prior from then on.
    (The simulator's own coefficients only judge the result here. Before the learner took
    the contact time from the rebound, its e read 0.859 here.)"""
    from app.calib_store import CalibrationStore
    from core.config import load_config
    from core.predict.bounce_learning import table_priors

    assert main(["calibrate", "table-bounce", "--shots", "150", "--seed", "2", "--json",
                 "--save", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    res = json.loads(out.splitlines()[0])
    assert res["parameter"] == "table_bounce" and res["accepted"], res
    assert res["details"]["rebounds"] >= 10 and res["details"]["friction_measured"]
    cfg = load_config()
    e, mu = res["value"]
    assert e == pytest.approx(cfg.sim.ball.restitution, abs=0.015)  # ~2 standard errors
    assert mu == pytest.approx(cfg.sim.ball.friction, abs=0.035)  # ~2 standard errors
    # and the literature priors it replaces are farther off (0.90 / 0.20)
    assert abs(mu - cfg.sim.ball.friction) < abs(cfg.predictor.ekf.friction_prior
                                                  - cfg.sim.ball.friction)
    assert "version 1" in out
    stored = CalibrationStore(tmp_path, cfg.calibration).active()
    assert stored.table_bounce == pytest.approx((e, mu))
    cfg.calibration = stored
    assert (table_priors(cfg).restitution_prior, table_priors(cfg).friction_prior) == \
        pytest.approx((e, mu))


def test_table_bounce_from_too_few_shots_is_refused(capsys):
    assert main(["calibrate", "table-bounce", "--shots", "3", "--json"]) == 3
    res = json.loads(capsys.readouterr().out)
    assert not res["accepted"] and "rebound(s) watched this session, 6 needed" in res["reason"]
    assert main(["calibrate", "table-bounce", "--shots", "0"]) == 3
    assert "--shots must be 1..5000" in capsys.readouterr().out


def _real_rig_config(tmp_path):
    from pathlib import Path

    base = (Path(__file__).resolve().parents[2] / "configs" / "rig.toml").read_text()
    text = base.replace('[camera.source]\ntype = "sim"', '[camera.source]\ntype = "opencv"\n'
                        'device = 0', 1)
    assert text != base
    p = tmp_path / "real.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("proc,flags", [
    ("image-distance", "--image"), ("distortion", "--images"),
    ("optical-axis", "--before and --after"), ("table-height", "--tracks"),
    ("colour", "--image"), ("offset", "simulated rig only"),
    ("delay-markers", "POST /api/procedures/delay-markers"),
    ("reference-survey", "POST /api/procedures/reference-survey"),
    ("table-bounce", "store it from the page")])
def test_on_real_hardware_the_simulator_is_never_the_data(tmp_path, capsys, proc, flags):
    """Without captured data a procedure renders the simulator's; on a rig with a real
    camera that would store the simulator's value as this camera's calibration."""
    cfg = _real_rig_config(tmp_path)
    assert main(["--config", str(cfg), "calibrate", proc, "--save", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert flags in err and "Traceback" not in err
    assert not list(tmp_path.glob("calibration/v*.json"))  # nothing stored


def test_on_real_hardware_a_captured_image_is_calibrated(tmp_path, capsys):
    from core.config import load_config
    from core.sim.scene_objects import render_bar

    img = tmp_path / "bar.png"  # stands in for a frame captured on the real camera
    cv2.imwrite(str(img), render_bar(load_config(), 0.6, 0.9, width_m=0.02,
                                     noise_sigma=2.0, seed=0).image)
    cfg = _real_rig_config(tmp_path)
    assert main(["--config", str(cfg), "calibrate", "image-distance", "--image", str(img),
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["accepted"]


def test_delay_from_the_markers_on_the_simulated_rig(capsys):
    """The reference rig's simulated robot sweeps: the delay of its camera path (delivery
    latency + motor lag); the default rig has no markers in its hall: refused, saying so."""
    from core.config import CONFIG_DIR, load_config

    cfg = load_config(CONFIG_DIR / "rig_reference.toml")
    assert main(["--config", str(CONFIG_DIR / "rig_reference.toml"), "calibrate",
                 "delay-markers", "--duration", "8", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["parameter"] == "camera_robot_delay_s" and out["accepted"]
    assert out["value"] == pytest.approx(cfg.camera.latency_s + cfg.robot.motor_lag_s,
                                         abs=0.003)
    assert main(["calibrate", "delay-markers", "--duration", "6"]) == 3
    assert "both markers in view" in capsys.readouterr().out
    assert main(["calibrate", "delay-markers", "--duration", "2"]) == 3
    assert "--duration must be 5..120" in capsys.readouterr().out


def test_the_reference_survey_on_the_simulated_rig(tmp_path, capsys):
    """The reference rig with its markers configured 15-25 cm off: the simulated sweep
    surveys them to where the hall has them."""
    from core.config import CONFIG_DIR, load_config

    text = (CONFIG_DIR / "rig_reference.toml").read_text()
    i = text.index("[reference]")
    text = text[:i] + text[i:].replace(
        "markers_xyz_m = [[-0.55, 4.1042, 0.3511], [0.1499, 4.104, 1.051]]",
        "markers_xyz_m = [[-0.4, 4.3, 0.5], [0.3, 3.9, 0.9]]", 1)
    p = tmp_path / "rough.toml"
    p.write_text(text)
    assert load_config(p).reference.markers_xyz_m[0] == (-0.4, 4.3, 0.5)
    assert main(["--config", str(p), "calibrate", "reference-survey", "--duration", "10",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["parameter"] == "reference.markers_xyz_m" and out["accepted"]
    # where the hall has them, in the product's frame: through its lens-offset calibration
    cfg = load_config(p)
    believed = np.subtract(cfg.calibration.lens_offset_m, cfg.camera.lens_offset_m)
    np.testing.assert_allclose(out["value"], np.add(cfg.sim.reference.markers_xyz_m, believed),
                               atol=0.003)


def test_colour_out_writes_the_table_the_clicks_trained(tmp_path, capsys):
    from core.config import load_config
    from core.vision.classify import load_classifier

    out = tmp_path / "clicks.npz"
    assert main(["calibrate", "colour", "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["accepted"] and res["details"]["written_to"] == str(out)
    lut = load_classifier(out)
    assert lut.meta["edge_coverage"] == 0.5 and len(lut.meta["ball_colour_dir"]) == 3
    # it finds the ball of another rendered frame of the same hall
    from core.sim.camera import CameraRenderer

    img, truth = CameraRenderer(load_config(), 0).render(
        np.array([-0.2, 1.8, 0.4]), np.array([0.1, 0.0, 0.3]), 0.7)
    rows, cols = np.nonzero(lut.classify(img))
    c, r = truth.centre_px
    assert len(rows) > 100 and abs(np.median(cols) - c) < 2 and abs(np.median(rows) - r) < 2
    assert main(["calibrate", "offset", "--out", str(tmp_path / "x.npz")]) == 1
    assert "--out do(es) not go with this procedure" in capsys.readouterr().err


@pytest.mark.parametrize("proc", ["delay", "colour", "delay-markers", "reference-survey"])
def test_save_is_refused_before_a_procedure_whose_result_is_not_stored(proc, tmp_path, capsys):
    """It ran, said '(not saved ...)' and exited 0 (colour threw its table away)."""
    assert main(["calibrate", proc, "--save", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert f"--save: {proc}'s result is not a calibration field" in err
    assert not any(tmp_path.iterdir())
