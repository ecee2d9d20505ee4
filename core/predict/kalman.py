"""The seed's Kalman filter + discrete predictor (SPEC section 4, seed section 6.1).

Per axis (X, Y, Z) a filterpy KalmanFilter with state x = [p, p'] (seed eqs. 15-16):

    x_k = F x_{k-1} + B u,   F = [[1, dt], [0, 1]],   B = [dt^2 / 2, dt]^T,
    u = 0 (X, Y) or -g (Z),  z = H x,  H = [1 0]

Initial state [x2, (x2 - x1) / (t2 - t1)] (seed eq. 17, = (x2 - x1) Fs at a constant rate),
initial covariance diag(R, 2 R / dt^2) (the covariance of that two-point estimate).
R = kalman.meas_var_m2 (seed: 2.5e-3 m^2, sigma 5 cm); Q = diag(q_pos, q_vel) per camera
interval (seed: 2.5e-3, 0.25), scaled by dt / T_camera when frames are missed.

Bounce: in the filter's own prediction, the seed's rule (z below Z_table -> z = Z_table, z'
flips); and the seed's detector on the raw heights (eq. 18, ``core.predict.bounce``) flips z'
when the model did not see it. Discrete predictor: iterate the same model (step
kalman.predict_step_s, the seed uses the camera interval) until Y < 0, applying the bounce
rule at each step; the crossing is linearly interpolated inside the last step.
Outlier gate: innovation covariance S = diag(P_pp + R) per axis.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from filterpy.kalman import KalmanFilter

from core.config import RigConfig
from core.frames import GRAVITY_MPS2, BallObservation, Impact
from core.predict.base import Hypothesis, Predictor
from core.predict.bounce import detect_bounce

_H = np.array([[1.0, 0.0]])


def _fb(dt: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([[1.0, dt], [0.0, 1.0]]), np.array([[0.5 * dt * dt], [dt]])


class KalmanPredictor(Predictor):
    """Seed Kalman filter (filterpy, one 2-state filter per axis) + discrete predictor."""

    name = "kalman"

    def __init__(self, cfg: RigConfig) -> None:
        k = cfg.predictor.kalman
        self._r = k.meas_var_m2
        self._q = np.diag([k.q_pos_m2, k.q_vel_m2ps2])
        self._t_cam = 1.0 / cfg.camera.rate_hz
        self._step = k.predict_step_s
        super().__init__(cfg)

    # ------------------------------------------------------------------ filter
    def _restart(self) -> None:
        self._kf: list[KalmanFilter] | None = None
        self._t_state: float | None = None
        self._raw: deque[tuple[float, np.ndarray]] = deque(maxlen=3)
        self._refractory = 0
        self.bounces_seen = 0

    def _u(self, axis: int) -> float:
        return -GRAVITY_MPS2 if axis == 2 else 0.0

    def _predicted(self, t: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Prior (x, P) per axis at t (with the seed's bounce rule on Z)."""
        dt = t - self._t_state
        f, b = _fb(dt)
        q = self._q * max(dt / self._t_cam, 1e-3)
        xs, ps = [], []
        for ax, kf in enumerate(self._kf):
            x = f @ kf.x + b * self._u(ax)
            p = f @ kf.P @ f.T + q
            xs.append(x)
            ps.append(p)
        xz = xs[2]
        if xz[0, 0] < self.z_table_m and xz[1, 0] < 0:
            xz[0, 0] = self.z_table_m
            xz[1, 0] = -xz[1, 0]
        return xs, ps

    def _hypotheses(self, obs: BallObservation) -> list[Hypothesis]:
        if self._kf is None:
            return []
        xs, ps = self._predicted(obs.t_capture_s)
        z_hat = np.array([x[0, 0] for x in xs])
        s = np.diag([p[0, 0] + self._r for p in ps])
        return [Hypothesis(z_hat, s)]

    def _ingest(self, obs: BallObservation, tag: object) -> None:
        t, xyz = obs.t_capture_s, obs.xyz_robot
        self._raw.append((t, xyz.copy()))
        if self._kf is None:
            if len(self._raw) < 2:
                return
            (t1, x1), (t2, x2) = self._raw[-2], self._raw[-1]
            dt = t2 - t1
            self._kf = []
            for ax in range(3):
                kf = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
                # seed eq. 17: [x2, (x2 - x1) Fs]
                kf.x = np.array([[x2[ax]], [(x2[ax] - x1[ax]) / dt]])
                kf.P = np.diag([self._r, 2.0 * self._r / (dt * dt)])
                kf.H = _H.copy()
                kf.R = np.array([[self._r]])
                self._kf.append(kf)
            self._t_state = t2
            return
        dt = t - self._t_state
        f, b = _fb(dt)
        q = self._q * max(dt / self._t_cam, 1e-3)
        for ax, kf in enumerate(self._kf):
            # x = F x + B u ; P = F P F' + Q
            kf.predict(u=np.array([[self._u(ax)]]), B=b, F=f, Q=q)
        kz = self._kf[2]
        if kz.x[0, 0] < self.z_table_m and kz.x[1, 0] < 0:  # seed rule inside the filter
            kz.x[0, 0] = self.z_table_m
            kz.x[1, 0] = -kz.x[1, 0]
            self._refractory = 2
        elif self._refractory > 0:
            self._refractory -= 1
        elif len(self._raw) == 3:
            ts = [r[0] for r in self._raw]
            zs = [r[1][2] for r in self._raw]
            p = self.cfg.predictor
            if detect_bounce(ts, zs, self.z_table_m, p.bounce_accel_mps2, p.bounce_band_m) \
                    and kz.x[1, 0] < 0:
                kz.x[1, 0] = -kz.x[1, 0]  # seed eq. 18 detector: flip the Z velocity
                self._refractory = 2
                self.bounces_seen += 1
        for ax, kf in enumerate(self._kf):
            kf.update(np.array([[xyz[ax]]]))
        self._t_state = t

    # ------------------------------------------------------------------ prediction
    def _state(self) -> np.ndarray:
        return np.array([[kf.x[0, 0], kf.x[1, 0]] for kf in self._kf])  # (3, 2): p, v

    def _iterate(self, t_end: float | None, record: list | None = None):
        """Iterate the model from the filter state until Y < 0 (or t_end); returns
        (t, state (3, 2) at the crossing, bounces) or None when it never crosses."""
        (x, vx), (y, vy), (z, vz) = self._state().tolist()
        t = self._t_state
        h = self._step
        g = GRAVITY_MPS2
        zt = self.z_table_m
        bounces = []
        if vy >= 0 or y <= 0:
            return None
        t_max = t + 3.0
        while t < t_max:
            if t_end is not None and t >= t_end:
                break
            px, py, pz, pvz = x, y, z, vz
            # p_k = p_{k-1} + v h (+ the gravity term in Z), seed eqs. 15-16 iterated
            x += vx * h
            y += vy * h
            z += vz * h - 0.5 * g * h * h
            vz -= g * h
            t += h
            if z < zt and vz < 0:  # the seed's rule: z' flips sign, z = Z_table
                z = zt
                vz = -vz
                bounces.append((t, x, y, z))
            if y < 0:
                w = py / (py - y)  # linear interpolation to Y = 0 inside the last step
                out = np.array([[px + w * (x - px), vx], [0.0, vy],
                                [pz + w * (z - pz), pvz + w * (vz - pvz)]])
                return t - h + w * h, out, bounces
            if record is not None:
                record.append((t, np.array([[x, vx], [y, vy], [z, vz]])))
        return None

    def _predict_impact(self) -> Impact | None:
        if self._kf is None or len(self._raw) < 2:
            return None
        res = self._iterate(None)
        if res is None:
            return None
        t_i, s, bounces = res
        # covariance of (x, z) at impact: constant-velocity propagation of the filter P
        tau = t_i - self._t_state
        cov = np.zeros((2, 2))
        for k, ax in enumerate((0, 2)):
            p = self._kf[ax].P
            j = np.array([1.0, tau])
            cov[k, k] = float(j @ p @ j)
        return Impact(x_m=float(s[0, 0]), z_m=float(s[2, 0]), t_s=float(t_i), covariance=cov,
                      bounces=tuple(bounces))

    def _trajectory(self, ts: np.ndarray) -> np.ndarray:
        rec: list = [(self._t_state, self._state())]
        self._iterate(float(ts[-1]), rec)
        if self._impact is not None:
            rec.append((self._impact.t_s, np.array(
                [[self._impact.x_m, 0], [0.0, 0], [self._impact.z_m, 0]])))
        tr = np.array([r[0] for r in rec])
        pr = np.array([r[1][:, 0] for r in rec])
        return np.column_stack([np.interp(ts, tr, pr[:, i]) for i in range(3)])
