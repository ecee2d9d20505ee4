"""``pongbot can-check`` against the simulated robot on the virtual bus."""

from __future__ import annotations

import json
import re
import threading
import time
import uuid

import can
import pytest

from app.cli import main
from app.cmd_can_check import (
    Observation,
    bus_line,
    problems,
    socketcan_details,
    socketcan_report,
)
from core.config import CanConfig, RigConfig
from core.io.can_link import open_bus
from core.io.can_protocol import FaultCode as FC
from core.io.can_protocol import (
    FeedbackFrame,
    HostHeartbeatFrame,
    NodeState,
    ResetResult,
    RobotHeartbeatFrame,
    StatusFrame,
    load_protocol,
)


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
    assert "FAIL: cannot open CAN bus no-such-bus/pongbot: " in capsys.readouterr().out


def test_a_missing_driver_is_exit_2_not_a_traceback(capsys, monkeypatch):
    """python-can's kvaser bus without Kvaser's canlib raises NameError from its
    constructor: it was a traceback and exit 1 ("nothing answers")."""
    import can

    def kvaser_without_canlib(**_kw):
        raise NameError("name 'canGetNumberOfChannels' is not defined")

    monkeypatch.setattr(can, "Bus", kvaser_without_canlib)
    rc = main(["can-check", "--interface", "kvaser", "--channel", "0", "--duration", "0.1"])
    out = capsys.readouterr().out
    assert rc == 2, out
    assert ("FAIL: cannot open CAN bus kvaser/0: NameError: name 'canGetNumberOfChannels' "
            "is not defined (the adapter's driver library") in out


def test_bad_duration_is_refused(capsys):
    assert main(["can-check", "--duration", "0", "--channel", channel()]) == 1
    assert "--duration must be positive" in capsys.readouterr().err


# ------------------------------------------------------------------ a robot off the protocol
class Firmware(threading.Thread):
    """A hand-made robot on the virtual bus: FEEDBACK every ``cycle_s`` (stamped with its
    cycle's time, the missed ones caught up: a busy test host does not change the robot's
    rate), STATUS and (``heartbeat``) ROBOT_HEARTBEAT echoing ours every 5 cycles."""

    def __init__(self, channel: str, cycle_s: float, heartbeat: bool = True,
                 error_frames: int = 0) -> None:
        super().__init__(daemon=True)
        cfg = RigConfig()
        cfg.can.channel = channel
        self.bus = open_bus(cfg.can)
        self.cycle_s, self.heartbeat, self.error_frames = cycle_s, heartbeat, error_frames
        self.proto = load_protocol()
        self.stop = threading.Event()

    def run(self) -> None:
        t0, k, echo = time.monotonic(), 0, 0
        while not self.stop.is_set():
            while (m := self.bus.recv(0.0)) is not None:
                p = self.proto.decode(m)
                if isinstance(p, HostHeartbeatFrame):
                    echo = p.counter
            while t0 + k * self.cycle_s <= time.monotonic():
                t, k = t0 + k * self.cycle_s, k + 1
                if self.error_frames:      # a robot that is not there: nobody acknowledges
                    self.bus.send(can.Message(arbitration_id=self.error_frames, data=bytes(8),
                                              is_error_frame=True, timestamp=t))
                    continue
                self.bus.send(self.proto.encode(FeedbackFrame(0.0, 0.0, 0.2, k & 0xFF, False),
                                                timestamp=t))
                if k % 5 == 0:
                    self.bus.send(self.proto.encode(StatusFrame(
                        NodeState.IDLE, False, False, FC.NONE, ResetResult.NONE, 0),
                        timestamp=t))
                    if self.heartbeat:
                        self.bus.send(self.proto.encode(RobotHeartbeatFrame(k & 0xFF, echo),
                                                        timestamp=t))
            self.stop.wait(0.003)
        self.bus.shutdown()

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.join(2.0)


def test_a_robot_at_the_wrong_rate_without_heartbeat_fails(capsys):
    """18.9 Hz instead of 1 / 14 ms and no ROBOT_HEARTBEAT passed with exit 0."""
    ch = channel()
    with Firmware(ch, cycle_s=0.053, heartbeat=False):
        rc = main(["can-check", "--no-sim", "--duration", "0.7", "--channel", ch])
    out = capsys.readouterr().out
    assert rc == 1, out
    rate = float(re.search(r"FAIL: feedback at ([\d.]+) Hz, expected 71.4 Hz \+-20%", out)
                 .group(1))
    assert 15 < rate < 23
    assert "FAIL: no ROBOT_HEARTBEAT frame in" in out
    assert "FAIL: no STATUS frame" not in out


def test_a_robot_by_the_protocol_passes(capsys):
    ch = channel()
    with Firmware(ch, cycle_s=0.014):
        rc = main(["can-check", "--no-sim", "--duration", "0.7", "--channel", ch])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "FAIL" not in out and "robot heartbeat: counter=" in out


