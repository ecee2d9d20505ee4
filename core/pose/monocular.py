"""Monocular 3-D pose of the ball from its image (SPEC section 3 step 6, seed eqs. 5-11).

Inputs: the focus pixel set's features (distorted pixels) and the *calibration* (what the
product believes: lambda_p, kappa, optical-axis pixel); never the physical camera.

Seed model (all corrections off), in OUR sign convention (u right +, v DOWN +, about the
optical-axis pixel (u_n, v_n)):

    x_u = x_d (1 + kappa r_d^2)        centroid only, normalised by lambda_p, about (W/2, H/2)
    u = lambda_p x_u - u_n,   v = lambda_p y_u - v_n      (u_n, v_n also undistorted)
    X = +u sqrt(pi) r / sqrt(m00)                          (seed eq. 8 has -u: inverted CCD)
    Y = sqrt(pi) r lambda_p / sqrt(m00)                    (eq. 9)
    Z = -v sqrt(pi) r / sqrt(m00)                          (eq. 10)

Corrections (``VisionConfig.pose_correct_*``; appendix A/B, each cheap, one ball a frame):

* off_axis: a sphere seen at angle theta from the CCD normal images as an ellipse of area
  ~ pi (lambda r / D)^2 / cos^3 theta (stretched radially), and barrel distortion shrinks
  areas by the Jacobian (1 + kappa r^2)(1 + 3 kappa r^2). m00 is brought back to the
  undistorted on-axis equivalent: m00 (1 + k r^2)(1 + 3 k r^2) cos^3 theta;
* sphere: the silhouette is the cone tangent to the ball, half-angle rho = asin(r / D);
  on axis the disc radius is lambda tan(rho), not lambda r / D (the seed's "not the whole
  ball is visible"). With off_axis too, the exact conic is inverted: for a cone of
  half-angle rho whose axis is at theta, the image ellipse (normalised units) has
      centre t_c = sin(2 theta) / (cos(2 theta) + cos(2 rho))   (not tan theta),
      area   A  = pi sin^2(rho) cos(rho) / (cos^2(theta) - sin^2(rho))^(3/2),
  solved for (theta, rho) by a few fixed-point steps; then D = r / sin(rho);
* ccd_rotation: instead of only moving the origin to (u_n, v_n), the ray through the
  centroid is rotated into robot-parallel axes with the CCD rotation implied by (u_n, v_n)
  (``core.pose.optical_axis``): d = M^T (x_u, 1, -y_u). This removes appendix B's error.
  Distance along the ray: D, position = D d / |d|.

The border truncation (appendix A partial visibility at the image edge) is handled before,
by ``core.vision.pipeline`` (circle through the visible outline), since it needs the mask.
"""

from __future__ import annotations

import math

import numpy as np

from core.config import CalibrationConfig, RigConfig, VisionConfig
from core.frames import BallFeatures, BallMeasurement
from core.pose.distortion import area_gain, distort, undistort
from core.pose.optical_axis import ccd_matrix, ccd_rotations_rad
from core.vision.features import check_features


def invert_sphere_image(t_c: float, area_n: float, iterations: int = 6) -> tuple[float, float]:
    """(theta, rho) of the tangent cone whose image ellipse has centre distance ``t_c`` and
    area ``area_n`` (both undistorted normalised units); see the module docstring."""
    theta = math.atan(t_c)
    s2 = min(area_n / math.pi, 0.25)  # sin^2 rho, small-angle start
    for _ in range(iterations):
        c2 = math.cos(theta) ** 2
        # area = pi s^2 sqrt(1 - s^2) / (cos^2 theta - s^2)^1.5  ->  fixed point on s^2
        s2 = area_n / math.pi * max(c2 - s2, 1e-9) ** 1.5 / math.sqrt(max(1 - s2, 1e-9))
        s2 = min(s2, 0.99 * c2)
        rho = math.asin(math.sqrt(s2))
        # centre: t_c = sin 2theta / (cos 2theta + cos 2rho); move theta by the miss
        f = math.sin(2 * theta) / (math.cos(2 * theta) + math.cos(2 * rho))
        theta += math.atan(t_c) - math.atan(f)
    return theta, math.asin(math.sqrt(s2))


