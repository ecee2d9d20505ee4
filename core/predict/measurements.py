"""Ball measurements in the robot frame (SPEC section 4): camera measurement + lens position at
capture time, and the monocular measurement-noise model.

The camera measures the ball relative to the lens. The lens rides on the paddle, so

    xyz_robot = xyz_camera + r(t_capture) + lens_offset

with r(t) the paddle position reported by the robot. The product does not know the capture
time on the robot clock: it knows when the image was *delivered*, and the calibrated
camera-vs-robot feedback delay difference d (seed: 135 ms, used as 7 camera intervals =
140 ms, ``predictor.camera_robot_delay_s``). The report that places the lens at the
capture is the one of

    t_report = t_delivered - d

and the robot position is looked up there in a short history (linear interpolation; up to
``predictor.robot_extrapolation_s`` past the newest report, extrapolated). The robot reports
the intermediate setpoint, which its actuator reaches about half a cycle later
(``predictor.report_lead_s``, 7 ms): a calibrated d includes that lead (the simulated rig's
markers find 141.5 ms: 135 ms of camera latency and ~7 ms), so the image was captured

    t_capture = t_report + report_lead_s

and that is the observation's time stamp for the filters. (Until 2026-12-14 t_report was the
stamp too: every observation 5 ms early on the default rig, 8 ms on the modern one, so every
predicted impact time and the hit command were early by as much.)

The camera sits on a rod (SPEC 1: H_camera = H_robot plus a 7.5 Hz resonance), so while the
robot accelerates the lens lags and rings about the reported position (a / wr^2, ~2 cm at
40 m/s^2). With ``predictor.rod_compensation`` the lens is the reports filtered through the
product's rod model (``robot_model.rod_resonance_hz``, ``rod_zeta``):

    c'' = wr^2 (r - c) - 2 zeta_r wr c'     (r ramping linearly between reports, exact)

and xyz_robot = xyz_camera + c(t_capture) + lens_offset.

Noise: the pose is c = (u, lambda_p, -v) sqrt(pi) r / sqrt(m00), so an error in the area
m00 scales the whole camera-frame vector c: c (1 + eps), sigma_eps = 1/2 sigma_m00 / m00 =
sigma_Y / Y, with sigma_Y = max(floor, rel_y * Y_camera) growing with distance; the centroid
error adds sigma_lat = centroid_px * Y / lambda_p across the optical axis. Hence

    R = sigma_eps^2 c c^T + sigma_lat^2 diag(1, 0, 1)

A ball cut by the image border is measured from the circle through its visible outline;
its measurement's ``quality`` q (the disc's share in view, ``visible_share``) scales sigma_Y
to sigma_Y / q. ``BallObservation.sigma_m`` carries sigma_Y; ``to_robot_frame`` returns a
``RayObservation`` that also carries the lens position, so the filters know
c = xyz_robot - lens (without it c is approximated by (0, Y, 0), i.e.
R = diag(sigma_lat^2, sigma_Y^2, sigma_lat^2)).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections import deque
from dataclasses import dataclass

import numpy as np

from core.config import RigConfig
from core.frames import BallFeatures, BallMeasurement, BallObservation


@dataclass(frozen=True, slots=True)
class RayObservation(BallObservation):
    """A BallObservation that also knows the lens position at capture (robot frame)."""

    lens_xyz_robot: np.ndarray | None = None


class RobotHistory:
    """The last ``maxlen_s`` seconds of reported paddle positions, robot frame."""

    def __init__(self, maxlen_s: float = 3.0) -> None:
        if not maxlen_s > 0:
            raise ValueError(f"RobotHistory: maxlen_s must be > 0, got {maxlen_s}")
        self.maxlen_s = float(maxlen_s)
        self._t: deque[float] = deque()
        self._xyz: deque[np.ndarray] = deque()
        self._rod_par: tuple[float, float] | None = None
        self._rod: deque[np.ndarray] = deque()  # rod-tip position per report (lazy)
        self._rod_state: tuple[np.ndarray, np.ndarray] | None = None  # (c, c') at the last
        self._rod_cache: dict = {}

    def __len__(self) -> int:
        return len(self._t)

    def clear(self) -> None:
        self._t.clear()
        self._xyz.clear()
        self._rod.clear()
        self._rod_state = None

    # ------------------------------------------------------------ camera rod deflection
    def _rod_step(self, dt: float) -> np.ndarray:
        """Exact discretisation over dt of the rod c'' = wr^2 (r - c) - 2 zeta wr c' driven by
        a report r ramping linearly from r0 to r1: state' = M state, state = (c, c', r, r'),
        returns expm(M dt) (4x4), cached per dt."""
        key = round(dt, 7)
        m = self._rod_cache.get(key)
        if m is None:
            from scipy.linalg import expm

            wr, zeta = self._rod_par
            a = np.zeros((4, 4))
            a[0, 1] = 1.0
            a[1, 0], a[1, 1], a[1, 2] = -wr * wr, -2 * zeta * wr, wr * wr
            a[2, 3] = 1.0
            m = expm(a * dt)
            if len(self._rod_cache) > 256:
                self._rod_cache.clear()
            self._rod_cache[key] = m
        return m

    def _rod_update(self) -> None:
        """Rod-tip positions for the reports not yet filtered (from rest at the first)."""
        n_done = len(self._rod)
        for i in range(n_done, len(self._t)):
            r1 = self._xyz[i]
            if self._rod_state is None or i == 0:
                self._rod_state = (r1.copy(), np.zeros(3))
            else:
                dt = self._t[i] - self._t[i - 1]
                r0 = self._xyz[i - 1]
                c, cv = self._rod_state
                if dt > 0:
                    m = self._rod_step(dt)
                    rv = (r1 - r0) / dt
                    c, cv = (m[0, 0] * c + m[0, 1] * cv + m[0, 2] * r0 + m[0, 3] * rv,
                             m[1, 0] * c + m[1, 1] * cv + m[1, 2] * r0 + m[1, 3] * rv)
                self._rod_state = (c, cv)
            self._rod.append(self._rod_state[0].copy())

    def camera_at(self, t_s: float, rod_hz: float, rod_zeta: float,
                  extrapolate_s: float = 0.0) -> np.ndarray | None:
        """Camera (rod tip) position at ``t_s``: the reported positions filtered through the
        camera rod's resonance (SPEC 1: H_camera = H_robot + a 7.5 Hz resonance; the product's
        ``robot_model.rod_*``) -- while the robot accelerates the camera lags and then rings
        about the reported position by a/wr^2 (~2 cm at 40 m/s^2). Interpolated between
        reports like ``at``; None where ``at`` is None."""
        par = (2 * math.pi * float(rod_hz), float(rod_zeta))
        if self._rod_par != par:
            self._rod_par = par
            self._rod_cache = {}
            self._rod.clear()
            self._rod_state = None
        base = self.at(t_s, extrapolate_s)
        if base is None:
            return None
        self._rod_update()
        i = bisect_right(self._t, t_s)
        if i <= 0:
            return self._rod[0].copy()
        if i >= len(self._t):  # extrapolated: the last deflection carried on
            return base + (self._rod[-1] - self._xyz[-1])
        t0, t1 = self._t[i - 1], self._t[i]
        w = (t_s - t0) / (t1 - t0)
        return (1.0 - w) * self._rod[i - 1] + w * self._rod[i]

    def add(self, t_s: float, xyz_robot) -> None:
        """Append a report; reports must come in time order (an older one is refused)."""
        xyz = np.asarray(xyz_robot, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(xyz)) or not np.isfinite(t_s):
            raise ValueError(f"RobotHistory.add: non-finite report t={t_s} xyz={xyz}")
        if self._t and t_s < self._t[-1]:
            raise ValueError(
                f"RobotHistory.add: report at t={t_s:.4f} s is older than the last "
                f"({self._t[-1]:.4f} s)")
        if self._t and t_s == self._t[-1]:
            if not np.array_equal(xyz, self._xyz[-1]):
                self._xyz[-1] = xyz
                self._rod.clear()  # refiltered from the oldest report when next asked
                self._rod_state = None
            return
        self._t.append(float(t_s))
        self._xyz.append(xyz)
        while self._t and self._t[0] < t_s - self.maxlen_s:
            self._t.popleft()
            self._xyz.popleft()
            if self._rod:
                self._rod.popleft()

    @property
    def span(self) -> tuple[float, float] | None:
        return (self._t[0], self._t[-1]) if self._t else None

    def at(self, t_s: float, extrapolate_s: float = 0.0) -> np.ndarray | None:
        """Paddle position at ``t_s`` by linear interpolation; None outside the kept span,
        except up to ``extrapolate_s`` after the newest report: there the last two reports'
        velocity carries it on (p_n + (p_n - p_{n-1}) (t - t_n) / (t_n - t_{n-1}))."""
        if self._t and self._t[-1] < t_s <= self._t[-1] + extrapolate_s:
            if len(self._t) < 2:
                return self._xyz[-1].copy()
            t0, t1 = self._t[-2], self._t[-1]
            return self._xyz[-1] + (self._xyz[-1] - self._xyz[-2]) * ((t_s - t1) / (t1 - t0))
        if not self._t or t_s < self._t[0] or t_s > self._t[-1]:
            return None
        ts = np.fromiter(self._t, dtype=np.float64, count=len(self._t))
        i = int(np.searchsorted(ts, t_s, side="right"))
        if i >= len(ts):
            return self._xyz[-1].copy()
        t0, t1 = ts[i - 1], ts[i]
        w = (t_s - t0) / (t1 - t0)
        return (1.0 - w) * self._xyz[i - 1] + w * self._xyz[i]


def sigma_along_axis_m(y_camera_m: float, cfg: RigConfig) -> float:
    """sigma_Y = max(floor, rel_y * Y): the monocular depth error grows with distance."""
    p = cfg.predictor
    return max(p.meas_sigma_floor_m, p.meas_sigma_rel_y * abs(float(y_camera_m)))


#: the smallest quality a measurement is given (a sliver of the disc: sigma_Y x 20 at most)
MIN_QUALITY = 0.05


def visible_share(visible: BallFeatures, disc: BallFeatures) -> float:
    """quality of a ball cut by the image border: the share of its disc in view,
    q = m00_visible / (pi R^2), clipped to [MIN_QUALITY, 1]. The disc's radius comes from a
    circle fit on the visible outline, whose error grows as the arc shrinks; the noise model
    scales sigma_Y by 1/q (see ``to_robot_frame``)."""
    if not (disc.m00 > 0 and math.isfinite(visible.m00)):
        return MIN_QUALITY
    return min(1.0, max(MIN_QUALITY, visible.m00 / disc.m00))


def measurement_cov(obs: BallObservation, cfg: RigConfig) -> np.ndarray:
    """3x3 R = sigma_eps^2 c c^T + sigma_lat^2 diag(1, 0, 1) (robot frame; the camera axes are
    parallel to the robot's). c = xyz_robot - lens when the observation carries the lens,
    else (0, sigma_m / rel, 0) (the optical axis)."""
    p = cfg.predictor
    sig_y = float(obs.sigma_m)
    lens = getattr(obs, "lens_xyz_robot", None)
    if lens is not None:
        c = np.asarray(obs.xyz_robot, dtype=np.float64) - np.asarray(lens, dtype=np.float64)
        y = max(abs(float(c[1])), 1e-3)
    else:
        y = max(sig_y / p.meas_sigma_rel_y, 1e-3)
        c = np.array([0.0, y, 0.0])
    eps = sig_y / y
    lat = p.meas_centroid_sigma_px * y / cfg.calibration.image_distance_px
    r = (eps * eps) * np.outer(c, c)
    r[0, 0] += lat * lat
    r[2, 2] += lat * lat
    r[1, 1] += 1e-12
    return r


def lens_report_time(t_delivered_s: float, cfg: RigConfig) -> float:
    """The report time (robot clock) whose report places the lens at the capture of an
    image delivered at ``t_delivered_s``: t_delivered - camera_robot_delay_s."""
    return float(t_delivered_s) - cfg.predictor.camera_robot_delay_s


def capture_time_estimate(meas: BallMeasurement, cfg: RigConfig,
                          t_delivered_s: float | None) -> float:
    """The observation's time stamp: t_delivered - camera_robot_delay_s + report_lead_s (the
    capture itself, the reports leading the paddle by report_lead_s), or meas.t_capture_s
    if no delivery time is given."""
    if t_delivered_s is None:
        return float(meas.t_capture_s)
    return lens_report_time(t_delivered_s, cfg) + cfg.predictor.report_lead_s


def lens_at(t_capture_s: float, history: RobotHistory, cfg: RigConfig) -> np.ndarray | None:
    """The lens position (robot frame) at a capture: the robot's position then (through the
    camera rod's resonance with ``predictor.rod_compensation``) + the calibrated lens offset;
    None when the history does not cover that time."""
    # a short camera delay (modern rig: 10 ms) puts the capture after the newest robot
    # report (every 14 ms, plus its transport): carry the last reports on for that long
    p = cfg.predictor
    if p.rod_compensation:
        rm = cfg.robot_model
        r = history.camera_at(t_capture_s, rm.rod_resonance_hz, rm.rod_zeta,
                              p.robot_extrapolation_s)
    else:
        r = history.at(t_capture_s, p.robot_extrapolation_s)
    if r is None:
        return None
    return r + np.asarray(cfg.calibration.lens_offset_m, dtype=np.float64)


def to_robot_frame(meas: BallMeasurement, history: RobotHistory, cfg: RigConfig,
                   t_delivered_s: float | None = None, *,
                   lens_xyz_robot: np.ndarray | None = None) -> BallObservation | None:
    """xyz_robot = xyz_camera + r(t_delivered - camera_robot_delay_s) + lens_offset, time
    stamped ``capture_time_estimate``; None when the robot position at that time is not in
    the history (up to ``predictor.robot_extrapolation_s`` past the
    newest report it is extrapolated) or the measurement is not finite. ``lens_xyz_robot``:
    ``lens_at`` for this capture when the caller has already looked it up."""
    xyz_cam = np.asarray(meas.xyz_camera, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(xyz_cam)):
        return None
    t_cap = capture_time_estimate(meas, cfg, t_delivered_s)
    if lens_xyz_robot is not None:
        lens = lens_xyz_robot
    else:
        t_lens = t_cap if t_delivered_s is None else lens_report_time(t_delivered_s, cfg)
        lens = lens_at(t_lens, history, cfg)
    if lens is None:
        return None
    # a measurement of quality q (a border-cut ball: its visible share) has sigma_Y / q, and
    # its path's multiplier (coverage area, the set's own area) on top
    q = min(1.0, max(MIN_QUALITY, float(meas.quality)))
    k = float(meas.sigma_scale)
    if not (math.isfinite(k) and k > 0):
        raise ValueError(f"sigma_scale must be > 0, got {meas.sigma_scale}")
    return RayObservation(t_capture_s=t_cap, xyz_robot=xyz_cam + lens,
                          sigma_m=sigma_along_axis_m(xyz_cam[1], cfg) * k / q,
                          lens_xyz_robot=lens)
