"""The DBC protocol: strict encode/decode round trips and refusal of bad frames by kind."""

from __future__ import annotations

from pathlib import Path

import can
import pytest
from cantools.database.errors import EncodeError
from hypothesis import given, settings
from hypothesis import strategies as st

from core.io.can_protocol import (
    FRAME_ERROR_KINDS,
    HOST_PAYLOADS,
    EstopFrame,
    FaultCode,
    FaultResetFrame,
    FeedbackFrame,
    FrameError,
    HitFrame,
    HostHeartbeatFrame,
    NodeState,
    Protocol,
    ResetResult,
    RobotHeartbeatFrame,
    SetpointFrame,
    StatusFrame,
    describe_error_frame,
    load_protocol,
    payload_name,
)

P = load_protocol()
pos = st.floats(min_value=-2.0, max_value=2.0, allow_nan=False)
byte = st.integers(0, 255)


def roundtrip(payload):
    return P.decode(P.encode(payload))


@given(pos, pos, pos, byte)
def test_setpoint_roundtrip_at_0_1_mm(x, y, z, seq):
    out = roundtrip(SetpointFrame(x, y, z, seq))
    assert abs(out.x_m - x) <= 0.5e-4 + 1e-12 and abs(out.z_m - z) <= 0.5e-4 + 1e-12
    assert out.sequence == seq


@given(pos, pos, pos, byte, st.booleans())
def test_feedback_roundtrip(x, y, z, c, stroke):
    out = roundtrip(FeedbackFrame(x, y, z, c, stroke))
    assert abs(out.y_m - y) <= 0.5e-4 + 1e-12 and out.counter == c and out.stroke == stroke


def test_all_other_messages_roundtrip():
    for p in [EstopFrame(True), EstopFrame(False), FaultResetFrame(),
              HitFrame(0.1234, False, 7), HitFrame(0.0, True, 255),
              StatusFrame(NodeState.FAULT, True, False, FaultCode.HEARTBEAT_LOSS,
                          ResetResult.REFUSED, 12),
              HostHeartbeatFrame(200), RobotHeartbeatFrame(3, 200)]:
        assert roundtrip(p) == p


def test_strict_encode_refuses_out_of_range():
    with pytest.raises(EncodeError, match="x"):
        P.encode(SetpointFrame(2.5, 0.0, 0.0, 0))
    with pytest.raises(EncodeError):
        P.encode(HitFrame(7.0, False, 0))


def msg(arb, data, **kw):
    return can.Message(arbitration_id=arb, data=data, is_extended_id=kw.pop("ext", False), **kw)


@pytest.mark.parametrize(("frame", "kind"), [
    (msg(0x110, bytes(7)), "wrong_dlc"),
    (msg(0x180, bytes(8)), None),
    (msg(0x7FF, bytes(8)), "unknown_id"),
    (msg(0x110, bytes(8), ext=True), "unknown_id"),
    (msg(0x110, bytes([0xFF, 0x7F, 0, 0, 0, 0, 0, 0])), "out_of_range"),   # x = 3.2767 m
    (msg(0x190, bytes([0x0F, 0, 0, 0])), "out_of_range"),                  # state 15
    (msg(0x190, bytes([0, 9, 0, 0])), "out_of_range"),                     # fault code 9
    (msg(0x010, bytes([0x02])), "out_of_range"),                           # engage = 2
    (msg(0x020, bytes([0x00])), "out_of_range"),                           # request must be 1
    (can.Message(arbitration_id=0x110, is_remote_frame=True, dlc=8, is_extended_id=False),
     "decode_error"),
    (can.Message(is_error_frame=True), "error_unknown"),       # an adapter without classes
    (can.Message(arbitration_id=0x20, is_error_frame=True, data=bytes(8)), "error_ack"),
    (can.Message(arbitration_id=0x60, is_error_frame=True, data=bytes(8)), "error_busoff"),
])
def test_bad_frames_refused_by_kind(frame, kind):
    if kind is None:
        P.decode(frame)          # a well-formed all-zero feedback frame is fine
        return
    with pytest.raises(FrameError) as err:
        P.decode(frame)
    assert err.value.kind == kind


