"""The launcher's shots from a helper process (``core.sim.shot_feed``): the same stream, at
the lowest CPU priority, errors and a dead helper named."""

from __future__ import annotations

import io
import os
import signal

import numpy as np
import pytest

from core.config import load_config
from core.sim.launcher import Launcher
from core.sim.shot_feed import (
    HELPER_NICE,
    ShotFeed,
    ShotFeedError,
    _read_frame,
    _write_frame,
    serve,
)


def _same(a, b) -> bool:
    return (len(a) == len(b) and all(
        x.track_id == y.track_id and np.array_equal(x.t_s, y.t_s)
        and np.array_equal(x.xyz_m, y.xyz_m) for x, y in zip(a, b, strict=True)))


def test_the_helper_continues_the_launchers_stream_at_the_lowest_priority():
    cfg = load_config()
    served, ref = Launcher(cfg, 5), Launcher(cfg, 5)
    served.tracks(4)
    ref.tracks(4)      # the runtime solves the first shots itself, then hands over
    with ShotFeed(served) as shots:
        got = shots.feed(3) + shots.feed(5)
        assert os.getpriority(os.PRIO_PROCESS, shots.pid) == HELPER_NICE
        assert shots.pid != os.getpid()
    assert _same(got, ref.tracks(3) + ref.tracks(5))
    assert len({tuple(t.xyz_m[0]) for t in got}) == 8  # eight different shots


def test_a_launcher_error_comes_back_with_its_type_and_message():
    cfg = load_config()
    cfg.sim.launcher.speed_min_mps = cfg.sim.launcher.speed_max_mps = 1.0  # cannot reach
    with ShotFeed(Launcher(cfg, 1)) as shots:
        with pytest.raises(ValueError, match="the launcher found 0 of 2 shots"):
            shots.feed(2)
        with pytest.raises(ValueError, match="found 0 of 1 shots"):  # and it serves on
            shots.feed(1)


def test_a_killed_helper_is_named_and_a_closed_one_refuses():
    shots = ShotFeed(Launcher(load_config(), 2))
    try:
        assert len(shots.feed(1)) == 1
        os.kill(shots.pid, signal.SIGKILL)
        shots._proc.wait()
        with pytest.raises(ShotFeedError, match=rf"pid {shots.pid}\) failed: it was killed "
                                                "by signal 9"):
            shots.feed(1)
    finally:
        shots.close()
    idle = ShotFeed(Launcher(load_config(), 2))
    idle.feed(1)
    idle.close()
    assert idle._proc.returncode == 0  # its input closed: it ended by itself
    with pytest.raises(ShotFeedError, match="shot helper process"):
        idle.feed(1)
    starting = ShotFeed(Launcher(load_config(), 2))
    starting.close()  # still importing: not waited for
    assert starting._proc.returncode is not None


def test_the_wire_serves_requests_until_its_input_ends():
    """``serve`` on byte buffers: the launcher, two requests, then the end of the input."""
    cfg = load_config()
    req = io.BytesIO()
    _write_frame(req, Launcher(cfg, 7))
    _write_frame(req, (2,))
    _write_frame(req, (1,))
    req.seek(0)
    out = io.BytesIO()
    assert serve(req, out) == 0
    out.seek(0)
    first, second = _read_frame(out), _read_frame(out)
    with pytest.raises(EOFError, match="the stream ended"):
        _read_frame(out)
    assert first[0] == second[0] == "ok"
    ref = Launcher(cfg, 7)
    assert _same(first[1] + second[1], ref.tracks(2) + ref.tracks(1))


def test_a_frame_cut_short_is_the_end_of_the_stream_with_its_sizes():
    buf = io.BytesIO()
    _write_frame(buf, ("ok", list(range(100))))
    cut = io.BytesIO(buf.getvalue()[:-10])
    with pytest.raises(EOFError, match=r"inside a frame \(\d+ of \d+ bytes\)"):
        _read_frame(cut)
