"""Track files (SPEC section 9): ground-truth ball-centre positions, robot frame.

Format: CSV with the header ``track_id,t,x,y,z`` (s, m); the rows of one track are
contiguous and in time order; any sample rate >= 100 Hz. ``read_tracks`` refuses a
malformed file with ``TrackFileError`` ("<file>:<line>: <reason>"): wrong header, missing or
extra columns, a non-numeric or non-finite value, a non-integer or negative track id, time
not strictly increasing within a track, a track id that reappears after another track, a
track with fewer than ``MIN_SAMPLES`` samples or a mean sample rate below ``MIN_RATE_HZ``,
and a file with no tracks. Blank lines are ignored. ``write_tracks`` writes atomically
(temp file in the same directory + rename) and refuses tracks the reader would refuse.

``Track.crossing()`` is the evaluation's ground truth t* (SPEC section 2): the first
crossing of Y = 0 moving toward -Y, found on the local piecewise cubic (modified Akima) that
``position_at`` also uses.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import Akima1DInterpolator
from scipy.optimize import brentq

from core.io.atomic import atomic_write_text

HEADER = ("track_id", "t", "x", "y", "z")
MIN_SAMPLES = 10
MIN_RATE_HZ = 100.0
#: The largest gap between two samples of a track (s): the recorded tracks have dropouts
#: of up to 56 ms; beyond this the interpolated flight between them is made up.
MAX_GAP_S = 0.1
#: The largest |coordinate| (m) a ball in a table-tennis hall can have.
MAX_ABS_M = 100.0
#: The closest two samples of a track may be (s): 1 MHz, beyond any camera (the file
#: keeps t to 1 ns). Closer, the interpolation's slopes overflow: 1e-300 s gave NaN
#: positions.
MIN_STEP_S = 1e-6
#: The fastest a track may move from one sample to the next (m/s): a smash is ~30 m/s, a
#: tracker's outlier sample at 1 kHz a few hundred; beyond this the samples are not a ball.
MAX_SPEED_MPS = 1000.0
#: The most digits a track_id may have (int()'s own limit is 4300).
MAX_ID_DIGITS = 18
# ASCII digits only (\d would take Arabic-Indic or full-width digits as numbers)
_NUMBER = re.compile(r"^[+-]?([0-9]+(\.[0-9]*)?|\.[0-9]+)([eE][+-]?[0-9]+)?$")
_INT = re.compile(r"^[+]?[0-9]+$")
_NONFINITE = {"nan", "+nan", "-nan", "inf", "+inf", "-inf", "infinity", "+infinity",
              "-infinity"}


class TrackFileError(ValueError):
    """A track file was refused. ``line``: 1-based line number (0: the file as a whole)."""

    def __init__(self, path: str | Path, line: int, reason: str) -> None:
        self.path = str(path)
        self.line = int(line)
        self.reason = reason
        where = f"{self.path}:{self.line}" if self.line > 0 else self.path
        super().__init__(f"{where}: {reason}")


@dataclass(frozen=True)
class Crossing:
    """Where and when a ball centre crosses the impact plane Y = 0 (s, m)."""

    t_s: float
    x_m: float
    z_m: float


@dataclass
class Track:
    """One ball track: sample times t_s (N,) strictly increasing and positions xyz_m (N, 3),
    robot frame."""

    track_id: int
    t_s: np.ndarray
    xyz_m: np.ndarray

    def __post_init__(self) -> None:
        self.track_id = int(self.track_id)
        self.t_s = np.asarray(self.t_s, dtype=np.float64).reshape(-1)
        self.xyz_m = np.asarray(self.xyz_m, dtype=np.float64).reshape(-1, 3)
        if len(self.t_s) != len(self.xyz_m):
            raise ValueError(f"track {self.track_id}: {len(self.t_s)} times but "
                             f"{len(self.xyz_m)} positions")
        self._interp: Akima1DInterpolator | None = None

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if len(self.t_s) else 0.0

    def _spline(self) -> Akima1DInterpolator:
        if self._interp is None:
            if len(self.t_s) < 2:
                raise ValueError(f"track {self.track_id}: needs >= 2 samples to interpolate")
            # modified Akima: piecewise cubic that does not ring at a bounce's kink
            self._interp = Akima1DInterpolator(self.t_s, self.xyz_m, axis=0, method="makima")
        return self._interp

    def _check_time(self, t_s: float) -> float:
        t = float(t_s)
        if not (self.t_s[0] <= t <= self.t_s[-1]):
            raise ValueError(f"track {self.track_id}: t={t:.6f} s outside "
                             f"[{self.t_s[0]:.6f}, {self.t_s[-1]:.6f}] s")
        return t

    def position_at(self, t_s: float) -> np.ndarray:
        """Ball centre (3,) at ``t_s`` (piecewise-cubic modified-Akima interpolation);
        ValueError outside the track's time span."""
        return np.asarray(self._spline()(self._check_time(t_s)), dtype=np.float64)

    def velocity_at(self, t_s: float) -> np.ndarray:
        """Derivative of ``position_at`` (m/s), (3,)."""
        return np.asarray(self._spline()(self._check_time(t_s), 1), dtype=np.float64)

    def crossing(self) -> Crossing | None:
        """First crossing of Y = 0 moving toward -Y (y[i] >= 0 > y[i+1]), or None.

        t* is the root of y(t) inside [t_i, t_i+1] on the same local piecewise cubic as
        ``position_at`` (modified Akima: each interval's cubic uses its four neighbouring
        samples, and a kink such as a bounce does not make it ring); x*, z* are that cubic
        at t*. Brent's method to 1e-12 s.
        """
        y = self.xyz_m[:, 1]
        idx = np.flatnonzero((y[:-1] >= 0) & (y[1:] < 0))
        if len(idx) == 0:
            return None
        i = int(idx[0])
        ta, tb = float(self.t_s[i]), float(self.t_s[i + 1])
        if y[i] == 0:
            t = ta
        elif len(self.t_s) < 3:  # two samples: straight line
            t = ta + (tb - ta) * float(y[i] / (y[i] - y[i + 1]))
        else:
            sp = self._spline()
            t = float(brentq(lambda q: float(sp(q)[1]), ta, tb, xtol=1e-12, rtol=1e-14))
        p = self.position_at(t)
        return Crossing(t, float(p[0]), float(p[2]))


