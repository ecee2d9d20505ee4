"""``pongbot``: the top-level help, unknown commands, every sub-command's help."""

from __future__ import annotations

import pytest

from app.cli import COMMANDS, main


def test_help_exits_0_and_lists_every_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in COMMANDS)
    assert "``" not in out  # no reST markup from a docstring


def test_nothing_or_an_unknown_command(capsys):
    assert main([]) == 2
    with pytest.raises(SystemExit) as ex:
        main(["foo"])
    assert ex.value.code == 2
    assert "invalid choice: 'foo'" in capsys.readouterr().err


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_has_help_with_its_defaults(name, capsys):
    with pytest.raises(SystemExit) as ex:
        main([name, "--help"])
    assert ex.value.code == 0
    out = capsys.readouterr().out
    assert f"usage: pongbot {name}" in out and COMMANDS[name][1] in out
    assert "(default: None)" not in out and "(default: False)" not in out
