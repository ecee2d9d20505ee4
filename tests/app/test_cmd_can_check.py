"""``pongbot can-check`` against the simulated robot on the virtual bus."""

from __future__ import annotations

import re
import uuid

from app.cli import main


def channel() -> str:
    return f"check-{uuid.uuid4().hex[:8]}"


def test_finds_the_simulated_robot(capsys):
    rc = main(["can-check", "--duration", "0.5", "--channel", channel()])
    out = capsys.readouterr().out
    assert rc == 0, out
    # IDLE normally; a loaded machine can stall the heartbeat > 100 ms -> HEARTBEAT_LOSS
    assert re.search(r"state=(IDLE fault=NONE|FAULT fault=HEARTBEAT_LOSS)", out), out
    rate = float(re.search(r"feedback: \d+ frames, ([\d.]+) Hz", out).group(1))
    assert 20 < rate < 120                     # 71.4 Hz nominal; generous for a busy box
    assert "bad=none" in out and "robot heartbeat: counter=" in out


def test_nothing_answers_is_an_error(capsys):
    rc = main(["can-check", "--no-sim", "--duration", "0.2", "--channel", channel()])
    assert rc == 1
    assert "FAIL: no robot feedback" in capsys.readouterr().out


def test_bus_that_cannot_open(capsys):
    rc = main(["can-check", "--interface", "no-such-bus", "--duration", "0.1"])
    assert rc == 2
    assert "cannot open CAN bus interface='no-such-bus'" in capsys.readouterr().out


def test_bad_duration_is_refused(capsys):
    assert main(["can-check", "--duration", "0", "--channel", channel()]) == 1
    assert "--duration must be positive" in capsys.readouterr().err