@pytest.mark.parametrize(("frame", "words"), [
    (msg(0x180, bytes(8), ext=True), r"extended \(29-bit\)"),
    (can.Message(arbitration_id=0x180, data=bytes(3), dlc=8, is_extended_id=False,
                 check=False), "3 data bytes for DLC 8"),
    (can.Message(arbitration_id=0x180, data=bytes(8), is_extended_id=False, is_fd=True),
     "CAN FD"),
])
def test_bad_frames_say_what_is_wrong(frame, words):
    with pytest.raises(FrameError, match=words):
        P.decode(frame)


def test_ids_priorities_and_missing_dbc(tmp_path):
    assert P.frame_id("ESTOP") < P.frame_id("FAULT_RESET") < P.frame_id("HIT_COMMAND") \
        < P.frame_id("SETPOINT") < P.frame_id("FEEDBACK")
    with pytest.raises(FileNotFoundError, match="not found"):
        Protocol(tmp_path / "nope.dbc")
    bad = tmp_path / "partial.dbc"
    bad.write_text('VERSION ""\n\nBU_: HOST\n\nBO_ 16 ESTOP: 1 HOST\n'
                   ' SG_ engage : 0|8@1+ (1,0) [0|1] "" HOST\n')
    with pytest.raises(ValueError, match="messages missing"):
        Protocol(bad)


def test_a_dbc_that_is_not_ours_is_refused_when_loaded(tmp_path):
    from core.io.can_protocol import DEFAULT_DBC

    text = Path(DEFAULT_DBC).read_text()
    garbage = tmp_path / "garbage.dbc"
    garbage.write_text("garbage not a dbc {{{\n")
    with pytest.raises(ValueError, match=r"garbage.dbc: not a valid DBC file: .*line 1"):
        Protocol(garbage)
    renamed = tmp_path / "renamed.dbc"
    renamed.write_text(text.replace(" SG_ sequence : ", " SG_ seqno : ", 1))
    with pytest.raises(ValueError, match=r"renamed.dbc: message \w+ has signals .*'seqno'"):
        Protocol(renamed)


@settings(deadline=None)      # two fresh DBC loads per example: slow on a busy machine
@given(pos, pos, pos, byte, st.booleans())
def test_memo_gives_what_a_fresh_protocol_computes(x, y, z, c, stroke):
    """The encode/decode memo is exact: a warm protocol and a fresh one (empty memo) give
    the same bytes and payloads, the second call included."""
    fresh = Protocol()
    p = FeedbackFrame(x, y, z, c, stroke)
    for _ in range(2):
        m_warm, m_fresh = P.encode(p, timestamp=1.5), fresh.encode(p)
        assert bytes(m_warm.data) == bytes(m_fresh.data)
        assert m_warm.arbitration_id == m_fresh.arbitration_id and m_warm.timestamp == 1.5
        assert P.decode(m_warm) == Protocol().decode(m_fresh)


def test_memo_does_not_let_bad_frames_through():
    good = P.encode(StatusFrame(NodeState.ACTIVE, False, False, FaultCode.NONE,
                                ResetResult.NONE, 0))
    assert P.decode(good).state == NodeState.ACTIVE   # now memoised
    bad = bytearray(good.data)
    bad[0] = 0xFF                                      # state 15: outside the DBC range
    with pytest.raises(FrameError) as e:
        P.decode(can.Message(arbitration_id=good.arbitration_id, data=bytes(bad),
                             is_extended_id=False))
    assert e.value.kind == "out_of_range"
    for kw in ({"is_remote_frame": True}, {"is_extended_id": True}, {"dlc": 2}):
        msg = can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data),
                          **({"is_extended_id": False} | kw))
        if "dlc" in kw:
            msg.data = msg.data[:2]
        with pytest.raises(FrameError):
            P.decode(msg)
    with pytest.raises(EncodeError):   # a NaN is refused every time (never memoised)
        P.encode(SetpointFrame(float("nan"), 0.0, 0.0, 1))
    with pytest.raises(EncodeError):
        P.encode(SetpointFrame(float("nan"), 0.0, 0.0, 1))


# ------------------------------------------------------------------ error frames, senders
def err_frame(classes: int, data: bytes = bytes(8)) -> can.Message:
    return can.Message(arbitration_id=classes, is_error_frame=True, data=data,
                       is_extended_id=False)


