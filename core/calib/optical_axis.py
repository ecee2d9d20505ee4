"""The optical-axis pixel (u_n, v_n) from a forward move of the end effector, and the CCD
rotations it implies (seed section 4, appendix B).

The pure geometry (focus of expansion of undistorted point pairs; rz = atan(x_n),
rx = atan(y_n cos rz)) is ``core.pose.optical_axis``; this module finds the point pairs
(checkerboard corners or fixed markers in the image before and after the move, given pixel
pairs, or a still ball seen before and after forward moves from several poses: the live
procedure, ``optical_axis_from_forward_moves``), measures how well the motions agree on one
common point (rms distance of the undistorted motion lines from it, px) and validates the
result.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from core.calib.result import CalibrationError, CalibrationResult, judge
from core.pose.distortion import undistort
from core.pose.optical_axis import (
    ccd_rotations_deg,
    focus_of_expansion,
    optical_axis_from_forward_move,
)


def find_corners(image: np.ndarray, pattern: tuple[int, int]) -> np.ndarray:
    """(N, 2) sub-pixel checkerboard inner corners (cols, rows), OpenCV's order."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    try:
        ok, corners = cv2.findChessboardCorners(
            grey, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    except cv2.error as err:  # e.g. a side of fewer than 3 inner corners
        raise CalibrationError(f"{pattern[0]}x{pattern[1]} checkerboard: OpenCV refused it "
                               f"({str(err).strip().splitlines()[-1]})") from None
    if not ok:
        raise CalibrationError(f"no {pattern[0]}x{pattern[1]} checkerboard found in the image")
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
    corners = cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), crit)
    return corners.reshape(-1, 2).astype(np.float64)


def optical_axis(before_px: np.ndarray, after_px: np.ndarray, width: int, height: int,
                 image_distance_px: float, kappa: float, *, max_rms_px: float = 1.5,
                 min_motion_px: float = 2.0) -> CalibrationResult:
    """Validated (u_n, v_n) from pixel pairs of the same scene points before/after."""
    p = np.asarray(before_px, dtype=np.float64)
    q = np.asarray(after_px, dtype=np.float64)
    if p.shape != q.shape or p.ndim != 2 or p.shape[1] != 2:
        raise CalibrationError(f"point sets differ in shape: {p.shape} vs {q.shape}")
    if len(p) < 4:
        raise CalibrationError(f"need at least 4 point pairs, got {len(p)}")
    motion = np.linalg.norm(q - p, axis=1)
    if np.median(motion) < min_motion_px:
        raise CalibrationError(
            f"the points moved only {np.median(motion):.2f} px (median): move the end "
            "effector further forward")
    try:
        un, vn = optical_axis_from_forward_move(p, q, width, height, image_distance_px, kappa)
    except ValueError as err:
        raise CalibrationError(str(err)) from None
    # residual: distance of each undistorted motion line from the common point, in px
    c0, r0 = width / 2.0, height / 2.0
    lam = image_distance_px

    def und(px: np.ndarray) -> np.ndarray:
        xu, yu = undistort((px[:, 0] - c0) / lam, (px[:, 1] - r0) / lam, kappa)
        return lam * np.column_stack([xu, yu])

    pu, qu = und(p), und(q)
    foe = np.array(focus_of_expansion(pu, qu))
    d = qu - pu
    n = np.column_stack([-d[:, 1], d[:, 0]]) / np.maximum(np.linalg.norm(d, axis=1), 1e-12)[
        :, None]
    res = np.einsum("ij,ij->i", n, foe - pu)
    rms = float(np.sqrt(np.mean(res**2)))
    rz, rx = ccd_rotations_deg(un, vn, lam, kappa)
    half = 0.5 * math.hypot(width, height)
    return judge("optical_axis_px", (un, vn), rms, quality_unit="px rms", max_quality=max_rms_px,
                 bounds=(-half, half),
                 details={"ccd_rot_z_deg": rz, "ccd_rot_x_deg": rx, "n_points": len(p),
                          "median_motion_px": float(np.median(motion))},
                 summary=f"optical axis ({un:.1f}, {vn:.1f}) px from the centre: CCD "
                         f"rotated {rz:.2f} deg about Z, {rx:.2f} deg about X")


def optical_axis_from_images(before: np.ndarray, after: np.ndarray, pattern: tuple[int, int],
                             image_distance_px: float, kappa: float) -> CalibrationResult:
    """Checkerboard images before/after the forward move -> validated (u_n, v_n)."""
    p = find_corners(before, pattern)
    q = find_corners(after, pattern)
    h, w = before.shape[:2]
    return optical_axis(p, q, w, h, image_distance_px, kappa)


def find_markers(image: np.ndarray, min_area_px: int = 4) -> np.ndarray:
    """(N, 2) intensity-weighted centroids of bright blobs (Otsu threshold)."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if float(grey.std()) < 3.0:
        raise CalibrationError("marker image has no contrast (no markers visible)")
    _, mask = cv2.threshold(grey, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    g = grey.astype(np.float64) - float(np.median(grey))
    pts = []
    for i in range(1, n):
        if stats[i, cv2.CC_STAT_AREA] < min_area_px:
            continue
        x, y, w, h = stats[i, :4]
        if x == 0 or y == 0 or x + w >= grey.shape[1] or y + h >= grey.shape[0]:
            continue  # cut by the border: centroid biased
        rr, cc = np.nonzero(lab[y:y + h, x:x + w] == i)
        wgt = np.maximum(g[y + rr, x + cc], 0)
        pts.append((float(np.sum(wgt * (cc + x)) / wgt.sum()),
                    float(np.sum(wgt * (rr + y)) / wgt.sum())))
    return np.asarray(pts, dtype=np.float64).reshape(-1, 2)


def match_markers(before: np.ndarray, after: np.ndarray, max_px: float = 60.0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Mutual nearest-neighbour pairs closer than ``max_px``."""
    if len(before) == 0 or len(after) == 0:
        raise CalibrationError("no markers found in one of the images")
    d = np.linalg.norm(before[:, None, :] - after[None, :, :], axis=2)
    i_best = np.argmin(d, axis=1)
    j_best = np.argmin(d, axis=0)
    pairs = [(i, j) for i, j in enumerate(i_best) if j_best[j] == i and d[i, j] < max_px]
    if not pairs:
        raise CalibrationError("markers could not be matched between the two images")
    ii, jj = zip(*pairs, strict=True)
    return before[list(ii)], after[list(jj)]