class PoseEstimator:
    """Ball position relative to the lens (robot-parallel axes) from one image's features."""

    def __init__(self, cfg: RigConfig):
        self.width = cfg.camera.width_px
        self.height = cfg.camera.height_px
        self.radius_m = cfg.ball.radius_m
        self.vcfg: VisionConfig = cfg.vision
        self.set_calibration(cfg.calibration)

    def set_calibration(self, cal: CalibrationConfig) -> None:
        """Adopt a new calibration (validated copy; the old one stays on error)."""
        cal = CalibrationConfig.model_validate(cal.model_dump())
        lam, kappa = cal.image_distance_px, cal.kappa
        un, vn = cal.optical_axis_px
        xn, yn = undistort(un / lam, vn / lam, kappa)
        rz, rx = ccd_rotations_rad(un, vn, lam, kappa)
        self.cal = cal
        self._lam, self._kappa = lam, kappa
        self._axis_u = (float(xn) * lam, float(yn) * lam)  # undistorted origin shift (px)
        self._m = ccd_matrix(rz, rx)

    @property
    def image_distance_px(self) -> float:
        """lambda_p of the calibration in use."""
        return self._lam

    def pixel_of(self, xyz_camera: np.ndarray) -> tuple[float, float] | None:
        """Where the centre of a lens-relative robot-parallel point images by the
        calibration (the inverse of the ray above: s = M d, x_u = s_x / s_y, y_u = -s_z /
        s_y, distorted); None behind the lens."""
        s = self._m @ np.asarray(xyz_camera, dtype=np.float64)
        if s[1] <= 1e-6:
            return None
        xd, yd = distort(s[0] / s[1], -s[2] / s[1], self._kappa)
        return (self.width / 2.0 + self._lam * float(xd),
                self.height / 2.0 + self._lam * float(yd))

    def set_options(self, vcfg: VisionConfig) -> None:
        self.vcfg = VisionConfig.model_validate(vcfg.model_dump())

    def estimate(self, features: BallFeatures, t_capture_s: float, seq: int = -1
                 ) -> BallMeasurement:
        """BallMeasurement(xyz_camera) for the features; ValueError on degenerate input."""
        check_features(features)
        v, lam, r = self.vcfg, self._lam, self.radius_m
        xd = (features.col_c - self.width / 2.0) / lam
        yd = (features.row_c - self.height / 2.0) / lam
        # x_u = x_d (1 + kappa r_d^2)   (seed eq. 11, centroid only)
        xu, yu = undistort(xd, yd, self._kappa)
        xu, yu = float(xu), float(yu)
        m00 = features.m00
        if not (v.pose_correct_off_axis or v.pose_correct_sphere or v.pose_correct_ccd_rotation):
            # the seed's eqs. 8-10 about the optical-axis pixel, our signs
            u = lam * xu - self._axis_u[0]
            vv = lam * yu - self._axis_u[1]
            k = math.sqrt(math.pi) * r / math.sqrt(m00)
            xyz = np.array([u * k, lam * k, -vv * k])
            return BallMeasurement(t_capture_s, xyz, 1.0, seq)
        t_m = math.hypot(xu, yu)  # radial distance of the centroid (normalised)
        area_n = m00 / lam**2
        if v.pose_correct_off_axis:
            area_n *= area_gain(xd, yd, self._kappa)
        if v.pose_correct_off_axis and v.pose_correct_sphere:
            theta, rho = invert_sphere_image(t_m, area_n)
        else:
            theta = math.atan(t_m)
            a_on = area_n * (math.cos(theta) ** 3 if v.pose_correct_off_axis else 1.0)
            if v.pose_correct_sphere:
                rho = math.atan(math.sqrt(a_on / math.pi))  # disc radius = tan(rho)
            else:
                rho = math.asin(min(math.sqrt(a_on / math.pi), 0.999))  # seed: r_px = lam r/D
        dist = r / math.sin(rho)
        if v.pose_correct_ccd_rotation:
            phi = math.atan2(yu, xu)
            # sensor-frame direction at angle theta from the CCD normal, toward the centroid
            s = np.array([math.sin(theta) * math.cos(phi), math.cos(theta),
                          -math.sin(theta) * math.sin(phi)])
            d = self._m.T @ s
        else:
            # seed: origin moved to the optical-axis pixel, no rotation
            u = lam * xu - self._axis_u[0]
            vv = lam * yu - self._axis_u[1]
            d = np.array([u / lam, 1.0, -vv / lam])
        xyz = dist * d / np.linalg.norm(d)
        if not np.isfinite(xyz).all():
            raise ValueError(f"pose is not finite for features {features}")
        return BallMeasurement(t_capture_s, xyz, 1.0, seq)
