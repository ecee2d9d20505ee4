"""Radial distortion kappa (seed eq. 11) from checkerboard views.

Primary: OpenCV's camera calibration (``cv2.calibrateCamera``) with the principal point
fixed at the image centre (the renderer's and the seed's distortion centre), square
pixels, no tangential terms and two radial coefficients k1, k2. OpenCV's model maps
undistorted to distorted normalised coordinates, x_d = x_u (1 + k1 r_u^2 + k2 r_u^4); the
seed's maps back, x_u = x_d (1 + kappa r_d^2) (whose inverse needs the r^4 term:
x_d = x_u (1 - kappa r_u^2 + 3 kappa^2 r_u^4 ...)). kappa is fitted so that the two agree
over the field of view (least squares over r_d up to the image corner):

    kappa = sum (r_u - r_d) r_d^3 / sum r_d^6,   r_d = r_u (1 + k1 r_u^2 + k2 r_u^4)

(to first order kappa = -k1). That kappa is for coordinates normalised by OpenCV's fx;
the product normalises by lambda_p, so it is rescaled, kappa_lambda = kappa (lambda_p /
fx)^2 (r_px = r lambda: the same pixel radii), and fx / lambda_p - 1 is reported.

When OpenCV refuses its own result (its reprojection error too large) that refusal
stands: the fallback below is taken only when OpenCV cannot calibrate at all (too few
views, or it fails). Taken after a refusal it accepted a wrong kappa (0.017 against a
true 0.08) from noisy corners that OpenCV had rightly refused.

Fallback (the seed's single-coefficient model without OpenCV's camera model): for a
candidate kappa, undistort the detected corners (normalised by ``lambda_px``), fit one
homography per view (object plane -> undistorted image, least squares) and take the rms
residual; kappa minimises it (bounded scalar search). Straight lines stay straight only
for the right kappa, so this needs no intrinsics beyond lambda_p.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
from scipy import optimize

from core.calib.optical_axis import find_corners
from core.calib.result import CalibrationError, CalibrationResult, judge

KAPPA_BOUNDS = (-0.5, 0.5)


def kappa_from_k1(k1: float, r_max: float, k2: float = 0.0) -> float:
    """Least-squares seed kappa equivalent to OpenCV's k1 (and k2) over r_u in [0, r_max]."""
    r_u = np.linspace(0.0, r_max, 200)
    r_d = r_u * (1.0 + k1 * r_u**2 + k2 * r_u**4)
    return float(np.sum((r_u - r_d) * r_d**3) / np.sum(r_d**6))


def _detect(images: Sequence[np.ndarray], pattern: tuple[int, int]) -> tuple[list, list]:
    found, skipped = [], []
    for i, img in enumerate(images):
        try:
            found.append(find_corners(img, pattern))
        except CalibrationError:
            skipped.append(i)
    return found, skipped


def _object_points(pattern: tuple[int, int], square_m: float) -> np.ndarray:
    nx, ny = pattern
    jj, ii = np.mgrid[1:ny + 1, 1:nx + 1]
    return np.stack([ii.ravel() * square_m, jj.ravel() * square_m, np.zeros(nx * ny)], 1)