def optical_axis_from_marker_images(before: np.ndarray, after: np.ndarray,
                                    image_distance_px: float, kappa: float
                                    ) -> CalibrationResult:
    """Images of fixed bright markers before/after the forward move -> (u_n, v_n)."""
    p, q = match_markers(find_markers(before), find_markers(after))
    h, w = before.shape[:2]
    return optical_axis(p, q, w, h, image_distance_px, kappa)


#: the live procedure's robot poses (robot frame, m): from each of four start poses around
#: park the paddle moves straight forward (+Y) by 0.2 m, a ball hanging still about 1 m in
#: front of the camera in view throughout (pairs: before, after)
FORWARD_MOVE_POSES_M = tuple(
    pose for x, z in ((-0.1, 0.1), (0.1, 0.1), (0.1, 0.3), (-0.1, 0.3))
    for pose in ((x, 0.0, z), (x, 0.2, z)))
#: a pair whose after pose is less far forward than this is no forward move (m)
MIN_FORWARD_M = 0.05
#: ... or that missed its start pose's line by more than this sideways (m)
MAX_SIDEWAYS_M = 0.01


def check_forward_moves(robot_xyz: np.ndarray) -> np.ndarray:
    """The moves (after - before) of pairs of poses (2N, 3), each at least ``MIN_FORWARD_M``
    forward (+Y) and at most ``MAX_SIDEWAYS_M`` sideways; CalibrationError naming the pair
    otherwise (for the poses asked before the robot moves, and for its reports after)."""
    r = np.asarray(robot_xyz, dtype=np.float64)
    if r.ndim != 2 or r.shape[1] != 3 or len(r) % 2 or not np.isfinite(r).all():
        raise CalibrationError(f"the forward moves need pairs of finite poses (before, "
                               f"after); got {r.shape}")
    moves = r[1::2] - r[0::2]
    for k, (dx, dy, dz) in enumerate(moves):
        if dy < MIN_FORWARD_M:
            raise CalibrationError(f"pair {k}: the robot moved {dy:.3f} m forward (at least "
                                   f"{MIN_FORWARD_M} m makes a forward move)")
        if math.hypot(dx, dz) > MAX_SIDEWAYS_M:
            raise CalibrationError(f"pair {k}: the robot moved {math.hypot(dx, dz):.3f} m "
                                   f"sideways as well (at most {MAX_SIDEWAYS_M} m)")
    return moves


def optical_axis_from_forward_moves(robot_xyz: np.ndarray, ball_px: np.ndarray,
                                    ball_depth_m: np.ndarray, width: int, height: int,
                                    image_distance_px: float, kappa: float
                                    ) -> CalibrationResult:
    """(u_n, v_n) from a still ball seen at pairs of robot poses (2k: before, 2k+1: after a
    forward move), as the live pose survey measures them: the robot's reports ``robot_xyz``
    (2N, 3), the ball's centroid pixel ``ball_px`` (2N, 2) and its depth (camera-frame Y)
    ``ball_depth_m`` (2N,). The ball is the seed's fixed marker: between the poses of a pair
    its image slides along a line through the focus of expansion, one line per start pose.

    A robot does not end exactly on its start pose's line: the sideways miss (dx, dz) of the
    after pose moves the image too, to first order by (-lambda dx / Y, +lambda dz / Y) (the
    pixel column grows with X / Y, the row with -Z / Y), which is taken off the after pixel
    before the fit; a miss above ``MAX_SIDEWAYS_M`` or a move of less than ``MIN_FORWARD_M``
    forward is refused."""
    r = np.asarray(robot_xyz, dtype=np.float64)
    px = np.asarray(ball_px, dtype=np.float64)
    depth = np.asarray(ball_depth_m, dtype=np.float64)
    n = len(r)
    if r.shape != (n, 3) or px.shape != (n, 2) or depth.shape != (n,) or n % 2:
        raise CalibrationError(f"the forward moves need pairs of poses (before, after), each "
                               f"with a robot position, a ball pixel and a depth; got "
                               f"{r.shape}, {px.shape}, {depth.shape}")
    if not (np.isfinite(r).all() and np.isfinite(px).all() and (depth > 0).all()):
        raise CalibrationError("a pose's robot position, ball pixel or depth is not finite "
                               "(or the depth not positive)")
    before, after = px[0::2], px[1::2].copy()
    moves = check_forward_moves(r)
    lam = float(image_distance_px)
    after[:, 0] += lam * moves[:, 0] / depth[1::2]
    after[:, 1] -= lam * moves[:, 2] / depth[1::2]
    res = optical_axis(before, after, width, height, lam, kappa)
    res.details["max_sideways_m"] = float(np.max(np.hypot(moves[:, 0], moves[:, 2])))
    res.details["forward_m"] = float(np.median(moves[:, 1]))
    return res
