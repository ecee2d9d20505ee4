"""app/supervisor.py with a real spawned loop process (runtime test double): commands and
refusals, restart after a crash with the e-stop re-applied, back-off, clean stop."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from app_helpers import FAKE_RUNTIME, fifo_allowed, proc_stat, wait_for

from app.supervisor import CommandRefused, LoopUnavailable, Supervisor
from core.config import load_config
from core.telemetry import Mode, ResetFault

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def sup():
    s = Supervisor(load_config(), runtime_path=FAKE_RUNTIME)
    s.start()
    wait_for(lambda: s.latest_telemetry is not None)
    yield s
    s.close()


def test_commands_reach_the_loop_and_refusals_come_back(sup):
    sup.set_mode(Mode.POLY)
    wait_for(lambda: sup.latest_telemetry.mode == Mode.POLY, 5)
    assert sup.estop() is True
    with pytest.raises(CommandRefused, match="reset the fault"):
        sup.set_mode(Mode.KALMAN)
    assert sup.mode == Mode.IDLE
    sup.reset_fault()
    sup.set_mode(Mode.KALMAN)


def test_the_status_says_what_priority_the_loop_got(sup):
    """nice -10 and (kernel session groups) its own session's group at -10 when allowed;
    the process.nice / process.group_nice the operator sees are read from the kernel."""
    from app.priority import autogroup_active, priority_of

    proc = sup.status()["process"]
    got = priority_of(proc["pid"])
    assert (proc["nice"], proc["group_nice"], proc["rt_priority"]) == \
        (got.nice, got.group_nice, got.rt_priority)
    assert proc["rt_priority"] is None  # SCHED_FIFO only when asked (rt_priority)
    if os.geteuid() == 0:
        assert proc["nice"] == os.getpriority(os.PRIO_PROCESS, 0) - 10
        assert proc["group_nice"] == (-10 if autogroup_active() else None)
        if autogroup_active():  # a session of its own, away from the web side's
            assert os.getsid(proc["pid"]) == proc["pid"] != os.getsid(0)


def test_the_tick_thread_runs_real_time_when_asked():
    """``rt_priority``: the loop process's main thread (the tick) under SCHED_FIFO where
    allowed; the status says what it got."""
    from app.priority import priority_of

    s = Supervisor(load_config(), runtime_path=FAKE_RUNTIME, rt_priority=10)
    s.start()
    try:
        wait_for(lambda: s.latest_telemetry is not None)
        proc = s.status()["process"]
        assert proc["rt_priority"] == priority_of(proc["pid"]).rt_priority
        assert proc["rt_priority"] == (10 if fifo_allowed() else None)
    finally:
        s.close()


def test_crash_restarts_with_the_estop_reapplied(sup):
    sup.estop()
    pid = sup.status()["process"]["pid"]
    os.kill(pid, signal.SIGKILL)
    wait_for(lambda: sup.state == "restarting", 5)
    with pytest.raises(LoopUnavailable):
        sup.set_mode(Mode.KALMAN)
    assert "-9" in sup.last_exit
    wait_for(lambda: sup.state == "running" and sup.restarts == 1, 20)
    assert sup.status()["process"]["pid"] != pid
    # the "restarting in ..." banner ends with the restart; the exit stays on record
    assert sup.last_fault is None and "-9" in sup.status()["process"]["last_exit"]
    wait_for(lambda: sup.latest_status is not None and "estop" in sup.latest_status.faults, 10)
    with pytest.raises(CommandRefused):
        sup.set_mode(Mode.KALMAN)  # still e-stopped after the restart


def test_a_loop_that_keeps_crashing_backs_off(monkeypatch):
    monkeypatch.setenv("FAKE_RUNTIME_CRASH_ON_START", "1")
    s = Supervisor(load_config(), runtime_path=FAKE_RUNTIME)
    s.start()
    try:
        wait_for(lambda: s.restarts >= 2, 30)
        assert s.state in ("restarting", "starting")
        assert "code 1" in s.last_exit
        assert "the robot's watchdog has stopped it" in s.last_fault
        # the operator sees why: the loop's own error travels with the restart message
        wait_for(lambda: "configured to crash" in (s.last_fault or ""), 30)
        assert s.next_backoff_s >= 2.0  # 0.5 s, 1 s, 2 s, ...
        assert s.status()["process"]["alive"] in (True, False)
    finally:
        s.close()
    assert s.state == "stopped"


def test_stop_ends_the_process_cleanly():
    s = Supervisor(load_config(), runtime_path=FAKE_RUNTIME)
    s.start()
    wait_for(lambda: s.latest_telemetry is not None)
    proc = s._proc
    s.close()
    assert not proc.is_alive() and proc.exitcode == 0
    with pytest.raises(LoopUnavailable):
        s.set_mode(Mode.IDLE)


def test_sigterm_to_the_loop_stops_it_cleanly_and_it_is_restarted(sup):
    pid = sup.status()["process"]["pid"]
    os.kill(pid, signal.SIGTERM)  # e.g. a process-group kill: the loop parks and exits 0
    wait_for(lambda: sup.last_exit is not None, 10)
    assert sup.last_exit == "loop process exited with code 0"
    wait_for(lambda: sup.state == "running" and sup.restarts == 1, 20)


def test_hit_stats_summarise_while_the_reader_adds():
    """The reader thread adds hit events while request handlers and the page's status task
    summarise: iterating the deque during an append raised "deque mutated during
    iteration" (it ended the status feed after 42 minutes of a soak)."""
    import threading

    from app.supervisor import HitStats
    from core.telemetry import HitEvent, Mode

    stats = HitStats()
    ev = HitEvent(ball_id=1, t_cross_s=1.0, hit=True, dx_m=0.01, dz_m=0.02,
                  hit_timing_error_s=None, reachable=True, mode=Mode.EKF)
    stop = threading.Event()

    def reader():
        while not stop.is_set():
            stats.add(ev)

    t = threading.Thread(target=reader)
    t.start()
    try:
        for _ in range(20000):
            s = stats.summary()
            assert s["hits"] <= s["reachable"] <= s["balls"]
    finally:
        stop.set()
        t.join()
    assert stats.summary()["balls"] == stats.balls > 0


