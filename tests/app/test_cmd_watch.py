"""``pongbot watch``: the simulated rig in real time, one line a second."""

from __future__ import annotations

from app.cli import main
from app.cmd_watch import format_line
from core.telemetry import HitEvent, ImpactRec, LoopStatus, Mode, Telemetry


def test_format_line_shows_what_the_loop_sees():
    tel = Telemetry(seq=3, t_s=10.0, mode=Mode.EKF, focus=True, ball_xyz_robot=(0.1, 1.2, 0.3),
                    impact=ImpactRec(x_m=0.2, z_m=0.05, t_s=10.25), robot_xyz=(0.0, 0.0, 0.2))
    hits = [HitEvent(ball_id=0, t_cross_s=9.0, hit=True, dx_m=0.01, dz_m=-0.02, mode=Mode.EKF),
            HitEvent(ball_id=1, t_cross_s=9.5, hit=False, dx_m=0.3, dz_m=0.0, mode=Mode.EKF,
                     reachable=False)]
    line = format_line(2.0, tel, tel, LoopStatus(t_s=10.0, mode=Mode.EKF, fps=49.5), hits)
    assert "FOCUS" in line and "fps=49.5" in line
    assert "ball=(+0.10, +1.20, +0.30)" in line
    assert "impact=(x +0.20, z +0.05, in +0.25s)" in line
    assert "hits=1/1" in line  # the unreachable ball is not counted
    assert "ROBOT-FAULT" not in line
    faulted = LoopStatus(t_s=10.0, mode=Mode.EKF, fps=49.5, robot_status="fault",
                         robot_fault="HEARTBEAT_LOSS")
    assert "ROBOT-FAULT=HEARTBEAT_LOSS" in format_line(2.0, tel, tel, faulted, hits)
    assert "waiting" in format_line(0.5, None, None, None, [])


def test_watch_runs_for_the_given_seconds_and_parks(capsys):
    assert main(["watch", "--seconds", "2", "--mode", "kalman"]) == 0
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if ln.startswith("t=")]
    assert len(lines) >= 2
    assert "mode=kalman" in out
    assert "robot parked" in out


def test_watch_refuses_bad_seconds(capsys):
    assert main(["watch", "--seconds", "0"]) == 1
    assert "--seconds" in capsys.readouterr().err


def test_watch_refuses_a_rig_file_that_names_real_hardware(tmp_path, capsys):
    """It drives the robot in a prediction mode with no operator: the simulated rig only."""
    from core.config import DEFAULT_CONFIG

    rig = tmp_path / "rig.toml"
    rig.write_text(DEFAULT_CONFIG.read_text().replace('interface = "virtual"',
                                                      'interface = "socketcan"', 1))
    assert main(["--config", str(rig), "watch", "--seconds", "1"]) == 1
    assert "watch runs the simulated rig only" in capsys.readouterr().err


def test_a_negative_seed_is_refused_naming_it(capsys):
    """(numpy refuses one deep in the loop: serve's loop process crashed and restarted.)"""
    import pytest

    for cmd in ("serve", "watch", "train-colour"):
        with pytest.raises(SystemExit) as e:
            main([cmd, "--seed", "-1"])
        assert e.value.code == 2
        assert "--seed" in capsys.readouterr().err