# --------------------------------------------------------------------------------- reading
def _check_track(path, first_line: int, tid: int, t: list[float],
                 lines: list[int] | None = None, xyz=None) -> None:
    """Refuse a track with too few samples or too low a rate (named at its first line), or
    a gap, samples closer than MIN_STEP_S or (``xyz`` given) a move faster than
    MAX_SPEED_MPS (named at the line of the later sample; ``lines``: each sample's line)."""
    n = len(t)
    if n < MIN_SAMPLES:
        raise TrackFileError(path, first_line,
                             f"track {tid} has {n} samples (need >= {MIN_SAMPLES})")
    rate = (n - 1) / (t[-1] - t[0])
    if rate < MIN_RATE_HZ * (1 - 1e-9):
        raise TrackFileError(path, first_line, f"track {tid} is sampled at {rate:.1f} Hz "
                             f"(need >= {MIN_RATE_HZ:.0f} Hz)")
    def step_error(k: int, what: str, limit: str) -> TrackFileError:
        """The step from sample k to k + 1, named at the later sample's line."""
        return TrackFileError(path, first_line if lines is None else lines[k + 1],
                              f"track {tid} {what} between the samples at t = {t[k]!r} and "
                              f"{t[k + 1]!r} s ({limit})")

    gaps = np.diff(t)
    k = int(np.argmax(gaps))
    if gaps[k] > MAX_GAP_S:
        raise step_error(k, f"has a {gaps[k]:.3f} s gap", f"at most {MAX_GAP_S} s")
    k = int(np.argmin(gaps))
    if gaps[k] < MIN_STEP_S:
        raise step_error(k, f"has a step of {gaps[k]:.3g} s", f"at least {MIN_STEP_S:g} s")
    if xyz is not None:
        speed = np.linalg.norm(np.diff(np.asarray(xyz, dtype=np.float64), axis=0),
                               axis=1) / gaps
        k = int(np.argmax(speed))
        if speed[k] > MAX_SPEED_MPS:
            raise step_error(k, f"moves {speed[k]:.3g} m/s",
                             f"a ball: at most {MAX_SPEED_MPS:.0f} m/s")


