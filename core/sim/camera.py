"""The eye-in-hand camera: the truth forward model and the image renderer.

Geometry (ground truth = ``CameraConfig``; the product only ever sees ``CalibrationConfig``)

1. A point ``p = (X, Y, Z)`` relative to the lens, robot-parallel axes (``xyz_camera``), is
   turned into sensor coordinates by the CCD rotation ``M``::

       p_s = M p,   M = Rz(-rz) Rx(-rx)      (rz = ccd_rot_z_deg, rx = ccd_rot_x_deg)

   so a ray along robot +Y lands at ``x_s / y_s = tan(rz)`` and
   ``-z_s / y_s = tan(rx) / cos(rz)``: the optical-axis pixel sits at about
   ``(W/2 + lambda_p tan rz, H/2 + lambda_p tan rx)`` (``optical_axis_pixel`` gives it
   exactly; (+41.5, +75.4) px for the defaults).
2. Pinhole, normalised undistorted coordinates about the image centre (the principal point
   ``(W/2, H/2)``)::

       x_u = x_s / y_s,   y_u = -z_s / y_s          (y grows downward, like rows)

3. Barrel distortion, the seed's single-coefficient model about the image centre::

       x_u = x_d (1 + kappa r_d^2),   r_d^2 = x_d^2 + y_d^2

   The renderer applies the *inverse* (solve ``kappa r_d^3 + r_d - r_u = 0`` by Newton) so
   that the product's correction of the forward model is exact.
4. Pixels: ``col = W/2 + lambda_p x_d``, ``row = H/2 + lambda_p y_d`` (integer col/row are
   pixel centres, as in OpenCV moments).

The ball is rendered as the true perspective image of a sphere: every pixel's ray (through
the inverse of steps 1-4, precomputed once) is intersected with the sphere, so the
off-axis stretch (appendix A), partial visibility at the border and distortion are all in the
picture without a formula for them. ``RenderTruth`` reports what was drawn (tests and
benchmarks only; the product never reads it).
"""

from __future__ import annotations

import functools
import math
from collections import OrderedDict
from dataclasses import dataclass, field

import cv2
import numpy as np

from core.config import CameraConfig, RigConfig

#: Ball albedo, BGR (orange).
BALL_BGR = np.array([20.0, 110.0, 240.0], dtype=np.float32)
#: Background colour when ``sim.camera.render_background`` is off.
PLAIN_BACKGROUND_BGR = (60, 60, 60)
#: Direction toward the (ceiling) light, robot frame.
LIGHT_DIR = np.array([-0.25, -0.45, 0.86], dtype=np.float32) / np.float32(
    np.linalg.norm([-0.25, -0.45, 0.86])
)
#: Foreground occluder colour, BGR (a dark sleeve / hand in shadow).
OCCLUDER_BGR = (55, 70, 95)
_NEAR_M = 0.02  # near clipping distance along the sensor axis
_MASK64 = (1 << 64) - 1


# --------------------------------------------------------------------------- geometry
def ccd_rotation(cam: CameraConfig) -> np.ndarray:
    """M (3x3): robot-parallel lens coordinates -> sensor coordinates, ``p_s = M p``."""
    rz = -math.radians(cam.ccd_rot_z_deg)
    rx = -math.radians(cam.ccd_rot_x_deg)
    cz, sz, cx, sx = math.cos(rz), math.sin(rz), math.cos(rx), math.sin(rx)
    rot_z = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    rot_x = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    return rot_z @ rot_x


def image_centre(cam: CameraConfig) -> tuple[float, float]:
    """The principal point / distortion centre (W/2, H/2) in (col, row)."""
    return cam.width_px / 2.0, cam.height_px / 2.0


def distort_radius(r_u: np.ndarray, kappa: float) -> np.ndarray:
    """Solve ``r_u = r_d (1 + kappa r_d^2)`` for r_d (Newton, vectorised).

    For kappa < 0 the forward map peaks at r = 1/sqrt(-3 kappa); radii beyond are clamped
    there (they lie far outside any sensible field of view)."""
    r_u = np.asarray(r_u, dtype=np.float64)
    if kappa == 0.0:
        return r_u.copy()
    r_d = r_u / (1.0 + kappa * r_u * r_u)
    if kappa < 0:
        r_max = 1.0 / math.sqrt(-3.0 * kappa)
        r_u = np.minimum(r_u, r_max * (1.0 + kappa * r_max * r_max))
        r_d = np.minimum(r_d, r_max)
    for _ in range(8):
        # f(r) = kappa r^3 + r - r_u ;  f'(r) = 3 kappa r^2 + 1
        r2 = r_d * r_d
        f = kappa * (r2 * r_d) + r_d - r_u
        r_new = r_d - f / (3.0 * kappa * r2 + 1.0)
        if r_d.size <= 16 and np.array_equal(r_new, r_d):
            break  # a fixed point: every further step would return it unchanged
        r_d = r_new
    return r_d


