"""``pongbot sim-tracks`` writes a readable SPEC section 9 file and reports the spread."""

from __future__ import annotations

from app.cli import main
from core.io.tracks import read_tracks


def test_sim_tracks_writes_a_readable_file_and_a_summary(tmp_path, capsys):
    out = tmp_path / "shots.csv"
    assert main(["sim-tracks", "--n", "5", "--seed", "2", "--out", str(out)]) == 0
    tracks = read_tracks(out)
    assert [t.track_id for t in tracks] == [0, 1, 2, 3, 4]
    assert all(t.crossing() is not None for t in tracks)
    text = capsys.readouterr().out
    assert "wrote 5 tracks" in text
    for word in ("kinds:", "launch speed", "spin rev/s", "bounce x", "bounce y",
                 "crossing x", "crossing z", "inside the workspace", "s wall", "physics:"):
        assert word in text
    # the same seed gives the same file
    again = tmp_path / "again.csv"
    assert main(["sim-tracks", "--n", "5", "--seed", "2", "--out", str(again)]) == 0
    assert again.read_text() == out.read_text()


def test_sim_tracks_refuses_bad_arguments(tmp_path, capsys):
    assert main(["sim-tracks", "--n", "0", "--out", str(tmp_path / "x.csv")]) == 1
    assert "--n must be >= 1" in capsys.readouterr().err
    # refused before the tracks are made, naming the flag (as eval's --json)
    assert main(["sim-tracks", "--n", "3", "--out", "/proc/x.csv"]) == 1
    assert "--out /proc/x.csv: cannot be written" in capsys.readouterr().err
    assert main(["sim-tracks", "--n", "3", "--out", str(tmp_path)]) == 1
    assert f"--out {tmp_path}: is a directory" in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists()
    # a missing directory is made, as for eval's --json and --plots
    assert main(["sim-tracks", "--n", "1", "--out", str(tmp_path / "new" / "x.csv")]) == 0
    assert (tmp_path / "new" / "x.csv").is_file()
