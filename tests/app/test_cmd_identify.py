"""``pongbot identify``: a short run writes the report, the summary and the Bode PNGs."""

import json

from app.cli import main


def test_identify_writes_report_summary_and_plots(tmp_path, capsys):
    out = tmp_path / "ident"
    rc = main(["identify", "--duration", "25", "--axes", "x", "--plain-background",
               "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "H_robot" in text and "rod resonance" in text
    rep = json.loads((out / "report.json").read_text())
    assert rep["experiment"]["samples"] == 25 * 50
    assert 0.02 < rep["axes"]["x"]["H_robot"]["delay_s"] < 0.06
    # offered to the predictor / robot model (the seed: 7 camera intervals)
    assert rep["proposals"]["predictor.camera_robot_delay_intervals"] == 7
    assert 1.2 < rep["proposals"]["robot_model.plant_wn_hz"] < 1.8
    assert "proposed config" in text
    assert (out / "summary.txt").read_text().startswith("White-noise identification")
    for name in ("S", "H_tot", "H_robot", "H_camera"):
        png = out / f"bode_x_{name}.png"
        assert png.stat().st_size > 10_000
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_axes_refused(tmp_path, capsys):
    import pytest

    with pytest.raises(SystemExit) as e:  # argparse's choices: exit 2, naming the option
        main(["identify", "--duration", "25", "--axes", "y", "--out", str(tmp_path)])
    assert e.value.code == 2
    assert "--axes" in capsys.readouterr().err


def test_what_would_lose_the_recording_is_refused_before_the_experiment(tmp_path, capsys):
    """A too short run or an unwritable --out used to be found after the simulation."""
    assert main(["identify", "--duration", "5", "--axes", "x", "--out", str(tmp_path)]) == 1
    assert "--duration 5 s is shorter than one 1024-sample window (20.5 s at 50 Hz)" in \
        capsys.readouterr().err
    assert main(["identify", "--duration", "25", "--axes", "x", "--out", "/proc/x"]) == 1
    assert "--out /proc/x/report.json: cannot be written" in capsys.readouterr().err
    (tmp_path / "file").write_text("keep")
    assert main(["identify", "--duration", "25", "--axes", "x",
                 "--out", str(tmp_path / "file")]) == 1
    assert "exists and is not a directory" in capsys.readouterr().err
    assert (tmp_path / "file").read_text() == "keep"


def test_identify_on_real_hardware_is_refused(tmp_path, capsys):
    from pathlib import Path

    base = (Path(__file__).resolve().parents[2] / "configs" / "rig.toml").read_text()
    cfg = tmp_path / "real.toml"
    cfg.write_text(base.replace('interface = "virtual"', 'interface = "socketcan"', 1))
    assert cfg.read_text() != base
    assert main(["--config", str(cfg), "identify", "--duration", "25",
                 "--out", str(tmp_path / "ident")]) == 1
    err = capsys.readouterr().err
    assert "simulated rig only" in err and "socketcan" in err
    assert not (tmp_path / "ident").exists()


def test_the_noise_and_the_axes_are_checked_before_the_experiment(capsys):
    """(--noise 5, a 5 m sigma, ran and proposed a 225 ms delay; --axes zz ran too.)"""
    import pytest

    for args, why in ((["--noise", "5"], "0 < sigma <= 0.1 m"), (["--noise", "nan"], "sigma"),
                      (["--axes", "zz"], "invalid choice: 'zz'")):
        with pytest.raises(SystemExit) as e:
            main(["identify", "--duration", "25", *args])
        assert e.value.code == 2
        assert why in capsys.readouterr().err
