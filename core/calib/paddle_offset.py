"""The camera-to-paddle offset (lens centre minus paddle centre, robot frame).

A ball is held at a known position ``ball_xyz_robot`` (e.g. a fixture on the table whose
robot-frame position is surveyed); the robot visits several positions r_i (its reported
paddle centre) and the camera measures the ball relative to the lens, m_i. Then

    ball = r_i + offset + m_i   ->   offset_i = ball - r_i - m_i

The estimate is the mean over the poses; the quality is the rms scatter of offset_i (m).
Visiting several poses averages the measurement noise and reveals a wrong lambda_p or
optical axis (the scatter grows with the ball's image position).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from core.calib.result import CalibrationError, CalibrationResult, judge

OFFSET_BOUNDS_M = (-0.5, 0.5)
#: robot poses (paddle centre, robot frame, m) the procedure visits by default: around the
#: park position, spread sideways and in height so a wrong lambda_p or axis shows
SURVEY_POSES_M = ((0.0, 0.0, 0.2), (0.1, 0.0, 0.15), (-0.1, 0.0, 0.25), (0.05, 0.0, 0.1),
                  (-0.05, 0.0, 0.2))


def paddle_offset(ball_xyz_robot: Sequence[float], robot_xyz: np.ndarray,
                  measured_xyz_camera: np.ndarray, *, max_scatter_m: float = 0.01
                  ) -> CalibrationResult:
    r = np.atleast_2d(np.asarray(robot_xyz, dtype=np.float64))
    m = np.atleast_2d(np.asarray(measured_xyz_camera, dtype=np.float64))
    b = np.asarray(ball_xyz_robot, dtype=np.float64).reshape(3)
    if r.shape != m.shape or r.shape[1] != 3:
        raise CalibrationError(f"robot positions {r.shape} and measurements {m.shape} must "
                               "both be (n, 3)")
    ok = np.all(np.isfinite(r), axis=1) & np.all(np.isfinite(m), axis=1)
    if ok.sum() < 3:
        raise CalibrationError(f"need at least 3 poses with a ball measurement, got "
                               f"{int(ok.sum())}")
    offs = b - r[ok] - m[ok]
    est = offs.mean(axis=0)
    scatter = float(np.sqrt(np.mean(np.sum((offs - est) ** 2, axis=1))))
    val = tuple(float(v) for v in est)
    return judge("lens_offset_m", val, scatter, quality_unit="m rms", max_quality=max_scatter_m,
                 bounds=OFFSET_BOUNDS_M, details={"n_poses": int(ok.sum())},
                 summary=f"lens offset ({val[0]:.3f}, {val[1]:.3f}, {val[2]:.3f}) m from "
                         f"{int(ok.sum())} poses")
