"""The camera-vs-robot feedback delay (seed sections 5-6).

Two ways:

* from identification: dt = delay(H_camera) - delay(H_robot) (the camera path's extra
  latency; seed 170 - 35 = 135 ms); ``delay_from_identification``.
* from recorded tracks while the robot moves: a ball measured relative to the lens at
  capture time t is at ``p = m + lens(t)``; the product only knows the robot feedback r and
  the *delivery* time, so it forms ``p(dt) = m_i + r(t_i - dt) + offset`` for a candidate dt.
  Only the right dt makes every track a clean ballistic flight (X, Y linear, Z quadratic in
  time). ``delay_from_tracks`` scans dt, scores the summed squared residual of those
  per-track least-squares fits and refines the minimum by a parabola through its
  neighbours.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from core.calib.result import CalibrationError, CalibrationResult, judge

DELAY_BOUNDS_S = (0.0, 1.0)


@dataclass(frozen=True, slots=True)
class TrackRecord:
    """One track: delivery times t_s (n,), lens-relative measurements xyz_camera (n, 3)."""

    t_s: np.ndarray
    xyz_camera: np.ndarray


def delay_from_identification(camera_delay_s: float, robot_delay_s: float, *,
                              quality_s: float = 0.0) -> CalibrationResult:
    """dt = camera-path delay - robot delay (both from the phase-slope / second-order fits)."""
    dt = camera_delay_s - robot_delay_s
    return judge("camera_robot_delay_s", dt, quality_s, quality_unit="s", max_quality=0.02,
                 bounds=DELAY_BOUNDS_S,
                 details={"camera_delay_s": camera_delay_s, "robot_delay_s": robot_delay_s},
                 summary=f"camera-robot delay {dt * 1000:.1f} ms "
                         f"({camera_delay_s * 1000:.1f} - {robot_delay_s * 1000:.1f} ms)")


def _ballistic_residual(t: np.ndarray, p: np.ndarray) -> float:
    tt = t - t.mean()
    a1 = np.stack([np.ones_like(tt), tt], axis=1)
    a2 = np.stack([np.ones_like(tt), tt, tt * tt], axis=1)
    ss = 0.0
    for ax, a in ((0, a1), (1, a1), (2, a2)):
        coef, *_ = np.linalg.lstsq(a, p[:, ax], rcond=None)
        ss += float(np.sum((p[:, ax] - a @ coef) ** 2))
    return ss


def delay_from_tracks(tracks: Sequence[TrackRecord],
                      robot_at: Callable[[float], np.ndarray], *,
                      lens_offset_m: Sequence[float] = (0.0, 0.0, 0.12),
                      candidates_s: np.ndarray | None = None) -> CalibrationResult:
    """Scan candidate delays (default 0..400 ms in 2 ms steps) for the best ballistic fit."""
    usable = [tr for tr in tracks if len(tr.t_s) >= 6]
    if len(usable) < 1:
        raise CalibrationError("need at least one track with 6 or more measurements")
    cand = np.arange(0.0, 0.4001, 0.002) if candidates_s is None else np.asarray(candidates_s)
    off = np.asarray(lens_offset_m, dtype=np.float64)
    cost = np.zeros(cand.size)
    n_pts = sum(len(tr.t_s) for tr in usable)
    for j, dt in enumerate(cand):
        for tr in usable:
            r = np.array([robot_at(float(t) - dt) for t in tr.t_s])
            p = np.asarray(tr.xyz_camera) + r + off
            cost[j] += _ballistic_residual(np.asarray(tr.t_s), p)
    k = int(np.argmin(cost))
    est = float(cand[k])
    if 0 < k < cand.size - 1:
        y0, y1, y2 = cost[k - 1], cost[k], cost[k + 1]
        den = y0 - 2 * y1 + y2
        if den > 0:
            est = float(cand[k] + 0.5 * (y0 - y2) / den * (cand[k + 1] - cand[k]))
    rms = float(np.sqrt(cost[k] / n_pts))
    # how sharply the cost rises around the minimum: a flat cost (robot not moving) means
    # the delay is unobservable
    contrast = float((np.median(cost) - cost[k]) / max(cost[k], 1e-12))
    details = {"rms_m": rms, "contrast": contrast, "n_tracks": len(usable),
               "cost_min": float(cost[k]), "at_edge": k in (0, cand.size - 1)}
    if contrast < 0.5:
        return CalibrationResult("camera_robot_delay_s", est, rms, False,
                                 "delay not observable: the fit barely depends on it (move "
                                 "the robot during the recorded tracks)", "m rms", details)
    if k in (0, cand.size - 1):
        return CalibrationResult("camera_robot_delay_s", est, rms, False,
                                 "best delay at the edge of the scanned range "
                                 f"({cand[0]:g}-{cand[-1]:g} s)", "m rms", details)
    return judge("camera_robot_delay_s", est, rms, quality_unit="m rms", max_quality=0.05,
                 bounds=DELAY_BOUNDS_S, details=details,
                 summary=f"camera-robot delay {est * 1000:.1f} ms from {len(usable)} tracks")