def project_points(xyz_camera: np.ndarray, cam: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) lens-relative robot-parallel points. Returns ((N, 2) col/row, (N,) bool
    in front of the lens). Points behind the lens get NaN pixels."""
    p = np.atleast_2d(np.asarray(xyz_camera, dtype=np.float64))
    ps = p @ ccd_rotation(cam).T
    front = ps[:, 1] > 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        # x_u = x_s / y_s ; y_u = -z_s / y_s
        xu = np.where(front, ps[:, 0] / ps[:, 1], np.nan)
        yu = np.where(front, -ps[:, 2] / ps[:, 1], np.nan)
        r_u = np.hypot(xu, yu)
        r_d = distort_radius(np.nan_to_num(r_u), cam.kappa)
        scale = np.where(r_u > 1e-12, r_d / np.where(r_u > 1e-12, r_u, 1.0), 1.0)
    c0, r0 = image_centre(cam)
    lam = cam.image_distance_px
    px = np.stack([c0 + lam * xu * scale, r0 + lam * yu * scale], axis=1)
    return px, front


def project_point(xyz_camera: np.ndarray, cam: CameraConfig) -> tuple[float, float]:
    """(col, row) of one lens-relative robot-parallel point; raises if behind the lens."""
    px, front = project_points(np.asarray(xyz_camera, dtype=np.float64).reshape(1, 3), cam)
    if not front[0]:
        raise ValueError(f"point {tuple(xyz_camera)} is not in front of the lens")
    return float(px[0, 0]), float(px[0, 1])


def optical_axis_pixel(cam: CameraConfig) -> tuple[float, float]:
    """Pixel (col, row) hit by the ray through the lens parallel to robot +Y."""
    return project_point(np.array([0.0, 1.0, 0.0]), cam)


def pixel_rays(cols: np.ndarray, rows: np.ndarray, cam: CameraConfig) -> np.ndarray:
    """Unit ray directions (..., 3), robot-parallel axes, for (sub-)pixel positions."""
    c0, r0 = image_centre(cam)
    lam = cam.image_distance_px
    xd = (np.asarray(cols, dtype=np.float64) - c0) / lam
    yd = (np.asarray(rows, dtype=np.float64) - r0) / lam
    # x_u = x_d (1 + kappa r_d^2)
    k = 1.0 + cam.kappa * (xd * xd + yd * yd)
    xu, yu = xd * k, yd * k
    s = np.stack([xu, np.ones_like(xu), -yu], axis=-1)  # sensor-frame direction
    d = s @ ccd_rotation(cam)  # M^T s, row-vector form
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


@functools.lru_cache(maxsize=8)
def _ray_lut(w: int, h: int, lam: float, kappa: float, rz: float, rx: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Per-pixel unit rays (x, y, z planes, float32, read-only; shared by every renderer of
    the same camera) and the angle between neighbouring rays at the centre (rad/px)."""
    cam = CameraConfig(width_px=w, height_px=h, image_distance_px=lam, kappa=kappa,
                       ccd_rot_z_deg=rz, ccd_rot_x_deg=rx)
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    rays = pixel_rays(cols, rows, cam).astype(np.float32)
    planes = tuple(np.ascontiguousarray(rays[..., i]) for i in range(3))
    for p in planes:
        p.flags.writeable = False
    c, r = w // 2, h // 2
    rad_per_px = float(np.arccos(np.clip(np.dot(rays[r, c], rays[r, c + 1]), -1, 1)))
    return planes[0], planes[1], planes[2], rad_per_px


