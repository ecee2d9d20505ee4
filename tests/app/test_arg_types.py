"""app/arg_types.py through the commands: a bad seed or length is argparse's refusal
naming the flag (exit 2), not numpy's or the renderer's message after the work began."""

from __future__ import annotations

import pytest

from app.cli import main


@pytest.mark.parametrize("argv, words", [
    (["sim-tracks", "--n", "1", "--out", "x.csv", "--seed", "-1"],
     "argument --seed: '-1': a seed is a non-negative integer"),
    (["eval", "tracks.csv", "--seed", "-1"],
     "argument --seed: '-1': a seed is a non-negative integer"),
    (["identify", "--seed", "x"], "argument --seed: 'x' is not an integer"),
    (["calibrate", "offset", "--seed", "-3"],
     "argument --seed: '-3': a seed is a non-negative integer"),
    (["calibrate", "image-distance", "--distance", "inf"],
     "argument --distance: 'inf': a length is a positive finite number of metres"),
    (["calibrate", "image-distance", "--length", "-1"],
     "argument --length: '-1': a length is a positive finite number of metres"),
    (["calibrate", "distortion", "--square", "nan"],
     "argument --square: 'nan': a length is a positive finite number of metres"),
])
def test_bad_values_are_refused_naming_the_flag(argv, words, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert words in capsys.readouterr().err
