"""Table height Z_table from the bounces of recorded ball tracks (seed section 6).

Per track (t, z of the ball centre, robot frame): a bounce is where the vertical velocity
flips from down to up. Around each flip a parabola z = a t^2 + b t + c (gravity-like,
a < 0) is fitted to the points before and, separately, to the points after; the contact
instant is where the two parabolas meet (the lower root of their difference inside the
gap), and the contact height minus the ball radius is the table surface:

    Z_table = z_contact - r_ball

A side of 2 points gets a parabola with gravity's curvature (a = -g/2: the vertical drag
and lift change the extrapolation over the few ms to the contact by under a millimetre); a
bounce with a side of fewer, or whose parabolas do not meet inside the gap, is left out and
counted (``details["dropped_bounces"]``). Before, the lowest measured centre stood in for
it: biased upward by up to a sample's fall, always upward, so the spread check could not
see it (tracks entering view 1-3 samples before the contact: every bounce 0.4-15 mm high,
the table 6 mm high, accepted). The estimate is the median over bounces; the quality is the
median absolute deviation (m) of the per-bounce values.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from core.calib.result import CalibrationError, CalibrationResult, judge
from core.frames import GRAVITY_MPS2

#: Plausible table-surface heights in the robot frame (m).
TABLE_Z_BOUNDS_M = (-1.0, 0.3)


def _bounce_indices(t: np.ndarray, z: np.ndarray, min_speed: float = 0.5) -> list[int]:
    """Indices of local minima where dz/dt goes from < 0 to > 0 with a clear kink."""
    vz = np.diff(z) / np.diff(t)
    out = []
    for i in range(1, len(vz)):
        if vz[i - 1] < -min_speed and vz[i] > min_speed:
            out.append(i)
    return out


def _parabola(t: np.ndarray, z: np.ndarray) -> np.ndarray | None:
    """z(t) coefficients (highest first): fitted from 3 or more points, with gravity's
    curvature from 2, None from fewer."""
    if len(t) >= 3:
        return np.polyfit(t, z, 2)
    if len(t) == 2:
        b, c = np.polyfit(t, z + 0.5 * GRAVITY_MPS2 * t * t, 1)
        return np.array([-0.5 * GRAVITY_MPS2, b, c])
    return None


def bounce_heights(t_s: np.ndarray, z_m: np.ndarray, *, window: int = 8,
                   dropped: list | None = None) -> list[float]:
    """Ball-centre heights at contact for every bounce in one track; a bounce that gives
    none (module docstring) is appended to ``dropped`` (its index) when given."""
    t = np.asarray(t_s, dtype=np.float64)
    z = np.asarray(z_m, dtype=np.float64)
    if t.shape != z.shape or t.ndim != 1:
        raise CalibrationError("track t and z must be 1-D arrays of equal length")
    if np.any(np.diff(t) <= 0):
        raise CalibrationError("track times must increase")
    heights = []
    for i in _bounce_indices(t, z):
        # the sample at the minimum may be just before or after contact: use the side
        # of the kink it belongs to by leaving it out of both fits
        tb, zb = t[max(0, i - window):i], z[max(0, i - window):i]
        ta, za = t[i + 1:min(len(t), i + 1 + window)], z[i + 1:min(len(t), i + 1 + window)]
        pb, pa = _parabola(tb, zb), _parabola(ta, za)
        zc = None
        if pb is not None and pa is not None:
            roots = np.roots(pb - pa)
            roots = roots[np.isreal(roots)].real
            lo, hi = t[i - 1], t[i + 1]
            inside = roots[(roots >= lo) & (roots <= hi)]
            if inside.size:
                tc = float(inside[np.argmin(np.polyval(pb, inside))])
                zc = float(np.polyval(pb, tc))
        if zc is None:
            if dropped is not None:
                dropped.append(i)
            continue
        heights.append(zc)
    return heights


def table_height(tracks: Sequence[tuple[np.ndarray, np.ndarray]], ball_radius_m: float, *,
                 max_spread_m: float = 0.01, min_bounces: int = 2) -> CalibrationResult:
    """Z_table from tracks [(t_s, z_m), ...] of ball-centre heights (robot frame)."""
    per: list[float] = []
    dropped: list[int] = []
    for t, z in tracks:
        if len(t) < 5:
            continue
        per.extend(bounce_heights(t, z, dropped=dropped))
    if len(per) < min_bounces:
        why = (f" ({len(dropped)} more seen too briefly about the contact to place it)"
               if dropped else "")
        raise CalibrationError(
            f"found {len(per)} bounce(s) in {len(tracks)} track(s){why}; need at least "
            f"{min_bounces} (record tracks that bounce on the table)")
    vals = np.asarray(per) - ball_radius_m
    est = float(np.median(vals))
    mad = float(np.median(np.abs(vals - est)))
    return judge("table_z_m", est, mad, quality_unit="m (MAD)", max_quality=max_spread_m,
                 bounds=TABLE_Z_BOUNDS_M,
                 details={"n_bounces": len(per), "dropped_bounces": len(dropped),
                          "per_bounce_m": vals.tolist()},
                 summary=f"Z_table {est:.4f} m from {len(per)} bounces")


def tracks_from_csv(path: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """Read a SPEC section 9 track CSV (track_id,t,x,y,z) into [(t, z), ...] with the
    product's track reader (``core.io.tracks.read_tracks``: the same rules, and an error
    naming the line and reason, as CalibrationError)."""
    from core.io.tracks import TrackFileError, read_tracks

    try:
        tracks = read_tracks(path)
    except TrackFileError as err:
        raise CalibrationError(str(err)) from None
    return [(tr.t_s, tr.xyz_m[:, 2]) for tr in tracks]