def test_hit_rates_are_per_mode_and_the_headline_is_the_mode_played_last():
    """A booth review: the page's rate mixed every mode (idle's parked robot included) into
    one figure and never reset (ekf 14 of 32 and idle 0 of 5 showed as 14 of 37)."""
    from app.supervisor import HitStats
    from core.telemetry import HitEvent, Mode

    def ev(mode, hit, reachable=True):
        return HitEvent(ball_id=1, t_cross_s=1.0, hit=hit, dx_m=0.0, dz_m=0.0,
                        hit_timing_error_s=None, reachable=reachable, mode=mode)

    stats = HitStats(window=2)
    assert stats.summary()["mode"] is None and stats.summary()["hit_rate"] is None
    for e in (ev(Mode.KALMAN, False), ev(Mode.EKF, True), ev(Mode.EKF, False),
              ev(Mode.EKF, True), ev(Mode.EKF, True, reachable=False),
              ev(Mode.IDLE, False), ev(Mode.IDLE, False)):
        stats.add(e)
    s = stats.summary()
    assert s["balls"] == 7 and s["mode"] == "ekf"  # idle is not "played"
    assert (s["hits"], s["reachable"]) == (2, 3) and s["hit_rate"] == pytest.approx(2 / 3)
    assert s["hit_rate_window"] == pytest.approx(0.5)  # its last 2 reachable: miss, hit
    assert s["by_mode"]["kalman"] == {"balls": 1, "reachable": 1, "hits": 0, "hit_rate": 0.0,
                                      "hit_rate_window": 0.0}
    assert s["by_mode"]["idle"]["reachable"] == 2 and s["by_mode"]["idle"]["hits"] == 0
    stats.add(ev(Mode.KALMAN, True))
    s = stats.summary()
    assert s["mode"] == "kalman" and (s["hits"], s["reachable"]) == (1, 2)


_ORPHANING_PARENT = """
import sys, time
from app.supervisor import Supervisor
from core.config import load_config
s = Supervisor(load_config(), runtime_path=sys.argv[1])
s.start()
while s.latest_telemetry is None:
    time.sleep(0.05)
print(s.status()["process"]["pid"], flush=True)
time.sleep(600)
"""


def _gone(pid: int) -> bool:
    return proc_stat(pid) is None


