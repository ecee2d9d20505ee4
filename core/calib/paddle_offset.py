"""The camera-to-paddle offset (lens centre minus paddle centre, robot frame).

A ball is held at a known position ``ball_xyz_robot`` (e.g. a fixture on the table whose
robot-frame position is surveyed); the robot visits several positions r_i (its reported
paddle centre) and the camera measures the ball relative to the lens, m_i. Then

    ball = r_i + offset + m_i   ->   offset_i = ball - r_i - m_i

The estimate is the mean over the poses; the quality is the rms scatter of offset_i (m).
Visiting several poses averages the measurement noise and reveals a wrong optical axis
(the scatter grows with the ball's image position).

A wrong lambda_p is another matter: the depth m_y is proportional to lambda_p (X and Z are
not: the ball's pixel offset times its depth over lambda_p), so it scales every pose's
m_y by the same factor s and moves offset_y by (1 - s) m_y -- the same at every pose at
one depth, where the scatter cannot see it (3 % too high a lambda_p: 33 mm at 1.1 m,
accepted with 4 mm scatter). Poses spread in depth (Y) see it: the depth scale

    b_y - r_i,y = offset_y + s m_i,y      (least squares over the poses: s, its sigma)

is refused when it differs from 1 both significantly (> ``SCALE_SIGMAS`` sigma) and by
more than ``MAX_SCALE_ERROR`` ("run image-distance again"); without ``MIN_DEPTH_SPREAD_M``
of depth between the poses it is not checked, and the details say so. The limit is wide
because the depth from the apparent size is not exactly proportional to the distance (s
was 1.00-1.03 with the right lambda_p in 10 simulated surveys): it catches a lambda_p off
by more than ~4 %; a smaller error still moves offset_y by up to ~4 cm at 1 m, which only
the image-distance procedure's own accuracy bounds.

The depth from the apparent size loses accuracy with the square of the distance (the
relative area error goes as 1 / the image radius): on the simulated rig the offset's Y was
within 9 mm with the ball at 1.1 m, 20-26 mm off at 2 m and up to 60 mm at 2.8 m, with a
scatter of 3-6 mm that accepted it. A ball imaged smaller than ``MIN_BALL_RADIUS_PX`` (13 px:
1.35 m on the default camera) is refused, naming the distance to hang it within.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from core.calib.result import CalibrationError, CalibrationResult, judge

OFFSET_BOUNDS_M = (-0.5, 0.5)
#: robot poses (paddle centre, robot frame, m) the procedure visits by default: around the
#: park position, spread sideways and in height so a wrong axis shows, and in depth (the
#: default workspace's y -0.05 .. 0.25) so a wrong lambda_p does
SURVEY_POSES_M = ((0.0, 0.0, 0.2), (0.1, 0.25, 0.15), (-0.1, 0.1, 0.25), (0.05, 0.25, 0.1),
                  (-0.05, -0.05, 0.2))
#: the smallest image radius of the ball (px) the offset takes (module docstring)
MIN_BALL_RADIUS_PX = 13.0
#: the depth scale check (module docstring)
MIN_DEPTH_SPREAD_M = 0.1
MAX_SCALE_ERROR = 0.03
SCALE_SIGMAS = 3.0


def depth_scale(ball_y_m: float, robot_y: np.ndarray, measured_y: np.ndarray
                ) -> tuple[float, float] | None:
    """(s, sigma_s) of ``b_y - r_y = offset_y + s m_y`` by least squares, or None when the
    poses' own depths (r_y) spread less than ``MIN_DEPTH_SPREAD_M`` (or with fewer than 3
    poses). The measured depths do not decide it: poses at one depth with one ball misread
    (part-hidden) spread them too, and then s is 0, not a scale."""
    m = np.asarray(measured_y, dtype=np.float64)
    y = ball_y_m - np.asarray(robot_y, dtype=np.float64)
    if len(m) < 3 or float(np.ptp(y)) < MIN_DEPTH_SPREAD_M:
        return None
    a = np.stack([np.ones_like(m), m], axis=1)
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    res = y - a @ coef
    dof = len(m) - 2
    sigma2 = float(res @ res) / dof if dof > 0 else 0.0
    cov = sigma2 * np.linalg.inv(a.T @ a)
    return float(coef[1]), float(np.sqrt(max(cov[1, 1], 0.0)))


def ball_too_far(measured_xyz_camera: np.ndarray, image_distance_px: float,
                 ball_radius_m: float) -> str | None:
    """Why the ball is too far from the lens for the offset (``MIN_BALL_RADIUS_PX``, module
    docstring), or None: its image radius lambda R / |m| at the poses' median distance."""
    d = float(np.median(np.linalg.norm(measured_xyz_camera, axis=1)))
    r_px = image_distance_px * ball_radius_m / d
    if r_px >= MIN_BALL_RADIUS_PX:
        return None
    d_max = image_distance_px * ball_radius_m / MIN_BALL_RADIUS_PX
    return (f"the ball is {d:.2f} m from the lens ({r_px:.1f} px in radius): its depth from "
            f"the apparent size is centimetres off there; hang it within {d_max:.2f} m "
            f"(at least {MIN_BALL_RADIUS_PX:g} px), about 1 m")


def paddle_offset(ball_xyz_robot: Sequence[float], robot_xyz: np.ndarray,
                  measured_xyz_camera: np.ndarray, *, max_scatter_m: float = 0.01,
                  image_distance_px: float | None = None, ball_radius_m: float = 0.02
                  ) -> CalibrationResult:
    """The lens offset (module docstring); with ``image_distance_px`` (the calibration's)
    a ball imaged smaller than ``MIN_BALL_RADIUS_PX`` is refused (``ball_too_far``)."""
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
    if image_distance_px is not None and (why := ball_too_far(m[ok], image_distance_px,
                                                              ball_radius_m)):
        raise CalibrationError(why)
    offs = b - r[ok] - m[ok]
    est = offs.mean(axis=0)
    scatter = float(np.sqrt(np.mean(np.sum((offs - est) ** 2, axis=1))))
    val = tuple(float(v) for v in est)
    details = {"n_poses": int(ok.sum())}
    scale = depth_scale(float(b[1]), r[ok, 1], m[ok, 1])
    if scale is None:
        details["depth_scale"] = (f"not checked: the poses' depths spread less than "
                                  f"{MIN_DEPTH_SPREAD_M} m")
    else:
        s, sig = scale
        details["depth_scale"], details["depth_scale_sigma"] = s, sig
        if abs(s - 1) > MAX_SCALE_ERROR and abs(s - 1) > SCALE_SIGMAS * sig:
            raise CalibrationError(
                f"the ball's measured depth scales by {s:.3f} (+-{sig:.3f}) with the poses' "
                f"depth, not 1: image_distance_px looks {abs(1 / s - 1):.1%} "
                f"{'low' if s > 1 else 'high'} (the offset's Y would be "
                f"{abs(s - 1) * float(np.mean(m[ok, 1])) * 1000:.0f} mm off); run "
                "image-distance again")
    return judge("lens_offset_m", val, scatter, quality_unit="m rms", max_quality=max_scatter_m,
                 bounds=OFFSET_BOUNDS_M, details=details,
                 summary=f"lens offset ({val[0]:.3f}, {val[1]:.3f}, {val[2]:.3f}) m from "
                         f"{int(ok.sum())} poses")
