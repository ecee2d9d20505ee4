"""Recording and replay of a session's CAN traffic in python-can's own log formats.

``CanRecorder`` listens on a bus (its own connection to the same channel, so it sees both
directions) and writes every frame with ``can.Logger`` — the format follows the file suffix:
``.asc`` (Vector ASCII, human-readable) or ``.blf`` (Vector binary), also ``.log``/``.csv``.
Threaded (a ``can.Notifier``; real time) or ``poll()``-driven (simulated time:
deterministic). ``replay`` reads a log with ``can.LogReader`` and sends it onto a bus, paced
by the recorded timestamps with ``can.MessageSync`` (real time) or as fast as possible with
the recorded timestamps kept (``realtime=False``, for simulated-time analysis).
``decode_log`` turns a log into (t, payload) pairs with the strict protocol decoder.
"""

from __future__ import annotations

import copy
import struct
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import can

from core.io.can_protocol import FrameError, Payload, Protocol, load_protocol

SUPPORTED_SUFFIXES = (".asc", ".blf", ".log", ".csv")


def _check_suffix(path: Path) -> None:
    if path.suffix.lower() not in SUPPORTED_SUFFIXES:
        raise ValueError(f"{path.name}: unsupported CAN log format {path.suffix!r} "
                         f"(use one of {', '.join(SUPPORTED_SUFFIXES)})")


def _blf_channel_ok(channel) -> bool:
    """BLF stores a channel as a uint16 (number + 1); python-can reads the number from a
    name's trailing digits ("vcan0" -> 0), so a name like "log-1234567" would not fit."""
    n = can.util.channel2int(channel)
    return n is None or 0 <= n < 65535


class CanRecorder:
    """Write every frame seen on ``bus`` to ``path`` (format from the suffix)."""

    def __init__(self, bus: can.BusABC, path: str | Path, threaded: bool = True) -> None:
        self.path = Path(path)
        _check_suffix(self.path)
        self.bus = bus
        self.count = 0
        self._writer = can.Logger(str(self.path))
        self._blf = self.path.suffix.lower() == ".blf"
        self._notifier = (can.Notifier(bus, [self._on_message], timeout=0.05)
                          if threaded else None)
        self._closed = False

    def _on_message(self, msg: can.Message) -> None:
        if self._blf and not _blf_channel_ok(msg.channel):
            msg = copy.copy(msg)  # other listeners keep the bus's own channel name
            msg.channel = None    # logged as the writer's default channel
        self._writer.on_message_received(msg)
        self.count += 1

    def poll(self) -> int:
        """Record the frames waiting on the bus now (threaded=False)."""
        n = 0
        while (msg := self.bus.recv(0.0)) is not None:
            self._on_message(msg)
            n += 1
        return n

    def stop(self) -> int:
        """Flush and close the file; returns the number of frames written."""
        if self._closed:
            return self.count
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)
        else:
            self.poll()
        self._writer.stop()
        self._closed = True
        return self.count

    def __enter__(self) -> CanRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _blf_frames(p: Path, truncated_ok: bool) -> Iterator[can.Message]:
    """A BLF file's frames. Its header records the file's size when the writer closed it
    (a recorder that died leaves the header's placeholder, ``FILE_HEADER_SIZE``, and all
    its frames readable). python-can reads a copy cut short without a word, as far as it
    goes; here that is a ValueError naming both sizes, unless ``truncated_ok`` (the frames
    up to the cut). A died recorder's file cut short cannot be told: it recorded no size. A
    file ending inside an object's header is refused likewise (python-can: struct.error)."""
    from can.io.blf import FILE_HEADER_SIZE, BLFParseError

    size = p.stat().st_size
    try:
        reader = can.io.BLFReader(str(p))
    except (BLFParseError, struct.error) as err:
        raise ValueError(f"CAN log {p}: not a BLF file ({err or 'no BLF header'})") from None
    with reader:
        if reader.file_size > FILE_HEADER_SIZE and size < reader.file_size and not truncated_ok:
            raise ValueError(f"CAN log {p}: truncated: {size} of the {reader.file_size} bytes "
                             f"its header records ({reader.object_count} objects); read it "
                             "with truncated_ok=True for the frames up to the cut")
        try:
            yield from reader
        except (BLFParseError, struct.error) as err:
            if not truncated_ok:
                raise ValueError(f"CAN log {p}: cut or corrupt after its last whole object "
                                 f"({err or 'a short object header'})") from None


def read_log(path: str | Path, truncated_ok: bool = False) -> Iterator[can.Message]:
    """The frames of a log file, in order (FileNotFoundError for a missing file,
    ValueError for an unsupported kind, a file not of it, or a BLF file cut short:
    ``_blf_frames``)."""
    p = Path(path)
    _check_suffix(p)
    if not p.is_file():
        raise FileNotFoundError(f"CAN log {p} not found")
    if p.suffix.lower() == ".blf":
        yield from _blf_frames(p, truncated_ok)
    else:
        yield from can.LogReader(str(p))


def replay(path: str | Path, bus: can.BusABC, realtime: bool = True,
           skip_s: float = 60.0) -> int:
    """Send the frames of a log onto ``bus``. realtime: paced by the recorded timestamps
    (MessageSync; silences longer than ``skip_s`` are skipped); otherwise as fast as
    possible with the recorded timestamps kept. Returns the number of frames sent."""
    msgs = read_log(path)
    source = can.MessageSync(msgs, timestamps=True, skip=skip_s) if realtime else msgs
    n = 0
    for msg in source:
        if msg.is_error_frame:
            continue
        bus.send(can.Message(arbitration_id=msg.arbitration_id, data=msg.data,
                             is_extended_id=msg.is_extended_id, dlc=msg.dlc,
                             is_remote_frame=msg.is_remote_frame, timestamp=msg.timestamp))
        n += 1
    return n


def decode_log(path: str | Path, protocol: Protocol | None = None, truncated_ok: bool = False
               ) -> tuple[list[tuple[float, Payload]], Counter]:
    """Decode a log strictly: ([(timestamp, payload)], bad-frame counts by kind);
    ValueError for a log without a single frame (empty, or not of the kind its name says:
    python-can's readers skip the lines they cannot parse) or cut short (``read_log``)."""
    proto = protocol or load_protocol()
    out: list[tuple[float, Payload]] = []
    bad: Counter = Counter()
    n = 0
    for msg in read_log(path, truncated_ok):
        n += 1
        try:
            out.append((msg.timestamp, proto.decode(msg)))
        except FrameError as err:
            bad[err.kind] += 1
    if n == 0:
        raise ValueError(f"CAN log {path}: no frames in it (empty, or not a "
                         f"{Path(path).suffix} log)")
    return out, bad
