"""The robot CAN protocol (``configs/robot.dbc``), encoded and decoded with cantools, strictly.

Messages (11-bit IDs; lower ID = higher bus priority):

    0x010 ESTOP           host -> robot  engage (1 stop / 0 release)
    0x020 FAULT_RESET     host -> robot  request (must be 1)
    0x100 HIT_COMMAND     host -> robot  delay s (0.1 ms), immediate, sequence
    0x110 SETPOINT        host -> robot  x, y, z (m, 0.1 mm, signed 16 bit), sequence
    0x180 FEEDBACK        robot -> host  x, y, z (m), counter, stroke (every 14 ms cycle)
    0x190 STATUS          robot -> host  state, estop_engaged, cause_active, fault_code,
                                         reset_result, bad_frames
    0x700 HOST_HEARTBEAT  host -> robot  counter (driven by the control loop)
    0x701 ROBOT_HEARTBEAT robot -> host  counter, echo (last host counter seen)

Encoding uses ``strict=True`` (every signal present, every value inside the DBC range).
Decoding is just as strict and never lets a bad frame through: an unknown ID, a DLC other
than the DBC length, a remote/extended frame, or any decoded value outside its DBC range
raises :class:`FrameError` whose ``kind`` names the problem (``unknown_id``, ``wrong_dlc``,
``out_of_range``, ``decode_error``) — the receivers count them by kind and ignore the frame.
An error frame (``msg.is_error_frame``: the adapter reporting a bus problem, not a frame
anyone sent) is decoded into words by :func:`describe_error_frame` (SocketCAN's error
classes, ``linux/can/error.h``) and refused with ``kind = "error_<class>"`` (the most serious
class it carries: ``error_busoff``, ``error_ack``, ...).

Host -> robot messages (:data:`HOST_PAYLOADS`) arriving at a host mean a second host drives
the robot (the link reports them as ``other_host``). The IDs collide with CANopen's default
ones (0x100 TIME, 0x190 node 16's TPDO1, 0x701 node 1's heartbeat): the robot's bus must be
dedicated to the robot and this host.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from functools import lru_cache
from pathlib import Path

import can
import cantools
from cantools.database.errors import EncodeError

from core.config import CONFIG_DIR

DEFAULT_DBC = CONFIG_DIR / "robot.dbc"
#: Entries of the encode / decode memo each (cleared when full).
MEMO_SIZE = 4096


class NodeState(IntEnum):
    IDLE = 0      # holding position, no setpoint received yet (or after a reset)
    ACTIVE = 1    # following setpoints
    FAULT = 2     # latched fault: controlled stop, setpoints refused
    ESTOP = 3     # emergency stop: controlled stop, setpoints refused


class FaultCode(IntEnum):
    NONE = 0
    STALE_SETPOINT = 1
    HEARTBEAT_LOSS = 2
    LIMIT_VIOLATION = 3
    BUS_ERROR = 4
    ESTOP = 5


def fault_name(code: int) -> str:
    """The robot's fault code by name ("code N" for one this protocol does not know)."""
    try:
        return FaultCode(code).name
    except ValueError:
        return f"code {code}"


class ResetResult(IntEnum):
    NONE = 0
    ACCEPTED = 1
    REFUSED = 2


