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
* from the fixed reference markers while the robot moves (``[reference]``; the procedure's
  sweep is ``core.calib.marker_sweep``): each image's lens position L_i measured from the
  markers in it (``core.pose.reference``, no robot report involved) against the lens the
  reports give for a candidate dt,

      cost(dt) = mean_i |L_i - lens_at(t_deliv,i - dt)|^2

  (``core.predict.measurements.lens_at``: the reports through the camera rod, plus the lens
  offset: the product's own lens model); ``delay_from_markers`` scans dt the same way. The
  minimum's rms is the lens model's error left (the rod model's, the offset's and the
  markers' own).
"""

from __future__ import annotations

import math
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


def delay_from_report(report: dict) -> CalibrationResult:
    """camera_robot_delay_s from an identification report (``core.ident.report``): per
    axis the phase slope of H_camera / H_robot (the robot dynamics cancel; the H_camera
    second-order fit is pulled by the rod resonance), averaged over the axes. Its quality
    (s) is the larger of the axes' spread and the slope fit's phase residual as a delay at
    the band's top (rms_deg / (360 f_hi)): before, no quality was given, so any delay in
    the bounds was accepted. ValueError for what is not such a report."""
    try:
        axes = list(report["axes"].values())
        d = [float(a["camera_robot_delay_s"]) for a in axes]
        rob = [float(a["H_robot"]["delay_s"]) for a in axes]
        fits = [a["camera_robot_delay_fit"] for a in axes]
        rms = [float(f["rms_deg"]) for f in fits]
        bands = [(float(f["band_hz"][0]), float(f["band_hz"][1])) for f in fits]
    except (KeyError, TypeError, AttributeError, ValueError, IndexError):
        raise ValueError("not an identification report (axes with camera_robot_delay_s, "
                         "H_robot.delay_s and camera_robot_delay_fit)") from None
    for rms_deg, (f_lo, f_hi) in zip(rms, bands, strict=True):
        # (a band top of 0 divided by zero below; a negative one or residual made the
        # quality negative, and any delay was accepted)
        if not (0 <= f_lo < f_hi and f_hi > 0):
            raise ValueError(f"not an identification report: camera_robot_delay_fit.band_hz "
                             f"[{f_lo:g}, {f_hi:g}] must be 0 <= low < high")
        if not rms_deg >= 0:
            raise ValueError(f"not an identification report: camera_robot_delay_fit.rms_deg "
                             f"{rms_deg:g} must be >= 0")
    resid = [r / (360.0 * hi) for r, (_, hi) in zip(rms, bands, strict=True)]
    vals = [*d, *rob, *resid]
    if not axes or not all(math.isfinite(v) for v in vals):
        raise ValueError("the identification report has no axis with finite delays")
    dt, r = float(np.mean(d)), float(np.mean(rob))
    quality = max(float(np.ptp(d)), max(resid))
    res = delay_from_identification(r + dt, r, quality_s=quality)
    res.details["axes"] = len(axes)
    return res


def _ballistic_residual(t: np.ndarray, p: np.ndarray) -> float:
    tt = t - t.mean()
    a1 = np.stack([np.ones_like(tt), tt], axis=1)
    a2 = np.stack([np.ones_like(tt), tt, tt * tt], axis=1)
    ss = 0.0
    for ax, a in ((0, a1), (1, a1), (2, a2)):
        coef, *_ = np.linalg.lstsq(a, p[:, ax], rcond=None)
        ss += float(np.sum((p[:, ax] - a @ coef) ** 2))
    return ss


def scan_minimum(cand: np.ndarray, cost: np.ndarray) -> tuple[float, int, float]:
    """(estimate, index, contrast) of a scanned cost: the smallest candidate refined by a
    parabola through its neighbours; contrast = (median - min) / min, how sharply the cost
    rises around it (small: the delay is not observable)."""
    k = int(np.argmin(cost))
    est = float(cand[k])
    if 0 < k < cand.size - 1:
        y0, y1, y2 = cost[k - 1], cost[k], cost[k + 1]
        den = y0 - 2 * y1 + y2
        if den > 0:
            est = float(cand[k] + 0.5 * (y0 - y2) / den * (cand[k + 1] - cand[k]))
    contrast = float((np.median(cost) - cost[k]) / max(cost[k], 1e-12))
    return est, k, contrast


def unobservable_or_edge(cand: np.ndarray, k: int, contrast: float, est: float,
                          quality: float, unit: str, details: dict,
                          what_moves: str) -> CalibrationResult | None:
    """The refusal of a scan whose minimum is flat or at the edge of the range, else None."""
    if contrast < 0.5:
        return CalibrationResult("camera_robot_delay_s", est, quality, False,
                                 "delay not observable: the fit barely depends on it "
                                 f"({what_moves})", unit, details)
    if k in (0, cand.size - 1):
        return CalibrationResult("camera_robot_delay_s", est, quality, False,
                                 "best delay at the edge of the scanned range "
                                 f"({cand[0]:g}-{cand[-1]:g} s)", unit, details)
    return None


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
    est, k, contrast = scan_minimum(cand, cost)
    rms = float(np.sqrt(cost[k] / n_pts))
    details = {"rms_m": rms, "contrast": contrast, "n_tracks": len(usable),
               "cost_min": float(cost[k]), "at_edge": k in (0, cand.size - 1)}
    bad = unobservable_or_edge(cand, k, contrast, est, rms, "m rms", details,
                                "move the robot during the recorded tracks")
    if bad is not None:
        return bad
    return judge("camera_robot_delay_s", est, rms, quality_unit="m rms", max_quality=0.05,
                 bounds=DELAY_BOUNDS_S, details=details,
                 summary=f"camera-robot delay {est * 1000:.1f} ms from {len(usable)} tracks")


#: Lens fixes used at most (evenly thinned): the scan's cost is this times the candidates.
MAX_FIXES = 400
#: A marker-delay estimate is refused when the lens model misses the markers' fixes by
#: more than this (rms): a wrong lens offset, a mis-surveyed marker.
MAX_MARKER_RMS_M = 0.01


#: A sweep's delay candidates: 0..400 ms in 10 ms steps, then 2 ms within 12 ms of the best.
SWEEP_CANDIDATES_S = np.arange(0.0, 0.4001, 0.01)
FINE_STEPS_S = np.arange(-0.012, 0.0121, 0.002)


def sweep_history(reports: np.ndarray):
    """A ``RobotHistory`` holding every report (m, 4: time, paddle xyz) of a sweep
    (CalibrationError when there are fewer than 10)."""
    from core.predict.measurements import RobotHistory

    if len(reports) < 10:
        raise CalibrationError(f"only {len(reports)} robot report(s) in the sweep")
    hist = RobotHistory(maxlen_s=max(reports[-1, 0] - reports[0, 0], 0.0) + 1.0)
    for r in reports:
        hist.add(float(r[0]), r[1:])
    return hist


def sweep_candidates(candidates_s: np.ndarray | None) -> np.ndarray:
    """The delays a sweep's scan tries: ``candidates_s``, or SWEEP_CANDIDATES_S."""
    return SWEEP_CANDIDATES_S if candidates_s is None else np.asarray(candidates_s)


def scan_sweep_delay(cost_of: Callable[[float], float], candidates_s: np.ndarray | None
                     ) -> tuple[float, int, float, float]:
    """(estimate, index into ``sweep_candidates(candidates_s)``, contrast, the least cost of
    the grid the estimate came from) of ``cost_of(dt)`` scanned over the candidates (the
    default ones then refined on FINE_STEPS_S about the best inside the range; the contrast
    and the index are the first scan's, for the observability and edge checks)."""
    cand = sweep_candidates(candidates_s)
    cost = np.array([cost_of(float(dt)) for dt in cand])
    est, k, contrast = scan_minimum(cand, cost)
    best = float(cost[k])
    if candidates_s is None and 0 < k < cand.size - 1:
        fine = cand[k] + FINE_STEPS_S
        fine = fine[(fine >= cand.min()) & (fine <= cand.max())]
        fcost = np.array([cost_of(float(dt)) for dt in fine])
        est, kf, _ = scan_minimum(fine, fcost)
        best = float(fcost[kf])
    return est, k, contrast, best


def delay_from_markers(fixes: np.ndarray, reports: np.ndarray, cfg, *,
                       candidates_s: np.ndarray | None = None) -> CalibrationResult:
    """camera_robot_delay_s from the markers' lens fixes (n, 4: delivery time, lens xyz) and
    the robot's reports (m, 4: report time, paddle xyz) of one sweep (module docstring).
    Candidates default 0..400 ms in 10 ms steps, then 2 ms steps within 12 ms of the best
    (the observability and edge checks on the first scan, the estimate from the second).
    ``cfg``: the rig (its lens model)."""
    from core.predict.measurements import lens_at

    fixes = np.asarray(fixes, dtype=np.float64).reshape(-1, 4)
    reports = np.asarray(reports, dtype=np.float64).reshape(-1, 4)
    if not (np.isfinite(fixes).all() and np.isfinite(reports).all()):
        raise CalibrationError("the sweep's fixes or reports are not finite")
    cand = sweep_candidates(candidates_s)
    hist = sweep_history(reports)
    t0, t1 = reports[0, 0], reports[-1, 0]
    # the fixes every candidate can place (the reports cover t - dt for all dt)
    ok = (fixes[:, 0] - cand.max() >= t0) & (fixes[:, 0] - cand.min() <= t1)
    use = fixes[ok]
    if len(use) < 20:
        raise CalibrationError(f"only {len(use)} image(s) with both markers in view inside "
                               "the robot's reports (need 20: are the markers in view?)")
    if len(use) > MAX_FIXES:
        use = use[np.linspace(0, len(use) - 1, MAX_FIXES).round().astype(int)]

    def cost_of(dt: float) -> float:
        lens = np.array([lens_at(float(t) - dt, hist, cfg) for t in use[:, 0]])
        return float(np.mean(np.sum((use[:, 1:] - lens) ** 2, axis=1)))

    est, k, contrast, best = scan_sweep_delay(cost_of, candidates_s)
    rms = float(np.sqrt(best))
    details = {"rms_m": rms, "contrast": contrast, "n_fixes": len(use),
               "n_reports": len(reports), "at_edge": k in (0, cand.size - 1)}
    bad = unobservable_or_edge(cand, k, contrast, est, rms, "m rms", details,
                                "the robot must move while the markers are in view")
    if bad is not None:
        return bad
    return judge("camera_robot_delay_s", est, rms, quality_unit="m rms",
                 max_quality=MAX_MARKER_RMS_M, bounds=DELAY_BOUNDS_S, details=details,
                 summary=f"camera-robot delay {est * 1000:.1f} ms from {len(use)} marker "
                         f"fixes (lens model rms {rms * 1000:.1f} mm)")