@pytest.mark.parametrize(("classes", "data", "kind", "words"), [
    (0x20, bytes(8), "error_ack",
     "no acknowledgement: robot off, wrong bitrate or missing termination"),
    (0x40, bytes(8), "error_busoff", "bus-off: the controller left the bus .*restart-ms 100"),
    (0x01, bytes(8), "error_tx_timeout", "transmit timeout"),
    (0x10, bytes(8), "error_trx", "transceiver problem: CAN_H/CAN_L"),
    (0x02, bytes(8), "error_lostarb", "lost arbitration"),
    (0x100, bytes(8), "error_restarted", "controller restarted"),
    # controller warning + protocol stuff error + bus error, with the error counters
    (0x004 | 0x008 | 0x080 | 0x200, bytes([0, 0x14, 0x04, 0, 0, 0, 130, 5]), "error_crtl",
     r"controller problem \(RX error warning level, RX error-passive\), protocol violation "
     r"\(stuff error\), bus error \[error counters TX 130, RX 5\]: electrical noise"),
    (0x040 | 0x020, bytes(8), "error_busoff", "bus-off.*no acknowledgement"),  # worst first
    (0x000, bytes(8), "error_unknown", "no error class the host knows"),
])
def test_error_frames_are_decoded_into_words(classes, data, kind, words):
    """SocketCAN error classes (linux/can/error.h) in the id: each frame is refused with the
    kind of its most serious class and a text saying what it means, not "error frame"."""
    info = describe_error_frame(err_frame(classes, data))
    assert info.kind == kind and kind in FRAME_ERROR_KINDS
    assert info.text.startswith("CAN error frame: ")
    with pytest.raises(FrameError, match=words) as err:
        P.decode(err_frame(classes, data))
    assert err.value.kind == kind
    assert info.bus_off == bool(classes & 0x40)


def test_host_messages_are_the_dbc_host_senders():
    host = {m.name for m in P.db.messages if m.senders == ["HOST"]}
    assert {payload_name(t.__new__(t)) for t in HOST_PAYLOADS} == host
    assert host == {"ESTOP", "FAULT_RESET", "HIT_COMMAND", "SETPOINT", "HOST_HEARTBEAT"}


def test_a_dbc_with_swapped_senders_is_refused(tmp_path):
    src = Path(P.path).read_text().replace("BO_ 272 SETPOINT: 8 HOST", "BO_ 272 SETPOINT: 8 ROBOT")
    bad = tmp_path / "swapped.dbc"
    bad.write_text(src)
    with pytest.raises(ValueError, match=r"SETPOINT is sent by .*ROBOT.*sender is HOST"):
        Protocol(bad)


def test_a_foreign_frame_with_our_id_says_the_bus_must_be_dedicated():
    """A CANopen node 1 heartbeat (0x701, DLC 1) on the robot's bus."""
    with pytest.raises(FrameError, match=r"ROBOT_HEARTBEAT: DLC 1, expected 2 .*dedicated"):
        P.decode(msg(0x701, b"\x05"))


def test_a_dbc_signal_that_cannot_carry_its_own_range_is_refused_when_loaded(tmp_path):
    """cantools accepts these; before, the first send of such a value failed with a bare
    OverflowError / ZeroDivisionError (a 4-bit heartbeat counter: 16..255 never went out
    and the robot faulted HEARTBEAT_LOSS)."""
    src = Path(P.path).read_text()
    cases = {
        "narrow.dbc": (' SG_ counter : 0|8@1+ (1,0) [0|255] "" ROBOT',
                       ' SG_ counter : 0|4@1+ (1,0) [0|255] "" ROBOT',
                       r"narrow.dbc: signal HOST_HEARTBEAT.counter: its range \[0, 255\] "
                       r"needs raw values 0..255 .* its 4 unsigned bits hold 0..15"),
        "signed.dbc": (' SG_ x : 0|16@1- (0.0001,0) [-2|2] "m" ROBOT',
                       ' SG_ x : 0|8@1- (0.0001,0) [-2|2] "m" ROBOT',
                       r"signal SETPOINT.x: its range \[-2, 2\] needs raw values "
                       r"-20000..20000 .* its 8 signed bits hold -128..127"),
        "zero.dbc": (' SG_ x : 0|16@1- (0.0001,0) [-2|2] "m" ROBOT',
                     ' SG_ x : 0|16@1- (0,0) [-2|2] "m" ROBOT',
                     r"signal SETPOINT.x: scale 0: no value can be encoded"),
    }
    for name, (old, new, match) in cases.items():
        assert src.count(old) == 1, old
        bad = tmp_path / name
        bad.write_text(src.replace(old, new))
        with pytest.raises(ValueError, match=match):
            Protocol(bad)
