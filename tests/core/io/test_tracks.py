"""Track files: the recorded data reads, write/read round trips, every malformed-file case is
refused with its line number, and the crossing / interpolation helpers are exact where they
should be."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core.io.tracks import MIN_SAMPLES, Track, TrackFileError, read_tracks, write_tracks

RECORDED = Path(__file__).resolve().parents[4] / "shared" / "data" / "launcher_tracks.csv"
HEADER = "track_id,t,x,y,z\n"


def rows(track_id: int, n: int = 12, dt: float = 0.005, t0: float = 0.0) -> str:
    return "".join(f"{track_id},{t0 + k * dt:.4f},0.01,{2.0 - 0.05 * k:.4f},0.1\n"
                   for k in range(n))


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "t.csv"
    p.write_text(text)
    return p


@pytest.mark.skipif(
    not RECORDED.is_file(),
    reason=("needs the recorded tracks ../shared/data/launcher_tracks.csv beside the checkout"
            " (CI and the project machines have them)"))
def test_reads_the_recorded_launcher_tracks():
    tracks = read_tracks(RECORDED)
    assert len(tracks) == 27
    for tr in tracks:
        assert len(tr) >= MIN_SAMPLES
        c = tr.crossing()
        assert c is not None
        assert tr.t_s[0] <= c.t_s <= tr.t_s[-1]
        assert abs(tr.position_at(c.t_s)[1]) < 1e-9
        assert tr.velocity_at(c.t_s)[1] < 0


def test_a_valid_file_with_blank_lines_and_spaces_reads(tmp_path):
    text = HEADER + rows(3) + "\n" + rows(1, t0=5.0).replace(",", " , ") + "\n\n"
    tracks = read_tracks(write(tmp_path, text))
    assert [t.track_id for t in tracks] == [3, 1]
    assert tracks[1].t_s[0] == pytest.approx(5.0)
    assert tracks[0].xyz_m.shape == (12, 3)


BAD = [
    ("", 1, "no tracks"),
    ("\n\n", 1, "no tracks"),
    (HEADER, 2, "no tracks"),
    ("track_id,t,x,y\n" + rows(0), 1, "header"),
    ("id,t,x,y,z\n" + rows(0), 1, "header"),
    (HEADER + rows(0, 5) + "0,0.0250,0.01,1.0\n" + rows(0, 6, t0=0.03), 7, "missing columns"),
    (HEADER + rows(0, 3) + "0,0.0150,0.01,1.0,0.1,7\n", 5, "extra columns"),
    (HEADER + rows(0, 4) + "0,0.0200,abc,1.0,0.1\n", 6, "x 'abc' is not a number"),
    (HEADER + rows(0, 4) + "0,0.0200,0.1,,0.1\n", 6, "y '' is not a number"),
    (HEADER + rows(0, 4) + "0,0.0200,0.1,1_0,0.1\n", 6, "not a number"),
    (HEADER + rows(0, 4) + "0,0.0200,0.1,1.0,nan\n", 6, "z is not finite"),
    (HEADER + rows(0, 4) + "0,inf,0.1,1.0,0.2\n", 6, "t is not finite"),
    (HEADER + rows(0, 4) + "x7,0.0200,0.1,1.0,0.2\n", 6, "track_id"),
    (HEADER + rows(0, 4) + "-1,0.0200,0.1,1.0,0.2\n", 6, "track_id"),
    (HEADER + rows(0, 4) + "0,0.0100,0.1,1.0,0.2\n", 6, "backwards"),
    (HEADER + rows(0, 4) + "0,0.0150,0.1,1.0,0.2\n", 6, "repeats"),
    (HEADER + rows(0) + rows(1) + rows(0, t0=1.0), 26, "reappears"),
    (HEADER + rows(0) + rows(1, 9), 14, "has 9 samples"),
    (HEADER + rows(0, 12, dt=0.02), 2, "50.0 Hz"),
    (HEADER + rows(0, 200, dt=0.001) + rows(0, 10, t0=1.7), 202, "1.501 s gap"),  # after it
    (HEADER + rows(0, 200, dt=0.001) + "\n" + rows(0, 10, t0=1.7), 203, "1.501 s gap"),
    (HEADER + rows(0, 4) + "0,0.0200,0.1,1.0,1e300\n", 6, "not a ball position"),
    (HEADER + rows(0, 4) + "0,0.0200,\u0661,1.0,0.2\n", 6, "is not a number"),   # Arabic 1
    (HEADER + rows(0, 4) + "\uff10,0.0200,0.1,1.0,0.2\n", 6, "track_id"),  # full-width 0
    (HEADER + "0,0.0,0.01,2.0,0.1\x0c\n" + rows(0, 4, t0=0.005) + "0,0.0250,x,1.0,0.2\n",
     7, "x 'x' is not a number"),                        # a form feed is not a line break
    # (1e-300 s apart gave NaN positions; int() of a 4301-digit id a bare ValueError)
    (HEADER + rows(0, 4) + "0,0.01500000001,0.01,1.8,0.1\n" + rows(0, 8, t0=0.02), 6,
     "a step of 1e-11 s"),
    (HEADER + rows(0, 11) + "0,0.0600,20.0,1.45,0.1\n", 13, "moves 2e+03 m/s"),
    (HEADER + rows(0, 4) + "9" * 4301 + ",0.0200,0.1,1.0,0.2\n", 6, "has 4301 digits"),
]


@pytest.mark.parametrize(("text", "line", "reason"), BAD,
                         ids=[f"{i}:{b[2]}" for i, b in enumerate(BAD)])
def test_malformed_files_are_refused_with_the_line(tmp_path, text, line, reason):
    p = write(tmp_path, text)
    with pytest.raises(TrackFileError) as ei:
        read_tracks(p)
    err = ei.value
    assert err.line == line, str(err)
    assert reason in str(err)
    assert str(err).startswith(f"{p}:{line}: ")
    assert isinstance(err, ValueError)


def test_missing_file_is_a_track_file_error(tmp_path):
    p = tmp_path / "nope.csv"
    with pytest.raises(TrackFileError) as e:
        read_tracks(p)
    assert str(e.value) == f"{p}: no such file"  # the file as a whole: no line 0


def test_a_byte_that_is_not_utf8_is_named_on_its_line(tmp_path):
    p = tmp_path / "latin1.csv"
    p.write_bytes(b"track_id,t_s,x_m,y_m,z_m\n0,0.0,0.1,2.9,0.2 # caf\xe9\n")
    with pytest.raises(TrackFileError) as e:
        read_tracks(p)
    assert e.value.line == 2
    assert str(e.value) == f"{p}:2: not UTF-8 text (byte 0xe9: invalid continuation byte)"


track_strategy = st.builds(
    lambda n, dt, t0, seed: (n, dt, t0, seed),
    st.integers(MIN_SAMPLES, 40), st.floats(0.001, 0.008), st.floats(-5, 50),
    st.integers(0, 2**31))


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(specs=st.lists(track_strategy, min_size=1, max_size=4),
       ids=st.lists(st.integers(0, 10_000), min_size=4, max_size=4, unique=True))
def test_write_read_round_trip(tmp_path, specs, ids):
    tracks = []
    for (n, dt, t0, seed), tid in zip(specs, ids, strict=False):
        rng = np.random.default_rng(seed)
        t = t0 + dt * np.arange(n) + rng.uniform(0, 0.2 * dt, n)
        # a random walk from a random start: steps of at most 5 cm (a ball's speeds;
        # the reader refuses moves beyond MAX_SPEED_MPS)
        xyz = rng.uniform(-5, 5, 3) + np.cumsum(rng.uniform(-0.05, 0.05, (n, 3)), axis=0)
        tracks.append(Track(tid, t, xyz))
    p = tmp_path / "rt.csv"
    write_tracks(p, tracks)
    back = read_tracks(p)
    assert [b.track_id for b in back] == [t.track_id for t in tracks]
    for a, b in zip(tracks, back, strict=True):
        np.testing.assert_allclose(b.t_s, a.t_s, atol=1e-9)
        np.testing.assert_allclose(b.xyz_m, a.xyz_m, atol=1e-6)
    assert [q.name for q in tmp_path.iterdir() if q.name.endswith(".tmp")] == []


def test_writer_refuses_what_the_reader_would_refuse(tmp_path):
    t = np.arange(12) * 0.005
    xyz = np.zeros((12, 3))
    bad_xyz = xyz.copy()
    bad_xyz[3, 1] = np.nan
    t_back = t.copy()
    t_back[5] = t_back[4]
    t_close = t.copy()
    t_close[6:] += 1e-9 - 0.005  # sample 6 a nanosecond after sample 5
    fast_xyz = xyz.copy()
    fast_xyz[6:, 0] = 10.0  # 10 m in 5 ms
    for tracks in ([Track(0, t, bad_xyz)], [Track(0, t_back, xyz)], [Track(0, t[:5], xyz[:5])],
                   [Track(0, t, xyz), Track(0, t, xyz)], [], [Track(0, t_close, xyz)],
                   [Track(0, t, fast_xyz)]):
        with pytest.raises(ValueError):
            write_tracks(tmp_path / "w.csv", tracks)
    assert not (tmp_path / "w.csv").exists()
    assert list(tmp_path.iterdir()) == []


def test_crossing_is_accurate_on_polynomial_motion():
    # y = 1 - 5 t + t^2 crosses 0 at t* = (5 - sqrt(21)) / 2; x, z cubic in t
    t = np.arange(0, 0.5, 0.01)
    xyz = np.stack([0.2 + t**3, 1 - 5 * t + t**2, 0.3 - 4.9 * t**2], 1)
    c = Track(0, t, xyz).crossing()
    ts = (5 - np.sqrt(21)) / 2
    # 10 ms samples: the local cubic is good to microseconds and micrometres
    assert c.t_s == pytest.approx(ts, abs=1e-5)
    assert c.x_m == pytest.approx(0.2 + ts**3, abs=1e-5)
    assert c.z_m == pytest.approx(0.3 - 4.9 * ts**2, abs=1e-5)


def test_crossing_needs_motion_toward_minus_y():
    t = np.arange(0, 0.2, 0.01)
    away = Track(0, t, np.stack([0 * t, -1 + 10 * t, 0 * t], 1))
    assert away.crossing() is None
    short = Track(0, t, np.stack([0 * t, 1 - 2 * t, 0 * t], 1))
    assert short.crossing() is None
    # touching zero exactly on a sample counts as crossing there
    y = 0.05 - 0.5 * t
    c = Track(0, t, np.stack([0 * t, y, 0 * t], 1)).crossing()
    assert c.t_s == pytest.approx(0.1, abs=1e-12)


def test_position_and_velocity_interpolation():
    t = np.arange(0, 0.3, 0.005)
    xyz = np.stack([0.1 + 2 * t, 3 - 8 * t, 0.2 + t - 4.9 * t**2], 1)
    tr = Track(4, t, xyz)
    assert tr.duration_s == pytest.approx(t[-1])
    np.testing.assert_allclose(tr.position_at(t[7]), xyz[7], atol=1e-12)
    tm = 0.1234
    np.testing.assert_allclose(tr.position_at(tm), [0.1 + 2 * tm, 3 - 8 * tm,
                                                    0.2 + tm - 4.9 * tm**2], atol=1e-5)
    np.testing.assert_allclose(tr.velocity_at(tm), [2, -8, 1 - 9.8 * tm], atol=3e-3)
    for bad in (-0.001, t[-1] + 0.001):
        with pytest.raises(ValueError):
            tr.position_at(bad)
        with pytest.raises(ValueError):
            tr.velocity_at(bad)


def _uniform(rate_hz: float, n: int = 40) -> str:
    return HEADER + "".join(f"0,{k / rate_hz:.9f},0.01,{2.0 - 0.05 * k:.4f},0.1\n"
                            for k in range(n))


def test_100_hz_is_accepted_and_99_hz_refused_naming_the_line(tmp_path):
    """SPEC section 9: any sample rate >= 100 Hz."""
    (tr,) = read_tracks(write(tmp_path, _uniform(100.0)))
    assert len(tr) == 40 and tr.t_s[-1] == pytest.approx(0.39)
    with pytest.raises(TrackFileError) as ei:
        read_tracks(write(tmp_path, _uniform(99.0)))
    assert ei.value.line == 2  # the track's first row
    assert "track 0 is sampled at 99.0 Hz (need >= 100 Hz)" in str(ei.value)
