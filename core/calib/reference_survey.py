"""The reference markers' places, and the camera-robot delay with them, from a marker sweep
(the reference-survey procedure; ``core.calib.marker_sweep`` records the data).

Surveying two markers 4 m away to the millimetre with a tape is not what a booth can do, and
a marker off by e moves every lens fix by ~e. The robot surveys them instead: in the sweep
each marker m is seen from many lens positions L_i (the robot's reports through the
product's lens model, ``core.predict.measurements.lens_at``, at delivery - dt) along rays
d_im (the monocular pose's direction of its pixel set, ``core.pose.monocular``). For a
candidate dt each marker is the point nearest all its rays,

    P_m = argmin_P sum_i |(I - d d^T)(P - L_i)|^2
        = (sum_i (I - d d^T))^-1 sum_i (I - d d^T) L_i,

and dt is scanned (as ``core.calib.delay``) for the least mean squared ray miss: the wrong dt
puts the lens positions off along the sweep's changing direction of travel, which no single
point per marker can absorb. The places are taken at the best dt; that dt is the delay
(reported with them). Refused: a marker seen in fewer than MIN_SIGHTINGS images, a flat
scan (the robot did not move), rays missing their point by more than MAX_RMS_M, or places
the configuration would refuse (closer than 0.1 m, behind y = 0.5 m).
"""

from __future__ import annotations

import numpy as np

from core.calib.delay import (
    DELAY_BOUNDS_S,
    scan_sweep_delay,
    sweep_candidates,
    sweep_history,
    unobservable_or_edge,
)
from core.calib.result import CalibrationError, CalibrationResult
from core.config import RigConfig
from core.frames import BallFeatures

PARAMETER = "reference.markers_xyz_m"
MIN_SIGHTINGS = 50
#: rms ray miss (m) above which the survey is refused
MAX_RMS_M = 0.005
#: sightings used per marker at most (evenly thinned)
MAX_PER_MARKER = 300


def nearest_point(origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, float]:
    """(the point nearest the rays origins_i + s d_i (unit d), their rms miss)."""
    eye = np.eye(3)
    proj = eye[None] - dirs[:, :, None] * dirs[:, None, :]          # (n, 3, 3)
    # least squares (rays all from one place, a still robot, leave it unresolved along them)
    p = np.linalg.lstsq(proj.sum(axis=0), np.einsum("nij,nj->i", proj, origins),
                        rcond=None)[0]
    miss = np.einsum("nij,nj->ni", proj, p[None] - origins)
    return p, float(np.sqrt(np.mean(np.sum(miss**2, axis=1))))


def survey_markers(sightings: np.ndarray, reports: np.ndarray, cfg: RigConfig, *,
                   candidates_s: np.ndarray | None = None) -> CalibrationResult:
    """The markers' places from a sweep's ``sightings`` (k, 7: delivery time, marker, col,
    row, m00, w_bb, h_bb) and ``reports`` (m, 4) (module docstring). Candidates default
    0..400 ms in 10 ms steps, then 2 ms steps within 12 ms of the best."""
    from core.pose.monocular import PoseEstimator
    from core.predict.measurements import lens_at

    sightings = np.asarray(sightings, dtype=np.float64).reshape(-1, 7)
    reports = np.asarray(reports, dtype=np.float64).reshape(-1, 4)
    if not (np.isfinite(sightings).all() and np.isfinite(reports).all()):
        raise CalibrationError("the sweep's sightings or reports are not finite")
    hist = sweep_history(reports)
    n_markers = len(cfg.reference.markers_xyz_m)
    cand = sweep_candidates(candidates_s)
    t0, t1 = reports[0, 0], reports[-1, 0]
    pose = PoseEstimator(cfg)
    pose.radius_m = cfg.reference.radius_m
    per_marker: list[tuple[np.ndarray, np.ndarray]] = []   # (delivery times, unit rays)
    for m in range(n_markers):
        s = sightings[(sightings[:, 1] == m) & (sightings[:, 0] - cand.max() >= t0)
                      & (sightings[:, 0] - cand.min() <= t1)]
        if len(s) < MIN_SIGHTINGS:
            raise CalibrationError(f"marker {m} seen in only {len(s)} image(s) of the sweep "
                                   f"(need {MIN_SIGHTINGS}: is it in view, in its colour "
                                   "band, within ~0.3 m of its configured place?)")
        if len(s) > MAX_PER_MARKER:
            s = s[np.linspace(0, len(s) - 1, MAX_PER_MARKER).round().astype(int)]
        dirs = []
        for row in s:
            f = BallFeatures(m00=row[4], col_c=row[2], row_c=row[3], w_bb_px=row[5],
                             h_bb_px=row[6])
            xyz = np.asarray(pose.estimate(f, float(row[0])).xyz_camera, dtype=np.float64)
            dirs.append(xyz / np.linalg.norm(xyz))
        per_marker.append((s[:, 0], np.asarray(dirs)))

    def fit(dt: float) -> tuple[list[np.ndarray], float]:
        places, ss, n = [], 0.0, 0
        for t, dirs in per_marker:
            lens = np.array([lens_at(float(ti) - dt, hist, cfg) for ti in t])
            p, rms = nearest_point(lens, dirs)
            places.append(p)
            ss += rms**2 * len(t)
            n += len(t)
        return places, ss / n

    est, k, contrast, _ = scan_sweep_delay(lambda dt: fit(dt)[1], candidates_s)
    places, ms = fit(est)
    rms = float(np.sqrt(ms))
    value = tuple(tuple(round(float(v), 4) for v in p) for p in places)
    details = {"delay_s": est, "rms_m": rms, "contrast": contrast,
               "n_sightings": [len(t) for t, _ in per_marker],
               "at_edge": k in (0, cand.size - 1)}
    bad = unobservable_or_edge(cand, k, contrast, est, rms, "m rms", details,
                                "the robot must move while the markers are in view")
    if bad is not None:
        return CalibrationResult(PARAMETER, value, rms, False, bad.reason, "m rms", details)
    try:
        type(cfg.reference).model_validate({**cfg.reference.model_dump(),
                                            "markers_xyz_m": value})
    except ValueError as err:
        return CalibrationResult(PARAMETER, value, rms, False,
                                 f"the surveyed places would be refused: {err}", "m rms",
                                 details)
    if not DELAY_BOUNDS_S[0] <= est <= DELAY_BOUNDS_S[1]:
        return CalibrationResult(PARAMETER, value, rms, False,
                                 f"implausible delay {est:.3f} s", "m rms", details)
    if not rms <= MAX_RMS_M:
        return CalibrationResult(PARAMETER, value, rms, False,
                                 f"poor quality: the rays miss their markers by "
                                 f"{rms * 1000:.1f} mm rms (limit {MAX_RMS_M * 1000:g} mm)",
                                 "m rms", details)
    where = "; ".join(f"{m}: ({', '.join(f'{v:.3f}' for v in p)})" for m, p in enumerate(value))
    return CalibrationResult(PARAMETER, value, rms, True,
                             f"markers at {where} m (rays rms {rms * 1000:.1f} mm; "
                             f"camera-robot delay {est * 1000:.1f} ms)", "m rms", details)
