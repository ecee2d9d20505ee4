"""Calibration objects seen by the simulated camera, rendered with the same truth model as
the ball (``core.sim.camera``: CCD rotation, pinhole about the image centre, barrel
distortion) so that calibration procedures can be tested against known answers.

* ``render_bar``          a bright bar of known length Lc parallel to the CCD at known
  depth Yc (lambda_p = L'c Yc / Lc, SPEC section 3).
* ``render_checkerboard`` a planar checkerboard of known square size at a given pose (for
  ``cv2.findChessboardCorners`` / ``cv2.calibrateCamera``: recovers kappa).
* ``render_markers``      small bright spheres fixed in the robot frame (optical-axis pixel:
  move the lens along +Y; the image point that does not move is the optical-axis pixel).

Planar patterns are ray-traced per pixel (``pixel_rays``) with supersampling, so edges and
corners are anti-aliased and sub-pixel exact. Each function returns the image (H x W x 3
uint8 BGR) and the true pixel positions of the features (for tests; the product measures
its own).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from core.config import RigConfig
from core.sim.camera import ccd_rotation, pixel_rays, project_points

DARK = 35.0
BRIGHT = 235.0


@dataclass(frozen=True)
class PlanarView:
    """A rendered planar object. features_px: (N, 2) true (col, row) of its features
    (bar: the two ends; checkerboard: inner corners in OpenCV's row-major order).
    object_points: (N, 3) the same features in the object's own frame (m), z = 0."""

    image: np.ndarray
    features_px: np.ndarray
    object_points: np.ndarray
    features_xyz_camera: np.ndarray


def _noise(img: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    if sigma <= 0:
        return img
    n = np.random.default_rng(seed).normal(0.0, sigma, img.shape)
    return img + n


def _to_u8(img: np.ndarray) -> np.ndarray:
    g = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2) if g.ndim == 2 else g


def render_plane(cfg: RigConfig, origin_camera: np.ndarray, e1: np.ndarray, e2: np.ndarray,
                 pattern: Callable[[np.ndarray, np.ndarray], np.ndarray],
                 background: float = DARK, supersample: int = 3,
                 outline_camera: np.ndarray | None = None) -> np.ndarray:
    """Grey image of a plane through ``origin_camera`` (lens-relative, robot-parallel, m)
    spanned by unit vectors e1, e2, with ``pattern(a, b)`` -> grey level (NaN = not on the
    object) at plane coordinates (a, b) = ((q - origin) . e1, (q - origin) . e2).
    outline_camera: (N, 3) points bounding the object; when given (and all in front of the
    lens) only their pixel bounding box (+ a margin) is ray-traced."""
    cam = cfg.camera
    h, w = cam.height_px, cam.width_px
    o = np.asarray(origin_camera, float)
    e1, e2 = np.asarray(e1, float), np.asarray(e2, float)
    n = np.cross(e1, e2)
    c0, c1, r0, r1 = 0, w, 0, h
    if outline_camera is not None:
        px, front = project_points(np.asarray(outline_camera, float), cam)
        if front.all():
            m = 8  # distortion bends straight edges by a few pixels
            c0, r0 = (max(int(v) - m, 0) for v in px.min(axis=0))
            c1, r1 = min(int(px[:, 0].max()) + m, w), min(int(px[:, 1].max()) + m, h)
    out = np.full((h, w), float(background))
    if c0 >= c1 or r0 >= r1:
        return out
    acc = np.zeros((r1 - r0, c1 - c0))
    s = int(supersample)
    offs = (np.arange(s) + 0.5) / s - 0.5
    rows, cols = np.mgrid[r0:r1, c0:c1].astype(float)
    for dy in offs:
        for dx in offs:
            d = pixel_rays(cols + dx, rows + dy, cam)
            # ray q = t d meets the plane (q - o) . n = 0  at  t = (o . n) / (d . n)
            dn = d @ n
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (o @ n) / dn
            q = d * t[..., None] - o
            a, b = q @ e1, q @ e2
            val = pattern(a, b)
            val = np.where((t > 0) & np.isfinite(val), val, background)
            acc += val
    out[r0:r1, c0:c1] = acc / (s * s)
    return out


def ccd_axes(cfg: RigConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sensor's x (right), y (optical axis) and z (up) axes in robot-parallel coords."""
    m = ccd_rotation(cfg.camera)
    return m[0], m[1], m[2]


def render_bar(cfg: RigConfig, length_m: float, distance_m: float, width_m: float = 0.01,
               offset_m: tuple[float, float] = (0.0, 0.0), vertical: bool = False,
               noise_sigma: float = 0.0, seed: int = 0, supersample: int = 3) -> PlanarView:
    """A bright bar of ``length_m`` parallel to the CCD (in the sensor plane's x or z
    direction), its centre on the sensor's optical axis at depth ``distance_m`` (plus
    ``offset_m`` along the sensor x, z axes). features: the two bar ends."""
    if not (length_m > 0 and distance_m > 0 and width_m > 0):
        raise ValueError("render_bar: length_m, distance_m and width_m must be > 0")
    sx, sy, sz = ccd_axes(cfg)
    centre = sy * distance_m + sx * offset_m[0] + sz * offset_m[1]
    e1, e2 = (sz, sx) if vertical else (sx, sz)
    half_l, half_w = length_m / 2, width_m / 2

    def bar(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.where((np.abs(a) <= half_l) & (np.abs(b) <= half_w), BRIGHT, np.nan)

    outline = [centre + e1 * i * half_l + e2 * j * half_w for i in (-1, 1) for j in (-1, 1)]
    grey = render_plane(cfg, centre, e1, e2, bar, supersample=supersample,
                        outline_camera=np.array(outline))
    ends = np.array([centre - e1 * half_l, centre + e1 * half_l])
    px, _ = project_points(ends, cfg.camera)
    obj = np.array([[-half_l, 0, 0], [half_l, 0, 0]])
    return PlanarView(_to_u8(_noise(grey, noise_sigma, seed)), px, obj, ends)


def board_rotation(tilt_x_deg: float = 0.0, tilt_z_deg: float = 0.0,
                   roll_deg: float = 0.0) -> np.ndarray:
    """Columns (e1, e2, n) of a board facing the camera (normal -Y) tilted about the robot
    X axis, then Z, with an in-plane roll; e1 ~ +X (right), e2 ~ -Z (down the board)."""
    ax, az, ar = np.radians([tilt_x_deg, tilt_z_deg, roll_deg])
    base = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, -1.0, 0]]).T  # e1=+X, e2=-Z, n=-Y
    rr = np.array([[np.cos(ar), -np.sin(ar), 0], [np.sin(ar), np.cos(ar), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ rx @ base @ rr


def render_checkerboard(cfg: RigConfig, centre_camera: np.ndarray,
                        rotation: np.ndarray | None = None,
                        inner_corners: tuple[int, int] = (9, 6), square_m: float = 0.03,
                        noise_sigma: float = 0.0, seed: int = 0,
                        supersample: int = 3) -> PlanarView:
    """A checkerboard with ``inner_corners`` = (columns, rows) inner corners (OpenCV's
    ``patternSize``) of ``square_m`` squares and a white margin of one square, centred at
    ``centre_camera`` (lens-relative, robot-parallel) with orientation ``rotation`` (3x3,
    columns e1, e2, normal; default: facing the camera, ``board_rotation()``).
    features: inner corners, row by row (as ``findChessboardCorners`` orders them when
    it does not flip the board)."""
    nx, ny = inner_corners
    if nx < 2 or ny < 2 or square_m <= 0:
        raise ValueError("render_checkerboard: need >= 2x2 inner corners and square_m > 0")
    rot = board_rotation() if rotation is None else np.asarray(rotation, float)
    e1, e2 = rot[:, 0], rot[:, 1]
    sq_x, sq_y = nx + 1, ny + 1  # squares per side
    half_a, half_b = sq_x * square_m / 2, sq_y * square_m / 2
    c = np.asarray(centre_camera, float)

    def board(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        i = np.floor((a + half_a) / square_m)
        j = np.floor((b + half_b) / square_m)
        inside = (np.abs(a) < half_a) & (np.abs(b) < half_b)
        margin = (np.abs(a) < half_a + square_m) & (np.abs(b) < half_b + square_m)
        sq = np.where(((i + j) % 2) == 0, DARK, BRIGHT)
        return np.where(inside, sq, np.where(margin, BRIGHT, np.nan))

    ma, mb = half_a + square_m, half_b + square_m
    outline = np.array([c + e1 * i * ma + e2 * j * mb for i in (-1, 1) for j in (-1, 1)])
    grey = render_plane(cfg, c, e1, e2, board, background=120.0, supersample=supersample,
                        outline_camera=outline)
    jj, ii = np.mgrid[1:ny + 1, 1:nx + 1]
    obj = np.stack([ii.ravel() * square_m, jj.ravel() * square_m, np.zeros(nx * ny)], 1)
    xyz = c + (obj[:, :1] - half_a) * e1 + (obj[:, 1:2] - half_b) * e2
    px, _ = project_points(xyz, cfg.camera)
    return PlanarView(_to_u8(_noise(grey, noise_sigma, seed)), px, obj, xyz)


def render_markers(cfg: RigConfig, markers_xyz_robot: np.ndarray,
                   lens_xyz_robot: np.ndarray, radius_m: float = 0.01,
                   noise_sigma: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Small bright spheres fixed in the robot frame seen from ``lens_xyz_robot`` (exact
    sphere images, anti-aliased), on a dark background. Returns (image, (N, 2) true
    projections of the marker centres; NaN when behind the lens)."""
    cam = cfg.camera
    h, w = cam.height_px, cam.width_px
    rel = np.atleast_2d(np.asarray(markers_xyz_robot, float)) - np.asarray(lens_xyz_robot, float)
    px, front = project_points(rel, cam)
    img = np.full((h, w), DARK)
    rad_per_px = 1.0 / cam.image_distance_px
    for c, p, ok in zip(rel, px, front, strict=True):
        dn = float(np.linalg.norm(c))
        if not ok or dn <= radius_m:
            continue
        rad = cam.image_distance_px * radius_m / np.sqrt(dn * dn - radius_m**2) * 1.5 + 3
        c0, c1 = max(int(p[0] - rad), 0), min(int(p[0] + rad) + 2, w)
        r0, r1 = max(int(p[1] - rad), 0), min(int(p[1] + rad) + 2, h)
        if c0 >= c1 or r0 >= r1:
            continue
        rows, cols = np.mgrid[r0:r1, c0:c1].astype(float)
        d = pixel_rays(cols, rows, cam)
        tc = d @ c
        perp = np.sqrt(np.maximum(dn * dn - tc * tc, 0))
        edge = np.sqrt(dn * dn - radius_m**2) * rad_per_px
        a = np.clip((radius_m - perp) / edge + 0.5, 0, 1) * (tc > 0)
        img[r0:r1, c0:c1] = img[r0:r1, c0:c1] * (1 - a) + BRIGHT * a
    return _to_u8(_noise(img, noise_sigma, seed)), px