@functools.lru_cache(maxsize=4)
def _noise_tiles(h: int, w: int, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """A precomputed Gaussian noise tile split into its + and - parts (for saturating uint8
    add/subtract); each frame uses it at a pseudo-random offset (read-only, shared)."""
    rng = np.random.default_rng(7)
    noise = np.clip(np.rint(rng.normal(0.0, sigma, size=(h, w, 3))), -255, 255) if sigma > 0 \
        else np.zeros((h, w, 3))
    pos = np.clip(noise, 0, 255).astype(np.uint8)
    neg = np.clip(-noise, 0, 255).astype(np.uint8)
    pos.flags.writeable = False
    neg.flags.writeable = False
    return pos, neg


# --------------------------------------------------------------------------- randomness
def _splitmix(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x ^ (x >> 31)


def hash_u01(*keys: int) -> float:
    """A deterministic uniform in [0, 1) from integer keys (counter-based randomness, so a
    frame's effects depend only on (seed, frame index), not on the call history)."""
    h = 0x1234567
    for k in keys:
        h = _splitmix(h ^ (k & _MASK64))
    return (h >> 11) / float(1 << 53)


# --------------------------------------------------------------------------- truth
@dataclass
class RenderTruth:
    """What the renderer drew (tests/benchmarks only; the product never reads it).

    centre_px: projection of the ball centre (None when behind the lens / no ball).
    area_px: ball area inside the image (anti-aliased coverage sum), before occlusion and
    blur. occluded_fraction: share of that area covered by a foreground object.
    distractors_px: (col, row, radius_px) of orange distractors in view.
    """

    visible: bool = False
    fully_in_view: bool = False
    centre_px: tuple[float, float] | None = None
    area_px: float = 0.0
    occluded_fraction: float = 0.0
    distractors_px: list[tuple[float, float, float]] = field(default_factory=list)
    flicker_gain: float = 1.0
    blur_px: float = 0.0
    #: per reference marker (``sim.reference``): what was drawn of it (its own truth), None
    #: for one not in view
    markers: list[RenderTruth | None] = field(default_factory=list)


# --------------------------------------------------------------------------- the world
@dataclass
class _Poly:
    pts_robot: np.ndarray  # (N, 3), edges already subdivided
    bgr: tuple[int, int, int]
    alpha: float = 1.0  # < 1: see-through (the net)


@dataclass
class _Blob:
    """A world-fixed ellipse facing the camera (people, caps, posters, a second ball)."""

    xyz_robot: np.ndarray
    half_w_m: float
    half_h_m: float
    bgr: tuple[int, int, int]
    orange: bool = False


def _subdivide(corners: list[tuple[float, float, float]], n: int = 12) -> np.ndarray:
    pts = []
    c = np.asarray(corners, dtype=np.float64)
    for i in range(len(c)):
        a, b = c[i], c[(i + 1) % len(c)]
        for j in range(n):
            pts.append(a + (b - a) * (j / n))
    return np.asarray(pts)


def _rect_y(x0: float, x1: float, y0: float, y1: float, z: float) -> list:
    return [(x0, y0, z), (x1, y0, z), (x1, y1, z), (x0, y1, z)]


class _World:
    """Room, table, net, spectators and distractor candidates, robot frame."""

    def __init__(self, cfg: RigConfig, rng: np.random.Generator) -> None:
        t = cfg.table
        zt = t.z_surface_m
        hw = t.width_m / 2
        y0, y1, yn = t.near_edge_y_m, t.far_edge_y_m, t.net_y_m
        zf = zt - 0.76  # floor
        zc = zf + 3.0  # ceiling
        # side walls, near end of the modelled room (ahead of any lens position, so the
        # near-plane clipping stays a fallback), far wall
        xw, yb, yw = 4.0, 0.6, y1 + 5.0
        polys: list[_Poly] = []

        def add(corners: list, bgr: tuple[int, int, int]) -> None:
            polys.append(_Poly(_subdivide(corners), bgr))

        # room: far wall, side walls, floor, ceiling
        add([(-xw, yw, zf), (xw, yw, zf), (xw, yw, zc), (-xw, yw, zc)], (170, 180, 185))
        add([(-xw, yb, zf), (-xw, yw, zf), (-xw, yw, zc), (-xw, yb, zc)], (150, 165, 175))
        add([(xw, yb, zf), (xw, yw, zf), (xw, yw, zc), (xw, yb, zc)], (145, 160, 170))
        add(_rect_y(-xw, xw, yb, yw, zf), (70, 85, 100))
        add(_rect_y(-xw, xw, yb, yw, zc), (200, 205, 205))
        # structure on the far wall: windows/doors/banners (no orange)
        for _ in range(5):
            cx, w, zb, h = rng.uniform(-3.5, 3.0), rng.uniform(0.5, 1.4), rng.uniform(
                zf + 0.3, zf + 1.2), rng.uniform(0.4, 1.4)
            col = tuple(int(v) for v in rng.choice(
                [(120, 90, 60), (200, 200, 190), (90, 110, 70), (60, 60, 60), (150, 120, 120)]))
            add([(cx, yw - 0.01, zb), (cx + w, yw - 0.01, zb), (cx + w, yw - 0.01, zb + h),
                 (cx, yw - 0.01, zb + h)], col)
        # barriers around the play area (dark)
        for x in (-2.2, 2.2):
            add([(x, 0.5, zf), (x, y1 + 2.0, zf), (x, y1 + 2.0, zf + 0.7),
                 (x, 0.5, zf + 0.7)], (50, 45, 40))
        self.room = polys
        self.people: list[_Blob] = []
        palette = [(140, 60, 30), (40, 120, 40), (90, 90, 90), (120, 40, 100), (30, 30, 140),
                   (180, 170, 160), (60, 40, 30)]
        for _ in range(6):
            x, y = rng.uniform(-3.0, 3.0), rng.uniform(y1 + 1.2, yw - 0.5)
            torso = tuple(int(v) for v in palette[int(rng.integers(len(palette)))])
            self.people.append(_Blob(np.array([x, y, zf + 1.2]), 0.22, 0.35, torso))
            self.people.append(_Blob(np.array([x, y, zf + 0.45]), 0.16, 0.45, (60, 50, 45)))
            self.people.append(_Blob(np.array([x, y, zf + 1.68]), 0.10, 0.12, (95, 120, 160)))
        # table: apron, top (dark blue-green), white lines, net
        tab: list[_Poly] = []

        def addt(corners: list, bgr: tuple[int, int, int], alpha: float = 1.0) -> None:
            tab.append(_Poly(_subdivide(corners), bgr, alpha))

        addt([(-hw, y0, zt - 0.03), (hw, y0, zt - 0.03), (hw, y0, zt), (-hw, y0, zt)],
             (40, 35, 25))
        for xs in (-hw, hw):
            addt([(xs, y0, zf), (xs, y0, zt), (xs, y1, zt), (xs, y1, zf)], (35, 30, 25))
        addt(_rect_y(-hw, hw, y0, y1, zt), (235, 235, 235))
        e = 0.02
        addt(_rect_y(-hw + e, hw - e, y0 + e, y1 - e, zt), (80, 60, 15))
        addt(_rect_y(-0.0015, 0.0015, y0, y1, zt), (235, 235, 235))
        ov = 0.1525
        addt([(-hw - ov, yn, zt), (hw + ov, yn, zt), (hw + ov, yn, zt + t.net_height_m),
              (-hw - ov, yn, zt + t.net_height_m)], (45, 45, 45), 0.55)
        addt([(-hw - ov, yn, zt + t.net_height_m - 0.015), (hw + ov, yn, zt + t.net_height_m
              - 0.015), (hw + ov, yn, zt + t.net_height_m), (-hw - ov, yn, zt + t.net_height_m)],
             (230, 230, 230))
        self.table = tab
        # orange distractor candidates (chosen per time window)
        r = cfg.ball.radius_m
        self.distractors: list[_Blob] = [
            _Blob(np.array([rng.uniform(-1.5, 1.5), y1 + 2.0, zf + 1.75]), 0.11, 0.07,
                  (25, 100, 235), orange=True),  # cap
            _Blob(np.array([rng.uniform(-2.0, 2.0), y1 + 2.5, zf + 1.2]), 0.18, 0.25,
                  (30, 115, 240), orange=True),  # shirt patch
            _Blob(np.array([rng.uniform(-0.6, 0.6), rng.uniform(yn + 0.2, y1 - 0.1), zt + r]),
                  r, r, (20, 110, 240), orange=True),  # second ball on the table
            _Blob(np.array([rng.uniform(-1.5, 1.5), rng.uniform(1.5, 3.0), zf + r]), r, r,
                  (20, 110, 240), orange=True),  # ball on the floor
            _Blob(np.array([rng.uniform(-2.5, 2.5), yw - 0.02, zf + 1.6]), 0.4, 0.3,
                  (20, 120, 245), orange=True),  # poster
        ]


# --------------------------------------------------------------------------- renderer
@dataclass
class _BallLayer:
    """The ball of one frame before compositing: its pixel box (c0, c1, r0, r1), coverage
    alpha and shade over the box (full resolution), and the foreground occluder over it
    ((col, row) and radius in 1/16 px), if any."""

    box: tuple[int, int, int, int]
    alpha: np.ndarray
    shade: np.ndarray
    occluder: tuple[tuple[int, int], int] | None = None
    bgr: np.ndarray = field(default_factory=lambda: BALL_BGR)  # the sphere's colour

    def region(self, w: int, h: int) -> tuple[int, int, int, int]:
        """The pixels this layer can change: the box and the occluder's bounding box (with a
        margin for its anti-aliased edge), inside the image."""
        c0, c1, r0, r1 = self.box
        if self.occluder is not None:
            (x16, y16), rad16 = self.occluder
            x0, x1 = (x16 - rad16) // 16 - 3, (x16 + rad16) // 16 + 4
            y0, y1 = (y16 - rad16) // 16 - 3, (y16 + rad16) // 16 + 4
            c0, c1, r0, r1 = min(c0, x0), max(c1, x1), min(r0, y0), max(r1, y1)
        return max(c0, 0), min(c1, w), max(r0, 0), min(r1, h)

    def composite(self, work: np.ndarray, origin: tuple[int, int]) -> None:
        """Draw the ball (alpha-blended, I = a ball + (1 - a) I) and the occluder into
        ``work``, the image region whose top-left pixel is ``origin`` (col, row)."""
        ox, oy = origin
        c0, c1, r0, r1 = self.box
        sub = work[r0 - oy:r1 - oy, c0 - ox:c1 - ox]
        alpha = self.alpha[..., None]
        roi = sub.astype(np.float32)
        ball_rgb = self.shade[..., None] * self.bgr[None, None, :]
        roi = roi * (1 - alpha) + ball_rgb * alpha
        # quantised to the nearest level (a truncation would darken every blended or shaded
        # pixel by half a level on average: a bias no sensor has)
        roi += 0.5
        sub[...] = np.clip(roi, 0, 255).astype(np.uint8)
        if self.occluder is not None:
            (x16, y16), rad16 = self.occluder
            cv2.circle(work, (x16 - ox * 16, y16 - oy * 16), rad16, OCCLUDER_BGR, -1,
                       cv2.LINE_AA, 4)


class CameraRenderer:
    """Render the BGR image of the eye-in-hand camera (ground truth: ``cfg.camera`` and
    ``cfg.sim.camera``); deterministic from ``seed`` and the capture time.

    Per frame: background (room, people, distractor, table) -> ball composited over it ->
    illumination flicker -> sensor noise. What does not change is not redrawn: the
    background is cached by its display list (``_background``), the ray table and noise
    tiles are shared; every frame is still a full image with every effect."""

    #: Distractors are drawn per window of this length (s); fixed in the world inside one.
    DISTRACTOR_WINDOW_S = 1.0
    #: Exposure sub-samples at most (motion blur).
    MAX_BLUR_SAMPLES = 8
    #: Pixel-samples (box pixels x blur sub-positions) per frame at most (cost bound).
    PIXEL_SAMPLE_BUDGET = 60_000
    #: Background images kept (keyed by their display list; see ``_background``).
    BACKGROUND_CACHE_SIZE = 4
    #: A polygon this far (px) outside the image cannot touch it (anti-aliasing reaches
    #: one pixel): it is left out of the display list.
    CULL_MARGIN_PX = 2

    def __init__(self, cfg: RigConfig, seed: int = 0) -> None:
        self.cfg = cfg
        self.cam = cfg.camera
        self.fx = cfg.sim.camera
        self.seed = int(seed)
        self.h, self.w = self.cam.height_px, self.cam.width_px
        self._m = ccd_rotation(self.cam)
        self._rx, self._ry, self._rz, self._rad_per_px = _ray_lut(
            self.w, self.h, self.cam.image_distance_px, self.cam.kappa,
            self.cam.ccd_rot_z_deg, self.cam.ccd_rot_x_deg)
        rng = np.random.default_rng(self.seed)
        self._world = _World(cfg, rng)
        self._plain = np.empty((self.h, self.w, 3), np.uint8)
        self._plain[:] = PLAIN_BACKGROUND_BGR
        self._wall = np.empty((self.h, self.w, 3), np.uint8)
        self._wall[:] = (160, 170, 175)
        w = self._world
        allp = [p.pts_robot for p in (*w.room, *w.table)]
        ends = np.cumsum([len(p) for p in allp])
        self._poly_slices = list(zip([0, *ends[:-1]], ends, strict=True))
        self._poly_starts = np.asarray([0, *ends[:-1]], dtype=np.intp)
        blobs = [b.xyz_robot for b in (*w.people, *w.distractors)]
        self._n_blobs = len(blobs)
        self._world_pts = np.vstack([*allp, np.asarray(blobs)])
        self._pad = 32
        self._flicker_phase = rng.uniform(0, 2 * math.pi)
        self._make_noise(self.fx.noise_sigma)
        ref = cfg.sim.reference
        self._markers = [np.asarray(p, dtype=np.float64) for p in ref.markers_xyz_m]
        self._marker_bgr = np.asarray(ref.bgr, dtype=np.float32)
        #: False: draw every background afresh (the reference the cache is tested against)
        self.cache_background = True
        self.background_draws = 0
        self.background_reuses = 0
        self._bg_cache: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._bg_last: tuple | None = None  # (lens bytes, distractor, key, distractor truth)
        self._probe = np.arange(256, dtype=np.uint8).reshape(1, 256)
        self._flicker_g: float | None = None   # gain of the flicker map below
        self._flicker_map: float | np.ndarray = 1.0   # convertScaleAbs alpha, or the table

    def _make_noise(self, sigma: float) -> None:
        self._noise_pos, self._noise_neg = _noise_tiles(self.h + self._pad,
                                                        self.w + self._pad, float(sigma))
        self._noise_sigma = sigma

    # ------------------------------------------------------------------ helpers
    def _frame_index(self, t_s: float) -> int:
        return math.floor(t_s * self.cam.rate_hz + 0.5)

    def _project_rel(self, p: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of lens-relative robot-parallel points ``p`` (N, 3): the arithmetic
        of ``project_points`` step by step, for points all in front of the lens (else it
        defers to ``project_points``, which handles the rest: NaN behind the lens)."""
        ps = p @ self._m.T
        y = ps[:, 1]
        if not (y > 1e-9).all():
            return project_points(p, self.cam)[0]
        # x_u = x_s / y_s ; y_u = -z_s / y_s
        xu = ps[:, 0] / y
        yu = -ps[:, 2] / y
        r_u = np.hypot(xu, yu)
        r_d = distort_radius(r_u, self.cam.kappa)
        if (r_u > 1e-12).all():
            scale = r_d / r_u
        else:
            scale = np.where(r_u > 1e-12, r_d / np.where(r_u > 1e-12, r_u, 1.0), 1.0)
        c0, r0 = image_centre(self.cam)
        lam = self.cam.image_distance_px
        return np.stack([c0 + lam * xu * scale, r0 + lam * yu * scale], axis=1)

    def _project_world(self, lens: np.ndarray
                       ) -> tuple[list, list[bool], np.ndarray, np.ndarray]:
        """Project every world polygon and blob centre in one batch.

        Returns (per-polygon pixel arrays or None, per polygon whether it was clipped at the
        near plane (else its pixels are rows of the batch), the batch's pixels (N, 2), the
        blob centres' depth along the sensor axis (B,); the blob centres are the batch's
        last B rows)."""
        ps = (self._world_pts - lens) @ self._m.T
        # (back to lens-relative coordinates first, as the batch always was projected)
        px = self._project_rel(ps @ self._m)
        if not np.isfinite(px).all():
            px = np.nan_to_num(px, nan=-4000.0)
        px = np.clip(px, -4000, 4000)
        ys = ps[:, 1]
        y_min = np.minimum.reduceat(ys, self._poly_starts).tolist()
        y_max = np.maximum.reduceat(ys, self._poly_starts).tolist()
        polys: list[np.ndarray | None] = []
        clipped: list[bool] = []
        for (i0, i1), lo, hi in zip(self._poly_slices, y_min, y_max, strict=True):
            clipped.append(lo < _NEAR_M <= hi)
            if lo >= _NEAR_M:
                polys.append(px[i0:i1])
            elif hi < _NEAR_M:
                polys.append(None)
            else:
                cl = _clip_near(ps[i0:i1], _NEAR_M)
                if len(cl) < 3:
                    polys.append(None)
                else:
                    q, _ = project_points(cl @ self._m, self.cam)
                    polys.append(np.clip(q, -4000, 4000))
        return polys, clipped, px, ps[-self._n_blobs:, 1]

    def _poly_ops(self, polys: list, clipped: list[bool], px_all: np.ndarray
                  ) -> list[tuple | None]:
        """Display-list entries of the polygons: ("poly", vertices in 1/16 px (int32),
        colour, alpha, blended row band), None for one that cannot touch the image.
        Polygons not clipped at the near plane are rows of the batch ``px_all``: their
        vertices are rounded in one go."""
        w = self._world
        q_all = np.rint(px_all * 16).astype(np.int32)
        # per-polygon bounding boxes of the batch's vertices in one go
        lo_all = np.minimum.reduceat(q_all, self._poly_starts, axis=0).tolist()
        hi_all = np.maximum.reduceat(q_all, self._poly_starts, axis=0).tolist()
        m = 16 * self.CULL_MARGIN_PX
        out: list[tuple | None] = []
        for j, (poly, px, clip, (i0, i1)) in enumerate(zip(
                (*w.room, *w.table), polys, clipped, self._poly_slices, strict=True)):
            if px is None:
                out.append(None)
                continue
            if clip:
                pts = np.rint(px * 16).astype(np.int32)
                (x0, y0), (x1, y1) = pts.min(axis=0).tolist(), pts.max(axis=0).tolist()
            else:
                pts = q_all[i0:i1]
                (x0, y0), (x1, y1) = lo_all[j], hi_all[j]
            if x1 < -m or y1 < -m or x0 > 16 * self.w + m or y0 > 16 * self.h + m:
                out.append(None)
            elif poly.alpha >= 1.0:
                out.append(("poly", pts, poly.bgr, 1.0, 0, 0))
            else:
                r0 = max(int(px[:, 1].min()) - 1, 0)
                r1 = min(int(px[:, 1].max()) + 2, self.h)
                out.append(("poly", pts, poly.bgr, poly.alpha, r0, r1) if r0 < r1 else None)
        return out

    def _blob_ops(self, blobs: list[_Blob], px: np.ndarray, depth: np.ndarray
                  ) -> list[tuple | None]:
        """Display-list entries of blobs: ("ellipse", centre and half-axes in 1/16 px,
        colour, (col, row, radius px)); None for one out of view."""
        lam = self.cam.image_distance_px
        out: list[tuple | None] = []
        for b, (col, row), d in zip(blobs, px.tolist(), depth.tolist(), strict=True):
            if d < 0.1:
                out.append(None)
                continue
            ax = lam * b.half_w_m / d
            ay = lam * b.half_h_m / d
            if not (-ax < col < self.w + ax and -ay < row < self.h + ay):
                out.append(None)
                continue
            out.append(("ellipse", (round(col * 16), round(row * 16)),
                        (max(1, round(ax * 16)), max(1, round(ay * 16))), b.bgr,
                        (col, row, float(max(ax, ay)))))
        return out

    def _display_list(self, lens: np.ndarray, k: int) -> tuple[list, list]:
        """The background's drawing calls in order (room, people, the distractor behind
        the table, table, the distractor on the table) and the distractors in view."""
        w = self._world
        polys, clipped, px_all, bdepth = self._project_world(lens)
        bpx = px_all[-self._n_blobs:]
        nroom, npeople = len(w.room), len(w.people)
        pops = self._poly_ops(polys, clipped, px_all)
        ops = pops[:nroom]
        ops += self._blob_ops(w.people, bpx[:npeople], bdepth[:npeople])
        di = self._distractor(k)
        dist_op = None
        seen: list[tuple[float, float, float]] = []
        if di is not None:
            dist_op = self._blob_ops([w.distractors[di]], bpx[npeople + di:npeople + di + 1],
                                     bdepth[npeople + di:npeople + di + 1])[0]
            if dist_op is not None:
                col, row, rad = dist_op[4]
                if -rad < col < self.w + rad and -rad < row < self.h + rad:
                    seen.append(dist_op[4])
        on_table = di is not None and w.distractors[di].xyz_robot[2] <= \
            self.cfg.table.z_surface_m + 0.1
        if not on_table:
            ops.append(dist_op)
        ops += pops[nroom:]
        if on_table:
            ops.append(dist_op)
        return [o for o in ops if o is not None], seen

    def _draw(self, ops: list) -> np.ndarray:
        """Execute a display list over the wall colour (anti-aliased, 4 fractional bits)."""
        img = self._wall.copy()
        for op in ops:
            if op[0] == "ellipse":
                cv2.ellipse(img, op[1], op[2], 0, 0, 360, op[3], -1, cv2.LINE_AA, 4)
                continue
            _, pts, bgr, alpha, r0, r1 = op
            if alpha >= 1.0:
                cv2.fillPoly(img, [pts], bgr, cv2.LINE_AA, 4)
                continue
            band = img[r0:r1]
            over = band.copy()
            cv2.fillPoly(over, [pts - np.int32([0, r0 * 16])], bgr, cv2.LINE_AA, 4)
            cv2.addWeighted(over, alpha, band, 1.0 - alpha, 0.0, dst=band)
        return img

    def _background(self, lens: np.ndarray, k: int, truth: RenderTruth) -> np.ndarray:
        """The frame without the ball (read-only; the caller copies it).

        Cached by its display list: every drawing call's integer arguments (vertices and
        ellipse parameters in 1/16 px, colours, the blended band). A lens that moved by
        less than the drawing resolution everywhere in the picture (a parked robot, or one
        settling by micrometres) gives the same display list, hence the very same image,
        which is then reused instead of redrawn; an identical lens position and distractor
        skip the projection too."""
        if not self.fx.render_background:
            return self._plain
        di = self._distractor(k)
        lens_key = lens.tobytes()
        last = self._bg_last
        if self.cache_background and last is not None and last[0] == lens_key \
                and last[1] == di and last[2] in self._bg_cache:
            truth.distractors_px.extend(last[3])
            self.background_reuses += 1
            return self._bg_cache[last[2]]
        ops, seen = self._display_list(lens, k)
        truth.distractors_px.extend(seen)
        if not self.cache_background:
            self.background_draws += 1
            return self._draw(ops)
        key = tuple((o[0], o[1].tobytes(), *o[2:]) if o[0] == "poly" else o[:4] for o in ops)
        img = self._bg_cache.get(key)
        if img is None:
            img = self._draw(ops)
            img.flags.writeable = False
            self._bg_cache[key] = img
            while len(self._bg_cache) > self.BACKGROUND_CACHE_SIZE:
                self._bg_cache.popitem(last=False)
            self.background_draws += 1
        else:
            self._bg_cache.move_to_end(key)
            self.background_reuses += 1
        self._bg_last = (lens_key, di, key, seen)
        return img

    def _distractor(self, k: int) -> int | None:
        """The orange distractor present in this time window, if any: each window of
        DISTRACTOR_WINDOW_S holds one with probability ``distractor_rate``."""
        rate = self.fx.distractor_rate
        if rate <= 0:
            return None
        win = math.floor(k / self.cam.rate_hz / self.DISTRACTOR_WINDOW_S)
        if hash_u01(self.seed, win, 11) >= rate:
            return None
        n = len(self._world.distractors)
        return int(hash_u01(self.seed, win, 12) * n) % n

    def _occlusion(self, k: int) -> tuple[float, float, float] | None:
        """Active occluder (angle, depth, size as fractions of the ball radius) when an
        occlusion event started within the last 2-5 frames (start probability per frame
        ``occlusion_rate``)."""
        rate = self.fx.occlusion_rate
        if rate <= 0:
            return None
        for j in range(k, k - 6, -1):
            if hash_u01(self.seed, j, 21) < rate:
                dur = 2 + int(hash_u01(self.seed, j, 22) * 4)
                if k - j < dur:
                    return (hash_u01(self.seed, j, 23) * 2 * math.pi,
                            0.2 + 0.6 * hash_u01(self.seed, j, 24),
                            0.6 + 0.8 * hash_u01(self.seed, j, 25))
                return None
        return None

    # ------------------------------------------------------------------ ball
    def _ball(self, c_cam: np.ndarray, v_rel: np.ndarray | None, k: int,
              truth: RenderTruth) -> _BallLayer | None:
        """The ball's layer (``_sphere`` with the ball's radius, colour and occlusions)."""
        return self._sphere(c_cam, v_rel, k, truth, self.cfg.ball.radius_m, BALL_BGR, True)

    def _sphere(self, c_cam: np.ndarray, v_rel: np.ndarray | None, k: int,
                truth: RenderTruth, r: float, bgr: np.ndarray, occlusion: bool
                ) -> _BallLayer | None:
        """Ray-cast a matt sphere of radius ``r`` (the ball, a reference marker) at ``c_cam``
        (lens-relative) into its pixel box: coverage alpha and shading (the layer the caller
        composites, alpha = coverage); ``occlusion``: foreground objects may cover it.

        Motion blur: the coverage and shading are averaged over n sub-positions
        c + v_rel * exposure * (i / (n - 1) - 1/2), all n at once (arrays (n, rows, cols)).
        Cost control: at most PIXEL_SAMPLE_BUDGET pixel-samples per frame — a big (close)
        ball is ray-cast on a 2x / 4x coarser grid (then resized) and with fewer blur
        samples."""
        dist = float(np.linalg.norm(c_cam))
        if dist <= r * 1.0001:
            return None  # the lens is inside the ball: nothing sensible to draw
        ps = self._m @ c_cam
        travel = np.zeros(3)
        if self.fx.motion_blur and v_rel is not None and self.fx.exposure_s > 0:
            travel = np.asarray(v_rel, dtype=np.float64) * self.fx.exposure_s
            truth.blur_px = float(np.linalg.norm(travel) / max(ps[1], r)
                                  * self.cam.image_distance_px)
        # the centre and the ends of the exposure's travel, projected in one go
        pts = np.stack([c_cam, c_cam - travel / 2, c_cam + travel / 2])
        px3 = self._project_rel(pts)
        if ps[1] > 1e-6:
            truth.centre_px = (float(px3[0, 0]), float(px3[0, 1]))
        box = self._roi(pts[1:], r, px3[1:])
        if box is None:
            return None
        c0, c1, r0, r1 = box
        n_px = (c1 - c0) * (r1 - r0)
        step = 1 if n_px <= self.PIXEL_SAMPLE_BUDGET // 2 else (
            2 if n_px <= 2 * self.PIXEL_SAMPLE_BUDGET else 4)
        n_coarse = n_px // (step * step)
        n = min(self.MAX_BLUR_SAMPLES, max(1, math.ceil(truth.blur_px / 2.0)),
                max(1, self.PIXEL_SAMPLE_BUDGET // max(n_coarse, 1)))
        centres = [c_cam] if n == 1 else [c_cam + travel * (i / (n - 1) - 0.5)
                                           for i in range(n)]
        sl = (slice(r0, r1, step), slice(c0, c1, step))
        dx, dy, dz = self._rx[sl], self._ry[sl], self._rz[sl]
        lx, ly, lz = (float(v) for v in LIGHT_DIR)
        dl = dx * np.float32(lx) + dy * np.float32(ly) + dz * np.float32(lz)
        r2 = np.float32(r * r)
        # per sub-position constants, shaped (n, 1, 1) to broadcast over the box
        c32 = np.asarray(centres, dtype=np.float64).astype(np.float32)
        cx, cy, cz = (c32[:, i].reshape(n, 1, 1) for i in range(3))
        dn2s = [float(cc @ cc) for cc in centres]
        dn2 = np.asarray(dn2s, dtype=np.float32).reshape(n, 1, 1)
        # coverage: the silhouette edge is at perp = r; one pixel there spans
        # |c| cos(beta_edge) * rad_per_px metres of perp
        inv_edge = np.asarray([1.0 / (math.sqrt(max(d - r * r, 1e-12)) * self._rad_per_px
                                      * step) for d in dn2s], dtype=np.float32).reshape(n, 1, 1)
        # (the arrays (n, rows, cols) are computed in place, operation for operation as
        # the expressions in the comments: no fresh buffers per step)
        # t_c = d . c : distance along the unit ray d to the closest approach to c
        tc = dx * cx
        tmp = dy * cy
        tc += tmp
        tc += np.multiply(dz, cz, out=tmp)
        # perpendicular distance^2 of the ray from the centre: |c|^2 - t_c^2
        perp2 = np.multiply(tc, tc)
        np.maximum(np.subtract(dn2, perp2, out=perp2), 0, out=perp2)
        # a = clip((r - sqrt(perp2)) inv_edge + 1/2, 0, 1), 0 where t_c <= 0
        a = np.sqrt(perp2)
        np.subtract(r, a, out=a)
        a *= inv_edge
        a += 0.5
        np.clip(a, 0, 1, out=a)
        a[tc <= 0] = 0
        # shading: hit point t = t_c - sqrt(r^2 - perp^2), normal n = (t d - c) / r,
        # Lambert: ambient + diffuse max(0, n . l)
        th = np.subtract(r2, perp2, out=tmp)
        np.sqrt(np.maximum(th, 0, out=th), out=th)
        np.subtract(tc, th, out=th)
        cl = (c32[:, 0] * lx + c32[:, 1] * ly + c32[:, 2] * lz).reshape(n, 1, 1)
        # lam = (th dl - cl) / r ; shade = 0.62 + 0.38 max(lam, 0) ; a_shade = a shade
        lam = th
        lam *= dl
        lam -= cl
        lam *= np.float32(1.0 / r)
        np.maximum(lam, 0, out=lam)
        lam *= 0.38
        lam += 0.62
        a_shade = np.multiply(a, lam, out=lam)
        acc_a, acc_s = a[0].copy(), a_shade[0].copy()
        for i in range(1, n):  # summed in sub-position order
            acc_a += a[i]
            acc_s += a_shade[i]
        area = float(a[n // 2].sum()) * step * step  # the box holds every sub-position
        alpha = acc_a / np.float32(n)
        shade = np.where(acc_a > 1e-6, acc_s / np.maximum(acc_a, 1e-6), 0).astype(np.float32)
        if step > 1:  # back to full resolution: fine pixel x samples coarse x / step
            size = (c1 - c0, r1 - r0)
            up = np.float32([[1.0 / step, 0, 0], [0, 1.0 / step, 0]])
            flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
            alpha = cv2.warpAffine(alpha, up, size, flags=flags, borderMode=cv2.BORDER_REPLICATE)
            shade = cv2.warpAffine(shade, up, size, flags=flags, borderMode=cv2.BORDER_REPLICATE)
        truth.area_px = area
        if not (alpha > 0.5 / 255).any():
            return None
        truth.visible = area > 0.5 or bool((alpha > 0.5).any())
        # fully in view: the ball's coverage does not touch the image border
        truth.fully_in_view = truth.visible and not _touches_border(box, alpha, self.w, self.h)
        layer = _BallLayer(box, alpha, shade, bgr=bgr)
        # occlusion: a foreground object (a hand, a bat, a spectator's arm) over the ball
        occ = self._occlusion(k) if occlusion else None
        if occ is not None and truth.centre_px is not None and area > 1:
            ang, depth, size_f = occ
            rad = math.sqrt(area / math.pi)
            reach = rad * (1 + size_f - 2 * depth)
            ocx = truth.centre_px[0] + math.cos(ang) * reach
            ocy = truth.centre_px[1] + math.sin(ang) * reach
            centre16 = (round(ocx * 16), round(ocy * 16))
            rad16 = max(1, round(size_f * rad * 16))
            mask = np.zeros(alpha.shape, np.uint8)
            cv2.circle(mask, (centre16[0] - c0 * 16, centre16[1] - r0 * 16), rad16, 255, -1,
                       cv2.LINE_AA, 4)
            m = mask.astype(np.float32) / 255.0
            truth.occluded_fraction = float((m * alpha).sum() / max(alpha.sum(), 1e-6))
            layer.occluder = (centre16, rad16)
        return layer

    def _roi(self, centres: np.ndarray, r: float, px: np.ndarray | None = None
             ) -> tuple[int, int, int, int] | None:
        """Pixel box (c0, c1, r0, r1) that contains the ball at all sub-positions (the
        ends of its travel ``centres`` (2, 3), lens-relative; ``px`` their pixels)."""
        cc = np.asarray(centres)
        ps = cc @ self._m.T
        dn = np.linalg.norm(cc, axis=1)
        if (ps[:, 1] <= r * 1.05).any() or (dn <= r).any():
            return 0, self.w, 0, self.h  # very close / beside the lens: whole image
        if px is None:
            px, _ = project_points(cc, self.cam)
        cos_t = ps[:, 1] / dn
        rads = self.cam.image_distance_px * r / np.sqrt(dn * dn - r * r) / cos_t**2 * 1.15 + 3
        cols, rows = px[:, 0], px[:, 1]
        rad = max(rads)
        c0 = math.floor(min(cols) - rad)
        c1 = math.ceil(max(cols) + rad) + 1
        r0 = math.floor(min(rows) - rad)
        r1 = math.ceil(max(rows) + rad) + 1
        c0, c1, r0, r1 = max(c0, 0), min(c1, self.w), max(r0, 0), min(r1, self.h)
        if c0 >= c1 or r0 >= r1:
            return None
        return c0, c1, r0, r1

    def _draw_markers(self, bg: np.ndarray, lens: np.ndarray, lens_vel_robot, truth
                      ) -> np.ndarray:
        """The background with the reference markers (``sim.reference``: world-fixed matt
        spheres, blurred by the lens's own motion) composited over it (a copy): over all
        of the hall, so a marker must stand where nothing of it is in front (the default
        places, above and behind the far end of the table, are); the ball passes in front."""
        out = bg.copy()
        v_rel = None if lens_vel_robot is None else -np.asarray(lens_vel_robot, np.float64)
        r = self.cfg.sim.reference.radius_m
        for p in self._markers:
            mt = RenderTruth()
            layer = self._sphere(p - lens, v_rel, 0, mt, r, self._marker_bgr, False)
            if layer is not None:
                layer.composite(out, (0, 0))
            truth.markers.append(mt if layer is not None else None)
        return out

    # ------------------------------------------------------------------ flicker
    def _flicker_exposure_gain(self) -> float:
        """The flicker's amplitude as one exposure integrates it: the mean of
        sin(w tau + phi) over tau in [t - e/2, t + e/2] is sin(w t + phi) sin(w e/2) / (w e/2)
        (w = 2 pi flicker_hz, e = exposure_s): 0.76 at 100 Hz and 4 ms, 1 for an
        instantaneous exposure."""
        x = math.pi * self.fx.flicker_hz * self.fx.exposure_s
        return 1.0 if x < 1e-9 else math.sin(x) / x

    def _flicker(self, src: np.ndarray, dst: np.ndarray, g: float) -> None:
        """dst = flicker(src): out = min(255, floor(x g + 1/2)) per channel value (float32).

        ``cv2.convertScaleAbs`` (rounds half to even) computes the same map faster except
        at exact ties; it is used when it agrees with the table on all 256 values (a
        per-value map: then it agrees on every pixel), else the table (``cv2.LUT``). The
        choice is made once per gain (a frame maps its background and its ball region)."""
        if self._flicker_g != g:
            lut = np.clip(np.arange(256, dtype=np.float32) * np.float32(g) + 0.5, 0,
                          255).astype(np.uint8)
            alpha = float(np.float32(g))
            same = np.array_equal(cv2.convertScaleAbs(self._probe, alpha=alpha)[0], lut)
            self._flicker_g, self._flicker_map = g, (alpha if same else lut)
        f = self._flicker_map
        if isinstance(f, float):
            cv2.convertScaleAbs(src, dst=dst, alpha=f)
        else:
            cv2.LUT(src, f, dst=dst)

    # ------------------------------------------------------------------ public
    def render(self, ball_xyz_robot: np.ndarray | None, lens_xyz_robot: np.ndarray, t_s: float,
               ball_vel_robot: np.ndarray | None = None,
               lens_vel_robot: np.ndarray | None = None) -> tuple[np.ndarray, RenderTruth]:
        """One 480x640x3 uint8 BGR frame captured at ``t_s`` (mid-exposure) with the lens at
        ``lens_xyz_robot`` and the ball centre at ``ball_xyz_robot`` (None: no ball)."""
        lens = np.asarray(lens_xyz_robot, dtype=np.float64)
        k = self._frame_index(t_s)
        truth = RenderTruth()
        bg = self._background(lens, k, truth)
        if self._markers:
            bg = self._draw_markers(bg, lens, lens_vel_robot, truth)
        layer = None
        if ball_xyz_robot is not None:
            c_cam = np.asarray(ball_xyz_robot, dtype=np.float64) - lens
            v_rel = None
            if ball_vel_robot is not None:
                v_rel = np.asarray(ball_vel_robot, dtype=np.float64)
                if lens_vel_robot is not None:
                    v_rel = v_rel - np.asarray(lens_vel_robot, dtype=np.float64)
            layer = self._ball(c_cam, v_rel, k, truth)
        # illumination flicker: gain g = 1 + A s sin(2 pi f t + phi) (mains not locked to the
        # camera clock, so the phase drifts from frame to frame; s: averaged over the
        # exposure, ``_flicker_exposure_gain``); a per-pixel map, so the
        # background is copied through it and the ball's region (composited over the
        # unflickered background first) is mapped on its own
        amp = self.fx.flicker_amplitude
        g = None
        if amp > 0:
            g = 1.0 + amp * self._flicker_exposure_gain() * math.sin(
                2 * math.pi * self.fx.flicker_hz * t_s + self._flicker_phase)
            truth.flicker_gain = g
        img = np.empty_like(bg)
        if g is None:
            np.copyto(img, bg)
        else:
            self._flicker(bg, img, g)
        if layer is not None:
            c0, c1, r0, r1 = layer.region(self.w, self.h)
            work = bg[r0:r1, c0:c1].copy()
            layer.composite(work, (c0, r0))
            if g is not None:
                self._flicker(work, work, g)
            img[r0:r1, c0:c1] = work
        if self.fx.noise_sigma != self._noise_sigma:
            self._make_noise(self.fx.noise_sigma)
        if self.fx.noise_sigma > 0:
            ox = int(hash_u01(self.seed, k, 31) * self._pad)
            oy = int(hash_u01(self.seed, k, 32) * self._pad)
            cv2.add(img, self._noise_pos[oy:oy + self.h, ox:ox + self.w], dst=img)
            cv2.subtract(img, self._noise_neg[oy:oy + self.h, ox:ox + self.w], dst=img)
        return img, truth


def _touches_border(box: tuple[int, int, int, int], alpha: np.ndarray, w: int, h: int) -> bool:
    c0, c1, r0, r1 = box
    edges = []
    if c0 == 0:
        edges.append(alpha[:, 0])
    if c1 == w:
        edges.append(alpha[:, -1])
    if r0 == 0:
        edges.append(alpha[0, :])
    if r1 == h:
        edges.append(alpha[-1, :])
    return any(bool((e > 0.02).any()) for e in edges)


def _clip_near(ps: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon (sensor coordinates) to y_s >= near."""
    out = []
    n = len(ps)
    for i in range(n):
        a, b = ps[i], ps[(i + 1) % n]
        ina, inb = a[1] >= near, b[1] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[1]) / (b[1] - a[1])
            out.append(a + t * (b - a))
    return np.asarray(out)
