"""Record a session's CAN traffic (ASC / BLF via python-can) and replay it."""

from __future__ import annotations

import time
import uuid

import numpy as np
import pytest

from core.clock import SimClock
from core.config import RigConfig
from core.frames import Setpoint
from core.io.can_link import RobotLink, open_bus
from core.io.can_log import CanRecorder, decode_log, read_log, replay
from core.io.can_protocol import FeedbackFrame, HostHeartbeatFrame, SetpointFrame
from core.sim.robot_node import SimRobotNode


def session(cfg: RigConfig, path, seconds: float = 0.5) -> CanRecorder:
    clock = SimClock()
    rec = CanRecorder(open_bus(cfg.can), path, threaded=False)
    node = SimRobotNode(cfg, clock=clock)
    with RobotLink(cfg, clock=clock, threaded=False) as link:
        while clock.now() < seconds:
            clock.advance(0.02)
            node.run_until(clock.now())
            link.state()
            link.heartbeat()
            link.send_setpoint(Setpoint(0.2, 0.0, 0.3, clock.now()))
            rec.poll()
    node.close()
    rec.stop()
    rec.bus.shutdown()
    return rec


@pytest.fixture
def cfg():
    c = RigConfig()
    c.can.channel = f"log-{uuid.uuid4().hex[:8]}"
    return c


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_record_and_decode_both_directions(cfg, tmp_path, suffix):
    path = tmp_path / f"session{suffix}"
    rec = session(cfg, path)
    frames, bad = decode_log(path)
    assert len(frames) == rec.count > 0 and not bad
    kinds = {type(p) for _, p in frames}
    assert {FeedbackFrame, SetpointFrame, HostHeartbeatFrame} <= kinds
    fb = [(t, p) for t, p in frames if isinstance(p, FeedbackFrame)]
    ts = np.array([t for t, _ in fb])
    # the 14 ms feedback cadence survives the file (timestamps may be re-based)
    np.testing.assert_allclose(np.diff(ts), cfg.robot.cycle_s, atol=2e-4)
    assert fb[-1][1].x_m > 0.1


def test_replay_onto_a_bus(cfg, tmp_path):
    path = tmp_path / "session.blf"
    rec = session(cfg, path, seconds=0.3)
    replay_cfg = RigConfig()
    replay_cfg.can.channel = f"replay-{uuid.uuid4().hex[:8]}"
    src, dst = open_bus(replay_cfg.can), open_bus(replay_cfg.can)
    t0 = time.monotonic()
    n = replay(path, src, realtime=True)
    elapsed = time.monotonic() - t0
    got = []
    while (m := dst.recv(0.0)) is not None:
        got.append(m)
    src.shutdown()
    dst.shutdown()
    assert n == rec.count == len(got)
    original = list(read_log(path))
    assert [m.arbitration_id for m in got] == [m.arbitration_id for m in original]
    assert [bytes(m.data) for m in got] == [bytes(m.data) for m in original]
    assert elapsed > 0.15                 # paced by the recorded timestamps (0.3 s session)


def test_blf_records_a_channel_whose_name_ends_in_a_large_number(tmp_path):
    """BLF keeps a channel as a uint16 taken from the name's trailing digits; a bus named
    "log-91234567" used to crash the recorder (struct.error) -- now its frames are logged
    on the writer's default channel."""
    cfg = RigConfig()
    cfg.can.channel = f"log-{uuid.uuid4().hex[:4]}91234567"
    path = tmp_path / "session.blf"
    rec = session(cfg, path, seconds=0.1)
    frames, bad = decode_log(path)
    assert len(frames) == rec.count > 0 and not bad


def test_replay_fast_keeps_timestamps(cfg, tmp_path):
    path = tmp_path / "s.asc"
    session(cfg, path, seconds=0.2)
    other = RigConfig()
    other.can.channel = f"fast-{uuid.uuid4().hex[:8]}"
    src, dst = open_bus(other.can), open_bus(other.can)
    replay(path, src, realtime=False)
    got = []
    while (m := dst.recv(0.0)) is not None:
        got.append(m.timestamp)
    src.shutdown()
    dst.shutdown()
    assert got == [m.timestamp for m in read_log(path)]


def test_bad_log_path_and_format(tmp_path):
    with pytest.raises(ValueError, match="unsupported CAN log format"):
        list(read_log(tmp_path / "x.mp4"))
    with pytest.raises(FileNotFoundError):
        list(read_log(tmp_path / "missing.asc"))


def test_a_log_without_a_frame_is_refused_naming_it(tmp_path):
    """python-can's ASC reader skips what it cannot parse: a garbage file decoded to no
    frames and no bad-frame count, as if the bus had been silent."""
    p = tmp_path / "garbage.asc"
    p.write_text("this is not\na CAN log\n")
    with pytest.raises(ValueError, match=r"garbage.asc: no frames in it"):
        decode_log(p)


def test_a_blf_log_cut_short_is_refused_naming_its_sizes(cfg, tmp_path):
    """python-can reads a BLF copy cut short without a word, as far as it goes; its header
    records the closed file's size, so the cut is told (and the frames up to it are read
    only when asked for)."""
    path = tmp_path / "session.blf"
    rec = session(cfg, path, seconds=1.0)
    data = path.read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=rf"cut.blf: truncated: {len(data) // 2} of the "
                                         rf"{len(data)} bytes its header records"):
        decode_log(cut)
    with pytest.raises(ValueError, match="truncated"):
        replay(cut, open_bus(cfg.can), realtime=False)
    frames, bad = decode_log(cut, truncated_ok=True)
    assert 0 < len(frames) < rec.count and not bad
    # a recorder that died never wrote its header's sizes (python-can's placeholder): all
    # its frames are read
    from can.io.blf import FILE_HEADER_SIZE, FILE_HEADER_STRUCT

    head = list(FILE_HEADER_STRUCT.unpack_from(data))
    head[10], head[11], head[12] = FILE_HEADER_SIZE, FILE_HEADER_SIZE, 0
    died = tmp_path / "died.blf"
    died.write_bytes(FILE_HEADER_STRUCT.pack(*head) + data[FILE_HEADER_STRUCT.size:])
    assert len(decode_log(died)[0]) == rec.count
    # (cut short too, nothing tells: it never recorded a size.) A file ending inside an
    # object's header: refused, or read to its last whole object
    torn = tmp_path / "torn.blf"
    torn.write_bytes(data + b"LOBJ")
    with pytest.raises(ValueError, match=r"torn.blf: cut or corrupt after its last whole"):
        decode_log(torn)
    assert len(decode_log(torn, truncated_ok=True)[0]) == rec.count
    junk = tmp_path / "junk.blf"
    junk.write_bytes(b"LOG")
    with pytest.raises(ValueError, match=r"junk.blf: not a BLF file"):
        decode_log(junk)


def test_threaded_recorder_in_real_time(cfg, tmp_path):
    path = tmp_path / "rt.asc"
    from core.clock import MonotonicClock

    with CanRecorder(open_bus(cfg.can), path) as rec:
        node = SimRobotNode(cfg, clock=MonotonicClock()).start()
        time.sleep(0.3)
        node.close()
    rec.bus.shutdown()
    frames, bad = decode_log(path)
    assert not bad and sum(isinstance(p, FeedbackFrame) for _, p in frames) >= 10