def read_tracks(path: str | Path) -> list[Track]:
    """Read a SPEC section 9 track file; raise TrackFileError naming the line and reason."""
    p = Path(path)
    name = str(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise TrackFileError(name, 0, "no such file") from None
    except OSError as err:
        raise TrackFileError(name, 0, f"cannot read: {err.strerror or err}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:  # the line of the first byte that is not UTF-8
        line = raw.count(b"\n", 0, err.start) + 1
        raise TrackFileError(name, line, f"not UTF-8 text (byte 0x{raw[err.start]:02x}: "
                                         f"{err.reason})") from None
    # lines end at \n, \r\n or \r only (str.splitlines also breaks at form feeds and
    # U+2028, which would shift every later line number)
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    first = next((k for k, ln in enumerate(lines) if ln.strip()), None)
    if first is None:
        raise TrackFileError(name, 1, "empty file: no tracks")
    header = tuple(c.strip().lower() for c in lines[first].split(","))
    if header != HEADER:
        raise TrackFileError(name, first + 1, f"header must be '{','.join(HEADER)}', got "
                             f"'{lines[first].strip()}'")
    tracks: list[Track] = []
    seen: set[int] = set()
    cur_id: int | None = None
    cur_first = 0
    cur_t: list[float] = []
    cur_xyz: list[tuple[float, float, float]] = []
    cur_lines: list[int] = []

    def close() -> None:
        if cur_id is not None:
            _check_track(name, cur_first, cur_id, cur_t, cur_lines, cur_xyz)
            tracks.append(Track(cur_id, np.array(cur_t), np.array(cur_xyz)))

    for k in range(first + 1, len(lines)):
        raw = lines[k]
        if not raw.strip():
            continue
        ln = k + 1
        cells = [c.strip() for c in raw.split(",")]
        if len(cells) != len(HEADER):
            what = "missing" if len(cells) < len(HEADER) else "extra"
            raise TrackFileError(name, ln, f"{what} columns: expected {len(HEADER)} "
                                 f"({','.join(HEADER)}), got {len(cells)}")
        if not _INT.match(cells[0]):
            raise TrackFileError(name, ln, f"track_id '{cells[0]}' is not a non-negative "
                                 "integer")
        digits = len(cells[0].lstrip("+"))
        if digits > MAX_ID_DIGITS:
            raise TrackFileError(name, ln, f"track_id '{cells[0][:24]}...' has {digits} "
                                 f"digits (at most {MAX_ID_DIGITS})")
        vals = []
        for col, cell in zip(HEADER[1:], cells[1:], strict=True):
            if cell.lower() in _NONFINITE:
                raise TrackFileError(name, ln, f"{col} is not finite ('{cell}')")
            if not _NUMBER.match(cell):
                raise TrackFileError(name, ln, f"{col} '{cell}' is not a number")
            v = float(cell)
            if not math.isfinite(v):
                raise TrackFileError(name, ln, f"{col} is not finite ('{cell}')")
            if col != "t" and abs(v) > MAX_ABS_M:
                raise TrackFileError(name, ln, f"{col} = {cell} m is not a ball position "
                                     f"(|{col}| <= {MAX_ABS_M:.0f} m)")
            vals.append(v)
        tid = int(cells[0])
        if tid != cur_id:
            if tid in seen:
                raise TrackFileError(name, ln, f"track {tid} reappears after another track "
                                     "(rows of one track must be contiguous)")
            close()
            seen.add(tid)
            cur_id, cur_first, cur_t, cur_xyz, cur_lines = tid, ln, [], [], []
        elif vals[0] <= cur_t[-1]:
            how = "repeats" if vals[0] == cur_t[-1] else "goes backwards"
            raise TrackFileError(name, ln, f"time {how} in track {tid} "
                                 f"({vals[0]!r} after {cur_t[-1]!r})")
        cur_t.append(vals[0])
        cur_xyz.append((vals[1], vals[2], vals[3]))
        cur_lines.append(ln)
    close()
    if not tracks:
        raise TrackFileError(name, first + 2, "no tracks (header only)")
    return tracks


# --------------------------------------------------------------------------------- writing
def _validate_for_writing(tracks: list[Track]) -> None:
    ids = [t.track_id for t in tracks]
    if not tracks:
        raise ValueError("no tracks to write")
    if len(set(ids)) != len(ids):
        raise ValueError("track ids must be unique")
    for tr in tracks:
        if tr.track_id < 0:
            raise ValueError(f"track {tr.track_id}: id must be >= 0")
        if not (np.isfinite(tr.t_s).all() and np.isfinite(tr.xyz_m).all()):
            raise ValueError(f"track {tr.track_id}: NaN or infinite values")
        if len(tr) and float(np.abs(tr.xyz_m).max()) > MAX_ABS_M:
            raise ValueError(f"track {tr.track_id}: a position beyond {MAX_ABS_M:.0f} m")
        if len(tr) >= 2 and not (np.diff(tr.t_s) > 0).all():
            raise ValueError(f"track {tr.track_id}: time is not strictly increasing")
        try:
            _check_track("<write>", 0, tr.track_id, list(tr.t_s), xyz=tr.xyz_m)
        except TrackFileError as err:
            raise ValueError(err.reason) from None


def write_tracks(path: str | Path, tracks: list[Track]) -> None:
    """Write tracks in the SPEC section 9 format (t to 1 ns, positions to 1 um) atomically."""
    _validate_for_writing(tracks)
    p = Path(path)
    parts = [",".join(HEADER) + "\n"]
    for tr in tracks:
        tid = tr.track_id
        parts.extend(f"{tid},{t:.9f},{x:.6f},{y:.6f},{z:.6f}\n"
                     for t, (x, y, z) in zip(tr.t_s.tolist(), tr.xyz_m.tolist(), strict=True))
    atomic_write_text(p, "".join(parts))