def distortion_opencv(images: Sequence[np.ndarray], pattern: tuple[int, int],
                      square_m: float, lambda_guess_px: float, *, min_views: int = 3,
                      max_rms_px: float = 0.5) -> CalibrationResult:
    """kappa from checkerboard images via cv2.calibrateCamera (see module docstring)."""
    if not images:
        raise CalibrationError("no images given")
    h, w = images[0].shape[:2]
    corners, skipped = _detect(images, pattern)
    if len(corners) < min_views:
        raise CalibrationError(
            f"checkerboard ({pattern[0]}x{pattern[1]} inner corners) found in "
            f"{len(corners)} of {len(images)} images; need at least {min_views}")
    obj = _object_points(pattern, square_m).astype(np.float32)
    k0 = np.array([[lambda_guess_px, 0, w / 2.0], [0, lambda_guess_px, h / 2.0], [0, 0, 1]])
    flags = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT
             | cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_ZERO_TANGENT_DIST
             | cv2.CALIB_FIX_K3)
    rms, k, dist, _, _ = cv2.calibrateCamera(
        [obj] * len(corners), [c.astype(np.float32) for c in corners], (w, h), k0,
        np.zeros(5), flags=flags)
    fx = float(k[0, 0])
    k1, k2 = (float(v) for v in np.ravel(dist)[:2])
    r_max = math.hypot(w / 2, h / 2) / fx
    kappa = kappa_from_k1(k1, r_max, k2) * (lambda_guess_px / fx) ** 2
    return judge("kappa", kappa, float(rms), quality_unit="px rms reprojection",
                 max_quality=max_rms_px, bounds=KAPPA_BOUNDS,
                 details={"method": "opencv", "k1": k1, "k2": k2, "fx_px": fx,
                          "fx_vs_lambda": fx / lambda_guess_px - 1.0,
                          "views": len(corners), "skipped_views": skipped},
                 summary=f"kappa {kappa:.4f} (OpenCV k1 {k1:.4f}, fx {fx:.1f} px) from "
                         f"{len(corners)} views")


def distortion_single_coefficient(corner_sets: Sequence[np.ndarray], pattern: tuple[int, int],
                                  width: int, height: int, lambda_px: float, *,
                                  max_rms_px: float = 0.5) -> CalibrationResult:
    """kappa minimising the homography residual of undistorted corners (fallback)."""
    sets = [np.asarray(c, dtype=np.float64) for c in corner_sets]
    n = pattern[0] * pattern[1]
    if not sets or any(s.shape != (n, 2) for s in sets):
        raise CalibrationError(f"need corner sets of shape ({n}, 2)")
    obj = _object_points(pattern, 1.0)[:, :2]
    c0 = np.array([width / 2.0, height / 2.0])

    def cost(kappa: float) -> float:
        ss, cnt = 0.0, 0
        for s in sets:
            d = (s - c0) / lambda_px
            u = c0 + lambda_px * d * (1.0 + kappa * np.sum(d * d, axis=1))[:, None]
            hm, _ = cv2.findHomography(obj, u, 0)
            if hm is None:
                return 1e9
            p = np.c_[obj, np.ones(n)] @ hm.T
            p = p[:, :2] / p[:, 2:]
            ss += float(np.sum((p - u) ** 2))
            cnt += n
        return math.sqrt(ss / cnt)

    sol = optimize.minimize_scalar(cost, bounds=KAPPA_BOUNDS, method="bounded",
                                   options={"xatol": 1e-5})
    kappa, rms = float(sol.x), float(sol.fun)
    # an un-bent residual near zero at kappa = 0 is fine; flatness means no information
    return judge("kappa", kappa, rms, quality_unit="px rms homography", max_quality=max_rms_px,
                 bounds=(KAPPA_BOUNDS[0] + 1e-3, KAPPA_BOUNDS[1] - 1e-3),
                 details={"method": "single-coefficient", "views": len(sets),
                          "rms_at_zero_px": cost(0.0)},
                 summary=f"kappa {kappa:.4f} (single-coefficient fit, {len(sets)} views)")


def distortion_from_images(images: Sequence[np.ndarray], pattern: tuple[int, int],
                           square_m: float, lambda_guess_px: float) -> CalibrationResult:
    """OpenCV first; when it cannot calibrate (too few views, an OpenCV error), the
    single-coefficient fallback. OpenCV's refusal on quality stands (module docstring)."""
    try:
        return distortion_opencv(images, pattern, square_m, lambda_guess_px)
    except (CalibrationError, cv2.error):
        pass
    corners, _ = _detect(images, pattern)
    if not corners:
        raise CalibrationError(
            f"no {pattern[0]}x{pattern[1]} checkerboard found in any of {len(images)} images")
    h, w = images[0].shape[:2]
    return distortion_single_coefficient(corners, pattern, w, h, lambda_guess_px)
