"""``pongbot eval``: bad track files refused with line and reason; a small run's outputs."""

from __future__ import annotations

import json

import numpy as np

from app.cli import main
from core.config import load_config
from core.io.tracks import write_tracks
from core.sim.launcher import Launcher


def test_malformed_track_file_names_the_line(tmp_path, capsys):
    p = tmp_path / "bad.csv"
    rows = ["track_id,t,x,y,z"] + [f"0,{i * 0.005:.3f},0.0,{2 - i * 0.03:.3f},0.1"
                                   for i in range(20)]
    rows[3] = "0,0.010,0.0,abc,0.1"
    p.write_text("\n".join(rows) + "\n")
    assert main(["eval", str(p), "--mode", "ekf", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "bad.csv:4:" in err and "abc" in err


def test_empty_track_file_says_so(tmp_path, capsys):
    p = tmp_path / "empty.csv"
    p.write_text("")
    assert main(["eval", str(p), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "empty.csv" in err and "empty" in err.lower()


def test_small_run_prints_summary_and_writes_json_and_plots(tmp_path, capsys):
    cfg = load_config()
    tracks = Launcher(cfg, 5).tracks(2)
    p = tmp_path / "two.csv"
    write_tracks(p, tracks)
    out_json = tmp_path / "res.json"
    plots = tmp_path / "plots"
    rc = main(["eval", str(p), "--mode", "ekf", "--seed", "3", "--json", str(out_json),
               "--plots", str(plots), "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "oracle" in text and "ekf" in text and "sim/wall" in text
    data = json.loads(out_json.read_text())
    s = data["summary"]
    assert s["tracks"] == 2 and s["session_shots"] == 25  # the default: booth-like sessions
    assert set(s["modes"]) == {"ekf"}
    assert 0.0 <= s["modes"]["ekf"]["rate"] <= 1.0
    assert len(data["tracks"]["ekf"]) == 2
    assert np.isfinite(s["modes"]["ekf"]["speed_x"])
    assert (plots / "prediction_error_vs_time.png").stat().st_size > 1000


def test_the_session_length_is_an_option_and_a_bad_one_is_refused(tmp_path, capsys):
    cfg = load_config()
    p = tmp_path / "two.csv"
    write_tracks(p, Launcher(cfg, 5).tracks(2))
    assert main(["eval", str(p), "--mode", "ekf", "--quiet", "--session", "0"]) == 1
    assert "--session must be at least 1" in capsys.readouterr().err
    out_json = tmp_path / "res.json"
    assert main(["eval", str(p), "--mode", "ekf", "--quiet", "--session", "1",
                 "--json", str(out_json)]) == 0
    cap = capsys.readouterr()
    assert "sessions of 1 shot(s)" in cap.err and "sessions of 1 shot(s) (--session)" in cap.out
    data = json.loads(out_json.read_text())
    assert data["summary"]["session_shots"] == 1
    assert data["summary"]["modes"]["ekf"]["bounce_learned"]["sessions"] == 2
    assert [t["bounce_start"][2] for t in data["tracks"]["ekf"]] == [0, 0]


def test_an_unwritable_json_output_is_refused_before_the_run(tmp_path, capsys):
    """Found out before the tracks are run, not after (the results would be lost)."""
    cfg = load_config()
    p = tmp_path / "one.csv"
    write_tracks(p, Launcher(cfg, 5).tracks(1))
    for out in (tmp_path, "/proc/pongbot-nope/res.json"):
        assert main(["eval", str(p), "--mode", "ekf", "--quiet", "--json", str(out)]) == 1
        err = capsys.readouterr().err
        assert "--json" in err and str(out) in err
        assert "eval: 1 track(s)" not in err                  # nothing was run
    out = tmp_path / "new" / "dir" / "res.json"               # a missing directory is made
    assert main(["eval", str(p), "--mode", "ekf", "--quiet", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["summary"]["tracks"] == 1


def test_a_rig_the_chain_cannot_run_on_is_refused_before_the_run(tmp_path, capsys):
    """A missing classifier, a bad DBC file, an unknown CAN interface: every track used to
    be 'reported as failed' and eval said 0 with the figures of nothing; an existing
    --json was overwritten with them."""
    p = tmp_path / "one.csv"
    write_tracks(p, Launcher(load_config(), 5).tracks(1))
    (tmp_path / "bad.dbc").write_text("garbage\n")
    res = tmp_path / "res.json"
    res.write_text("kept")
    for toml, words in [('[vision]\nclassifier_path = "nosuch.npz"\n', "no such classifier"),
                        (f'[can]\ndbc_path = "{tmp_path / "bad.dbc"}"\n', "not a valid DBC"),
                        ('[can]\ninterface = "bogus"\n', "Unknown interface type")]:
        cfg = tmp_path / "rig.toml"
        cfg.write_text(toml)
        assert main(["--config", str(cfg), "eval", str(p), "--mode", "ekf", "--quiet",
                     "--json", str(res)]) == 1
        err = capsys.readouterr().err
        assert words in err and "Traceback" not in err and "reported as failed" not in err
        assert "not properly shut down" not in err
        assert res.read_text() == "kept"