def test_nobody_acknowledges_is_said_in_words(capsys):
    ch = channel()
    with Firmware(ch, cycle_s=0.01, error_frames=0x20):      # CAN_ERR_ACK, no robot
        rc = main(["can-check", "--no-sim", "--duration", "0.3", "--channel", ch])
    out = capsys.readouterr().out
    assert rc == 1, out
    assert "FAIL: no robot feedback" in out and "'error_ack': " in out
    assert re.search(r"\d+ x error_ack: CAN error frame: no acknowledgement: robot off, "
                     r"wrong bitrate or missing termination", out), out


def _obs(**kw) -> Observation:
    base = dict(cycle_s=0.014, heartbeat_period_s=0.02, fb_frames=70, fb_span_s=0.98,
                status_frames=14, robot_heartbeats=14, robot_hb=RobotHeartbeatFrame(70, 48),
                hb_sent=50, listen_s=1.0)
    base.update(kw)
    return Observation(**base)


@pytest.mark.parametrize(("kw", "fail"), [
    ({}, None),                                                        # 71.4 Hz, all there
    ({"fb_frames": 56}, None),                                         # 57 Hz: -20 %
    ({"fb_frames": 19, "fb_span_s": 1.0}, r"feedback at 19.0 Hz, expected 71.4 Hz"),
    ({"fb_frames": 100}, r"feedback at 102.0 Hz"),
    ({"robot_heartbeats": 0, "robot_hb": None}, r"no ROBOT_HEARTBEAT frame in 1.00 s"),
    ({"status_frames": 0}, r"no STATUS frame in 1.00 s \(the robot sends one every 5 "
                           r"cycles = 0.070 s\)"),
    ({"robot_hb": RobotHeartbeatFrame(70, 0)}, r"does not echo our heartbeat \(echo 0"),
    ({"bad": {"other_host": 3}, "last_by_kind": {"other_host": "another host on the bus "
      "sends SETPOINT: two masters"}}, r"3 frame\(s\): another host on the bus sends "
                                         r"SETPOINT: two masters"),
    ({"bad": {"error_busoff": 1}}, "bus-off"),
    ({"fault": "send failed: Transmit buffer full"}, "link fault: send failed"),
])
def test_the_verdict_on_what_was_seen(kw, fail):
    fails, _warns = problems(_obs(**kw))
    if fail is None:
        assert fails == []
    else:
        assert len(fails) == 1 and re.search(fail, fails[0]), fails


def test_verdict_details():
    # the simulated robot in this process: a slow rate is the busy host's, only a warning
    fails, warns = problems(_obs(fb_frames=30), simulated=True)
    assert fails == [] and "busy host" in warns[0]
    # too short to judge the rate or the every-5-cycles frames: no verdict, no failure
    fails, warns = problems(_obs(fb_frames=5, fb_span_s=0.07, listen_s=0.08,
                                 status_frames=0, robot_heartbeats=0, robot_hb=None))
    assert fails == [] and "too short" in warns[0]
    # a CANopen drive's heartbeat on 0x701: not the robot's, the bus must be dedicated
    _f, warns = problems(_obs(bad={"wrong_dlc": 4}))
    assert "dedicated" in warns[0] and "CANopen" in warns[0]
    # the counter wraps
    assert problems(_obs(robot_hb=RobotHeartbeatFrame(1, 254), hb_sent=2))[0] == []


def test_the_bitrate_is_printed_only_where_it_is_applied():
    c = CanConfig(interface="socketcan", channel="can0")
    assert bus_line(c) == "interface=socketcan channel=can0 bitrate set by the interface " \
                          "(ip link)"
    assert "bitrate=1000000" in bus_line(CanConfig(interface="pcan", channel="PCAN_USBBUS1"))


IP_JSON = [{"ifname": "can0", "flags": ["NOARP", "UP", "LOWER_UP", "ECHO"],
            "linkinfo": {"info_kind": "can", "info_data": {
                "state": "ERROR-ACTIVE", "restart_ms": 0, "berr_counter": {"tx": 0, "rx": 0},
                "bittiming": {"bitrate": 500000, "sample_point": "0.875"}}}}]


def test_socketcan_details_from_ip():
    class Done:
        stdout = json.dumps(IP_JSON)

    seen = []
    d = socketcan_details("can0", runner=lambda cmd, **_kw: seen.append(cmd) or Done())
    assert seen == [["ip", "-details", "-json", "link", "show", "can0"]]
    assert d == {"up": True, "state": "ERROR-ACTIVE", "bitrate": 500000, "restart_ms": 0,
                 "berr_counter": {"tx": 0, "rx": 0}}
    lines = socketcan_report(CanConfig(interface="socketcan", channel="can0"), d)
    assert lines[0] == "interface can0: up, state ERROR-ACTIVE, bitrate 500000, restart-ms 0"
    assert any("restart-ms is 0" in x and "restart-ms 100" in x for x in lines)
    assert any("can.bitrate = 1000000 is not applied" in x for x in lines)

    def no_ip(*_a, **_kw):
        raise FileNotFoundError("ip")

    assert socketcan_details("can0", runner=no_ip) is None
    assert "no details" in socketcan_report(CanConfig(channel="can0"), None)[0]


def test_a_bad_override_names_the_flag(capsys):
    assert main(["can-check", "--bitrate", "-5", "--channel", channel()]) == 1
    err = capsys.readouterr().err
    assert err.strip() == "pongbot can-check: error: --bitrate -5: Input should be greater than 0"