class FrameError(ValueError):
    """A received frame was refused; ``kind`` is one of FRAME_ERROR_KINDS."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


#: The robot sends STATUS and ROBOT_HEARTBEAT every this many cycles (and on a change);
#: FEEDBACK every cycle (``robot.cycle_s``). See the DBC's comment.
STATUS_EVERY_CYCLES = 5

# ----------------------------------------------------------------------------- error frames
# SocketCAN error classes: the bits of an error frame's id (linux/can/error.h; python-can's
# socketcan bus delivers error frames with ``is_error_frame`` and these bits in
# ``arbitration_id``). data[1]: controller status (CRTL), data[2]: protocol error type
# (PROT), data[6]/data[7]: TX/RX error counters (CNT).
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200

_WIRING = "electrical noise, a node at another bitrate or bad termination"
#: (bit, class name, what happened, hint); most serious first (the first present names the
#: frame's kind).
ERROR_CLASSES: tuple[tuple[int, str, str, str], ...] = (
    (CAN_ERR_BUSOFF, "busoff", "bus-off",
     "the controller left the bus after too many errors and rejoins only when restarted "
     "(SocketCAN: `ip link set <channel> type can restart-ms 100`)"),
    (CAN_ERR_ACK, "ack", "no acknowledgement",
     "robot off, wrong bitrate or missing termination"),
    (CAN_ERR_TX_TIMEOUT, "tx_timeout", "transmit timeout",
     "nobody acknowledges or the bus is jammed"),
    (CAN_ERR_TRX, "trx", "transceiver problem", "CAN_H/CAN_L open or shorted"),
    (CAN_ERR_CRTL, "crtl", "controller problem", ""),
    (CAN_ERR_PROT, "prot", "protocol violation", _WIRING),
    (CAN_ERR_BUSERROR, "buserror", "bus error", _WIRING),
    (CAN_ERR_LOSTARB, "lostarb", "lost arbitration",
     "normal on a shared bus; often: another node sends the robot's ids"),
    (CAN_ERR_RESTARTED, "restarted", "controller restarted", "after a bus-off"),
)
_CRTL_BITS = ((0x01, "RX buffer overflow: frames lost"), (0x02, "TX buffer overflow"),
              (0x04, "RX error warning level"), (0x08, "TX error warning level"),
              (0x10, "RX error-passive"), (0x20, "TX error-passive"),
              (0x40, "back to error-active"))
_PROT_BITS = ((0x01, "bit error"), (0x02, "form error"), (0x04, "stuff error"),
              (0x08, "could not send a dominant bit"),
              (0x10, "could not send a recessive bit"), (0x20, "bus overload"),
              (0x40, "active error announcement"), (0x80, "while transmitting"))


@dataclass(frozen=True, slots=True)
class ErrorFrameInfo:
    """An error frame in words: ``classes`` (names, most serious first), ``kind`` (the bad
    frame kind: ``error_`` + the first class, ``error_unknown`` without one), ``text``."""

    classes: tuple[str, ...]
    kind: str
    text: str

    @property
    def bus_off(self) -> bool:
        return "busoff" in self.classes


def describe_error_frame(msg: can.Message) -> ErrorFrameInfo:
    """Decode a SocketCAN error frame (``msg.is_error_frame``) into words with a hint:
    ``CAN error frame: no acknowledgement: robot off, wrong bitrate or missing
    termination``."""
    err = msg.arbitration_id
    data = bytes(msg.data or b"")
    classes, parts, hints = [], [], []
    for bit, name, what, hint in ERROR_CLASSES:
        if not err & bit:
            continue
        classes.append(name)
        detail = ""
        if bit == CAN_ERR_CRTL and len(data) > 1 and data[1]:
            detail = ", ".join(w for b, w in _CRTL_BITS if data[1] & b)
        elif bit == CAN_ERR_PROT and len(data) > 2 and data[2]:
            detail = ", ".join(w for b, w in _PROT_BITS if data[2] & b)
        parts.append(f"{what} ({detail})" if detail else what)
        if hint and hint not in hints:
            hints.append(hint)
    if not classes:
        parts.append(f"no error class the host knows (id=0x{err:X}, data={data.hex()})")
    text = "CAN error frame: " + ", ".join(parts)
    if err & CAN_ERR_CNT and len(data) >= 8:
        text += f" [error counters TX {data[6]}, RX {data[7]}]"
    if hints:
        text += ": " + "; ".join(hints)
    kind = f"error_{classes[0]}" if classes else "error_unknown"
    return ErrorFrameInfo(tuple(classes), kind, text)


FRAME_ERROR_KINDS = ("unknown_id", "wrong_dlc", "out_of_range", "decode_error",
                     *(f"error_{c[1]}" for c in ERROR_CLASSES), "error_unknown")


# ----------------------------------------------------------------------------- payloads
@dataclass(frozen=True, slots=True)
class EstopFrame:
    engage: bool


@dataclass(frozen=True, slots=True)
class FaultResetFrame:
    pass


@dataclass(frozen=True, slots=True)
class HitFrame:
    delay_s: float
    immediate: bool
    sequence: int


@dataclass(frozen=True, slots=True)
class SetpointFrame:
    x_m: float
    y_m: float
    z_m: float
    sequence: int


@dataclass(frozen=True, slots=True)
class FeedbackFrame:
    x_m: float
    y_m: float
    z_m: float
    counter: int
    stroke: bool


@dataclass(frozen=True, slots=True)
class StatusFrame:
    state: NodeState
    estop_engaged: bool
    cause_active: bool
    fault_code: FaultCode
    reset_result: ResetResult
    bad_frames: int


@dataclass(frozen=True, slots=True)
class HostHeartbeatFrame:
    counter: int


@dataclass(frozen=True, slots=True)
class RobotHeartbeatFrame:
    counter: int
    echo: int


Payload = (EstopFrame | FaultResetFrame | HitFrame | SetpointFrame | FeedbackFrame
           | StatusFrame | HostHeartbeatFrame | RobotHeartbeatFrame)

_NAMES: dict[type, str] = {
    EstopFrame: "ESTOP", FaultResetFrame: "FAULT_RESET", HitFrame: "HIT_COMMAND",
    SetpointFrame: "SETPOINT", FeedbackFrame: "FEEDBACK", StatusFrame: "STATUS",
    HostHeartbeatFrame: "HOST_HEARTBEAT", RobotHeartbeatFrame: "ROBOT_HEARTBEAT",
}

#: The messages only a host sends (the DBC's sender HOST): one received by a host comes from
#: another host driving the same robot.
HOST_PAYLOADS: frozenset[type] = frozenset(
    {EstopFrame, FaultResetFrame, HitFrame, SetpointFrame, HostHeartbeatFrame})


def payload_name(p: Payload) -> str:
    """The DBC message name of a payload (``SETPOINT``, ...)."""
    return _NAMES[type(p)]


#: The signals of every message, as ``_to_signals`` writes and ``_decode`` reads them: a
#: DBC with other signal names is refused when loaded (else every send fails later).
_SIGNALS: dict[str, set[str]] = {
    "ESTOP": {"engage"}, "FAULT_RESET": {"request"},
    "HIT_COMMAND": {"delay", "immediate", "sequence"},
    "SETPOINT": {"x", "y", "z", "sequence"}, "FEEDBACK": {"x", "y", "z", "counter", "stroke"},
    "STATUS": {"state", "estop_engaged", "cause_active", "fault_code", "reset_result",
               "bad_frames"},
    "HOST_HEARTBEAT": {"counter"}, "ROBOT_HEARTBEAT": {"counter", "echo"},
}


def _to_signals(p: Payload) -> dict[str, float | int]:
    match p:
        case EstopFrame(engage=e):
            return {"engage": int(e)}
        case FaultResetFrame():
            return {"request": 1}
        case HitFrame(delay_s=d, immediate=i, sequence=s):
            return {"delay": d, "immediate": int(i), "sequence": s & 0xFF}
        case SetpointFrame(x_m=x, y_m=y, z_m=z, sequence=s):
            return {"x": x, "y": y, "z": z, "sequence": s & 0xFF}
        case FeedbackFrame(x_m=x, y_m=y, z_m=z, counter=c, stroke=st):
            return {"x": x, "y": y, "z": z, "counter": c & 0xFF, "stroke": int(st)}
        case StatusFrame():
            return {"state": int(p.state), "estop_engaged": int(p.estop_engaged),
                    "cause_active": int(p.cause_active), "fault_code": int(p.fault_code),
                    "reset_result": int(p.reset_result), "bad_frames": min(p.bad_frames, 255)}
        case HostHeartbeatFrame(counter=c):
            return {"counter": c & 0xFF}
        case RobotHeartbeatFrame(counter=c, echo=e):
            return {"counter": c & 0xFF, "echo": e & 0xFF}
    raise TypeError(f"not a protocol payload: {p!r}")


def _xyz(s: dict) -> tuple[float, float, float]:
    # values are multiples of the 0.1 mm quantum; rounding removes the float residue
    return round(float(s["x"]), 4), round(float(s["y"]), 4), round(float(s["z"]), 4)


def _from_signals(name: str, s: dict) -> Payload:
    if name == "ESTOP":
        return EstopFrame(bool(s["engage"]))
    if name == "FAULT_RESET":
        return FaultResetFrame()
    if name == "HIT_COMMAND":
        return HitFrame(round(float(s["delay"]), 4), bool(s["immediate"]), int(s["sequence"]))
    if name == "SETPOINT":
        return SetpointFrame(*_xyz(s), int(s["sequence"]))
    if name == "FEEDBACK":
        return FeedbackFrame(*_xyz(s), int(s["counter"]), bool(s["stroke"]))
    if name == "STATUS":
        return StatusFrame(NodeState(int(s["state"])), bool(s["estop_engaged"]),
                           bool(s["cause_active"]), FaultCode(int(s["fault_code"])),
                           ResetResult(int(s["reset_result"])), int(s["bad_frames"]))
    if name == "HOST_HEARTBEAT":
        return HostHeartbeatFrame(int(s["counter"]))
    if name == "ROBOT_HEARTBEAT":
        return RobotHeartbeatFrame(int(s["counter"]), int(s["echo"]))
    raise FrameError("unknown_id", f"no payload type for message {name}")


def _signal_problem(sg) -> str | None:
    """Why a DBC signal cannot carry its own declared range (None: it can). The physical
    value v travels as the integer raw = (v - offset) / scale in ``length`` bits; a signal
    whose [minimum, maximum] needs raw values its bits do not hold (or a scale of 0) was
    accepted by cantools and failed only at the first send of such a value."""
    scale = float(sg.scale)
    if not math.isfinite(scale) or scale == 0:
        return f"scale {sg.scale}: no value can be encoded"
    if sg.is_float or sg.minimum is None or sg.maximum is None:
        return None
    n = int(sg.length)
    lo_raw, hi_raw = ((-(2 ** (n - 1)), 2 ** (n - 1) - 1) if sg.is_signed else (0, 2 ** n - 1))
    raws = sorted(((float(sg.minimum) - float(sg.offset)) / scale,
                   (float(sg.maximum) - float(sg.offset)) / scale))
    need = (round(raws[0]), round(raws[1]))
    if need[0] < lo_raw or need[1] > hi_raw:
        return (f"its range [{sg.minimum}, {sg.maximum}] needs raw values {need[0]}..{need[1]}"
                f" (scale {sg.scale}, offset {sg.offset}), its {n} "
                f"{'signed' if sg.is_signed else 'unsigned'} bits hold {lo_raw}..{hi_raw}")
    return None


class Protocol:
    """The DBC database plus typed encode/decode."""

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC) -> None:
        self.path = Path(dbc_path)
        if not self.path.is_file():
            raise FileNotFoundError(f"CAN database {self.path} not found")
        try:
            self.db = cantools.database.load_file(str(self.path), database_format="dbc",
                                                  strict=True)
        except (cantools.database.UnsupportedDatabaseFormatError, ValueError,
                UnicodeDecodeError) as err:  # syntax, overlapping signals, not text
            raise ValueError(f"CAN database {self.path}: not a valid DBC file: "
                             f"{str(err).splitlines()[0] if str(err) else type(err).__name__}"
                             ) from None
        self._by_name = {m.name: m for m in self.db.messages}
        self._by_id = {m.frame_id: m for m in self.db.messages}
        missing = set(_NAMES.values()) - set(self._by_name)
        if missing:
            raise ValueError(f"{self.path.name}: messages missing: {sorted(missing)}")
        for typ, name in _NAMES.items():   # who sends what (two-master detection)
            want = "HOST" if typ in HOST_PAYLOADS else "ROBOT"
            senders = self._by_name[name].senders
            if senders and senders != [want]:
                raise ValueError(f"{self.path.name}: message {name} is sent by {senders}, "
                                 f"the protocol's sender is {want}")
        for name, signals in _SIGNALS.items():
            have = {sg.name for sg in self._by_name[name].signals}
            if have != signals:
                raise ValueError(
                    f"{self.path.name}: message {name} has signals {sorted(have)}, the "
                    f"protocol's are {sorted(signals)}")
        for m in self.db.messages:
            for sg in m.signals:
                problem = _signal_problem(sg)
                if problem:
                    raise ValueError(f"{self.path.name}: signal {m.name}.{sg.name}: {problem}")
        # (signal name, min, max, half LSB) per message, for the strict decode range check.
        self._ranges = {
            m.frame_id: [(s.name, s.minimum, s.maximum, abs(s.scale) / 2) for s in m.signals]
            for m in self.db.messages
        }
        # Encoding and decoding are pure functions of the payload / the frame's id and bytes
        # (payloads are frozen): results already computed are reused (a parked robot, the
        # status and heartbeat frames repeat). Only successes are kept; bounded.
        self._enc_memo: dict[Payload, tuple[int, bytes]] = {}
        self._dec_memo: dict[tuple[int, bytes], Payload] = {}

    def frame_id(self, name: str) -> int:
        return self._by_name[name].frame_id

    def encode(self, payload: Payload, timestamp: float = 0.0) -> can.Message:
        """Payload -> can.Message. Strict: every signal of the message is given (the payload
        types cover them all) and every value must lie inside its DBC range, else cantools'
        EncodeError naming the signal. (The range check is done here from the DBC limits —
        the same test as cantools' ``strict=True`` at a third of its cost.)"""
        name = _NAMES[type(payload)]
        hit = self._enc_memo.get(payload)
        if hit is None:
            m = self._by_name[name]
            sig = _to_signals(payload)
            for sname, lo, hi, _half in self._ranges[m.frame_id]:
                v = sig[sname]
                if (lo is not None and v < lo) or (hi is not None and v > hi) or v != v:
                    raise EncodeError(f'Expected signal "{sname}" value in [{lo}, {hi}] in '
                                      f'message "{m.name}", but got {v}.')
            hit = (m.frame_id, bytes(m.encode(sig, strict=False)))
            if len(self._enc_memo) >= MEMO_SIZE:
                self._enc_memo.clear()
            self._enc_memo[payload] = hit
        return can.Message(arbitration_id=hit[0], data=hit[1], is_extended_id=False,
                           timestamp=timestamp, check=False)

    def decode(self, msg: can.Message) -> Payload:
        """can.Message -> payload; FrameError(kind) for anything not exactly per the DBC."""
        if msg.is_error_frame:
            info = describe_error_frame(msg)
            raise FrameError(info.kind, info.text)
        if msg.is_remote_frame:
            raise FrameError("decode_error", f"remote frame id=0x{msg.arbitration_id:X}")
        if getattr(msg, "is_fd", False):
            raise FrameError("decode_error", f"CAN FD frame id=0x{msg.arbitration_id:X} "
                             f"(the robot protocol is classic CAN)")
        m = self._by_id.get(msg.arbitration_id)
        if msg.is_extended_id:
            raise FrameError("unknown_id", f"extended (29-bit) frame id=0x"
                             f"{msg.arbitration_id:X} (the protocol's ids are 11-bit)")
        if m is None:
            raise FrameError("unknown_id", f"unknown frame id=0x{msg.arbitration_id:X}")
        if msg.dlc != m.length:
            raise FrameError("wrong_dlc", f"{m.name}: DLC {msg.dlc}, expected {m.length} "
                             f"(another device on the robot's bus? it must be dedicated)")
        if len(msg.data) != m.length:
            raise FrameError("wrong_dlc", f"{m.name}: {len(msg.data)} data bytes for DLC "
                             f"{msg.dlc}, expected {m.length}")
        key = (msg.arbitration_id, bytes(msg.data))
        hit = self._dec_memo.get(key)
        if hit is not None:
            return hit
        p = self._decode(m, key[1])
        if len(self._dec_memo) >= MEMO_SIZE:
            self._dec_memo.clear()
        self._dec_memo[key] = p
        return p

    def _decode(self, m, data: bytes) -> Payload:
        try:
            sig = m.decode(data, decode_choices=False, scaling=True,
                           allow_truncated=False, allow_excess=False)
        except Exception as err:  # cantools raises several types
            raise FrameError("decode_error", f"{m.name}: {err}") from None
        for name, lo, hi, half_lsb in self._ranges[m.frame_id]:
            v = sig[name]
            if (lo is not None and v < lo - half_lsb) or (hi is not None and v > hi + half_lsb):
                raise FrameError("out_of_range",
                                 f"{m.name}.{name} = {v} outside [{lo}, {hi}]")
        try:
            return _from_signals(m.name, sig)
        except ValueError as err:
            raise FrameError("out_of_range", f"{m.name}: {err}") from None


    def setpoint_range_m(self) -> dict[str, tuple[float, float]]:
        """The SETPOINT message's (minimum, maximum) per axis (m): what it can carry."""
        sig = {s.name: s for s in self._by_name["SETPOINT"].signals}
        return {ax: (float(sig[ax].minimum), float(sig[ax].maximum)) for ax in "xyz"}


@lru_cache(maxsize=8)
def load_protocol(dbc_path: str | Path = DEFAULT_DBC) -> Protocol:
    """The protocol for a DBC file (cached per path)."""
    return Protocol(dbc_path)