def test_a_loop_whose_supervisor_was_killed_stops_by_itself():
    """The loop has a session of its own (``app.priority``), so a kill of the web side's
    process group does not reach it: it stops when its supervisor's pipe closes."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests/app")])}
    parent = subprocess.Popen([sys.executable, "-c", _ORPHANING_PARENT, FAKE_RUNTIME],
                              stdout=subprocess.PIPE, text=True, cwd=ROOT, env=env,
                              start_new_session=True)
    try:
        loop_pid = int(parent.stdout.readline())
        assert not _gone(loop_pid)
        os.killpg(parent.pid, signal.SIGKILL)  # the web side's whole process group
        parent.wait()
        wait_for(lambda: _gone(loop_pid), 20)
    finally:
        parent.kill()
        parent.wait()


def test_a_change_the_loop_took_but_cannot_start_with_is_reverted_at_the_restart(
        monkeypatch):
    """A setting the running loop takes can stop a fresh one at start (the real one builds
    the simulated world and launcher there: a ball radius of 5 cm, "the launcher found 0
    of 4 shots"): every restart failed the same way, and the API's changes were refused
    while it did. The double crashes at start on robot.plant_wn_hz = 7.25."""
    monkeypatch.setenv("FAKE_RUNTIME_CRASH_IF_WN_HZ", "7.25")
    good = load_config()
    kept = []
    s = Supervisor(good, runtime_path=FAKE_RUNTIME, keep_config=kept.append)
    s.start()
    try:
        wait_for(lambda: s.state == "running", 20)
        bad = good.model_copy(deep=True)
        bad.robot.plant_wn_hz = 7.25
        s.apply_config(bad)  # the running double takes it
        assert kept[-1] == bad
        os.kill(s.status()["process"]["pid"], signal.SIGKILL)
        # the restart with the bad one fails at start, and the retry; the one after runs
        # the good one
        reverted = wait_for(lambda: s.status()["process"]["config_reverted"], 30)
        assert s.restarts == 3 and s.state == "running"
        assert reverted.endswith(
            "it did not start with the configuration applied last: restarted with the one "
            "it ran before, kept instead")
        assert kept[-1] == good and s._cfg == good
        s.set_mode(Mode.KALMAN)  # the API works again
    finally:
        s.close()


def test_a_revert_keeps_the_calibration_that_is_active(monkeypatch):
    """The settings go back, the calibration the stores call active stays: the loop is not
    put back on an older camera calibration behind the operator's back."""
    monkeypatch.setenv("FAKE_RUNTIME_CRASH_IF_WN_HZ", "7.25")
    good = load_config()
    s = Supervisor(good, runtime_path=FAKE_RUNTIME, keep_config=lambda c: None)
    s.start()
    try:
        wait_for(lambda: s.state == "running", 20)
        new = good.model_copy(deep=True)
        new.calibration.version, new.calibration.image_distance_px = 1, 900.0
        new.robot.plant_wn_hz = 7.25
        s.apply_config(new)
        os.kill(s.status()["process"]["pid"], signal.SIGKILL)
        wait_for(lambda: s.status()["process"]["config_reverted"], 30)
        assert s._cfg.calibration == new.calibration
        assert s._cfg.robot == good.robot
        assert s._cfg.model_copy(update={"calibration": good.calibration}) == good
    finally:
        s.close()


def test_a_start_that_fails_for_the_hardware_does_not_revert_anything(monkeypatch, tmp_path):
    """The CAN adapter is not up for a while (every start fails, whatever the
    configuration): after the retry the earlier settings are tried once, fail too, and the
    ones applied last are put back; once the adapter is up they run, nothing set aside."""
    down = tmp_path / "can0-down"
    monkeypatch.setenv("FAKE_RUNTIME_CRASH_WHILE_FILE", str(down))
    rig = load_config()
    kept, asides = [], []
    s = Supervisor(rig, runtime_path=FAKE_RUNTIME, keep_config=kept.append, fallback_cfg=rig,
                   set_aside_kept=lambda: asides.append(1) or "aside")
    s.start()
    try:
        wait_for(lambda: s.state == "running", 20)
        mine = rig.model_copy(deep=True)
        mine.tracer.min_fill = 0.5
        s.apply_config(mine)
        down.write_text("")
        os.kill(s.status()["process"]["pid"], signal.SIGKILL)
        wait_for(lambda: "did not start either" in (s.last_fault or ""), 30,
                 why=lambda: s.last_fault)
        assert s._cfg == mine
        down.unlink()
        wait_for(lambda: s.state == "running", 30)
        assert s._cfg == mine and kept[-1] == mine
        assert s.status()["process"]["config_reverted"] is None and asides == []
    finally:
        s.close()


def test_kept_settings_that_do_not_start_are_set_aside_for_the_rig_files(monkeypatch):
    monkeypatch.setenv("FAKE_RUNTIME_CRASH_IF_WN_HZ", "7.25")
    rig = load_config()
    bad = rig.model_copy(deep=True)
    bad.robot.plant_wn_hz = 7.25
    asides = []
    s = Supervisor(bad, runtime_path=FAKE_RUNTIME, fallback_cfg=rig,
                   set_aside_kept=lambda: asides.append(1) or "those changes are in X")
    s.start()
    try:
        wait_for(lambda: s.status()["process"]["config_reverted"], 30)
        assert s.restarts == 2 and s.state == "running"
        assert asides == [1] and s._cfg == rig
        assert s.status()["process"]["config_reverted"].endswith(
            "it did not start with the kept settings: restarted from the rig file's (those "
            "changes are in X)")
    finally:
        s.close()


def _loop_estopped(s: Supervisor) -> bool:
    st = s.latest_status
    return st is not None and st.robot_status == "estop"


def test_an_estop_pressed_while_a_fault_reset_is_on_its_way_stays(monkeypatch):
    """Reset from one page, e-stop from another 50 ms later; the loop takes the reset
    first (it is slow to answer) and then the e-stop. The e-stop stays latched, and the
    loop stays e-stopped (it was cleared by the reset's late reply)."""
    import threading
    import time

    monkeypatch.setenv("FAKE_RUNTIME_RESET_S", "0.3")
    s = Supervisor(load_config(), runtime_path=FAKE_RUNTIME)
    s.start()
    try:
        wait_for(lambda: s.state == "running", 20)
        sending, command = threading.Event(), s.command

        def command_told(cmd, *args, **kwargs):  # the reset is on its way from here on
            if isinstance(cmd, ResetFault):
                sending.set()
            return command(cmd, *args, **kwargs)

        s.command = command_told
        reset = threading.Thread(target=s.reset_fault, daemon=True)
        reset.start()
        assert sending.wait(10)
        time.sleep(0.05)  # (in the pipe: the loop answers it 0.3 s later)
        assert s.estop() is True
        reset.join()
        assert s.estop_latched
        wait_for(lambda: _loop_estopped(s), 10, why=lambda: s.latest_status)
        with pytest.raises(CommandRefused):
            s.set_mode(Mode.TRACKING)
    finally:
        s.close()


def test_an_estop_pressed_while_the_loop_is_being_spawned_reaches_it(monkeypatch):
    """The operator presses the e-stop just after a loop process has been started and
    before the supervisor has taken it as its own (``estop`` finds no loop to tell)."""
    from multiprocessing.process import BaseProcess

    s = Supervisor(load_config(), runtime_path=FAKE_RUNTIME)
    pressed = []
    start = BaseProcess.start

    def start_and_press(proc):
        start(proc)
        if not pressed:
            pressed.append(s.estop())

    monkeypatch.setattr(BaseProcess, "start", start_and_press)
    s.start()
    try:
        assert pressed == [False]  # no loop to confirm it yet
        wait_for(lambda: _loop_estopped(s), 20, why=lambda: s.latest_status)
        with pytest.raises(CommandRefused):
            s.set_mode(Mode.TRACKING)
    finally:
        s.close()


def test_a_fault_reset_leaves_the_warning_that_settings_are_not_kept():
    from app.supervisor import KEEP_FAULT

    def full_disk(_cfg):
        raise OSError(28, "No space left on device")

    cfg = load_config()
    s = Supervisor(cfg, runtime_path=FAKE_RUNTIME, keep_config=full_disk)
    s.start()
    try:
        wait_for(lambda: s.state == "running", 20)
        s.set_tracer({**cfg.tracer.model_dump(), "min_fill": 0.5})
        assert s.last_fault.startswith(KEEP_FAULT)
        s.estop()
        s.reset_fault()
        assert not s.estop_latched
        assert s.last_fault.startswith(KEEP_FAULT)  # still not kept
    finally:
        s.close()


def test_a_dead_loops_last_reports_are_not_shown_as_current(monkeypatch):
    s = Supervisor(load_config(), runtime_path=FAKE_RUNTIME)
    s.start()
    try:
        wait_for(lambda: s.latest_status is not None and s.latest_telemetry_json, 20)
        monkeypatch.setenv("FAKE_RUNTIME_CRASH_ON_START", "1")  # the restarts fail
        os.kill(s.status()["process"]["pid"], signal.SIGKILL)
        wait_for(lambda: s.state == "restarting", 10)
        assert s.status()["loop"] is None
        assert s.latest_telemetry is None and s.latest_telemetry_json is None
    finally:
        s.close()
