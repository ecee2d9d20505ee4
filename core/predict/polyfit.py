"""The seed's polynomial fit + continuous predictor (SPEC section 4, seed section 6.2).

Least squares from the first image of the trace (t measured from it, seed eqs. 19-20):

    X = a_x t + b_x,   Y = a_y t + b_y,   Z = a t^2 + b t + c

every accepted measurement weighted equally. A bounce found by the seed's detector (eq. 18,
``core.predict.bounce``) starts a new Z fit with the post-bounce points; until three of them
exist the pre-bounce parabola, fitted on the pre-bounce points only and continued through its
analytic bounce, stands in. The detector sees three points around the bounce; the segment
starts after the lowest, or at it when it is the middle one and lies after the bounce time
of the parabola through the points before it (the first point after the bounce).

Continuous predictor: t_impact solves Y = 0 (t = -b_y / a_y, a_y < 0), X_impact = X(t_impact).
SPEC 4 has t_impact after 2 measurements and Z after 3; the robot's setpoint needs X and Z
together, so the first impact is given at ``predictor.min_measurements`` (3) accepted ones.
If Z(t_impact) < Z_table a bounce is predicted: t_b solves Z(t_b) = Z_table, the rebound is
fully elastic (seed: Z'_post = -Z'_pre) and the new parabola is evaluated again, repeated
until Z_impact >= Z_table.

Outlier gate: the prediction's variance from the fit, R (1 + a^T (A^T A)^-1 a), plus R, per
axis, with R the seed's measurement variance (kalman.meas_var_m2, sigma 5 cm).
"""

from __future__ import annotations

import numpy as np

from core.config import RigConfig
from core.frames import BallObservation, Impact
from core.predict.base import Hypothesis, Predictor
from core.predict.bounce import detect_bounce, parabola_bounce_time, reflect_parabola

_MAX_BOUNCES = 8


class PolyPredictor(Predictor):
    """Seed polynomial fit (linear X, Y; quadratic Z per bounce segment) + analytic bounce."""

    name = "poly"

    def __init__(self, cfg: RigConfig) -> None:
        self._r = cfg.predictor.kalman.meas_var_m2
        super().__init__(cfg)

    def _restart(self) -> None:
        self._t: list[float] = []
        self._p: list[np.ndarray] = []
        self._t0: float | None = None
        self._seg = 0  # index of the first point of the current Z segment
        self._cx: np.ndarray | None = None  # (a, b) of X
        self._cy: np.ndarray | None = None
        self._cz: np.ndarray | None = None  # (a, b, c) of Z, the current segment
        self._ata2: np.ndarray | None = None  # its (A^T A)^-1
        self._cz_t_from = 0.0  # segment start (trace time) for the bounce search
        self._refractory = 0
        self.bounces_seen = 0

    # ------------------------------------------------------------------ fitting
    def _fit(self) -> None:
        t = np.asarray(self._t) - self._t0
        p = np.asarray(self._p)
        if len(t) >= 2:
            a1 = np.column_stack([t, np.ones_like(t)])
            coef, *_ = np.linalg.lstsq(a1, p[:, :2], rcond=None)
            self._cx, self._cy = coef[:, 0], coef[:, 1]
            self._ata1 = np.linalg.pinv(a1.T @ a1)
        self._use_z(self._z_fit(self._seg, len(t)))

    def _z_fit(self, i0: int, i1: int) -> tuple[np.ndarray, np.ndarray, float] | None:
        """The Z parabola of points i0..i1-1: ((a, b, c), (A^T A)^-1, the first point's
        trace time), or None with fewer than 3 points."""
        ts = np.asarray(self._t[i0:i1]) - self._t0
        if len(ts) < 3:
            return None
        a2 = np.column_stack([ts * ts, ts, np.ones_like(ts)])
        cz, *_ = np.linalg.lstsq(a2, np.asarray(self._p[i0:i1])[:, 2], rcond=None)
        return cz, np.linalg.pinv(a2.T @ a2), float(ts[0])

    def _use_z(self, fit: tuple[np.ndarray, np.ndarray, float] | None) -> None:
        """Make ``fit`` the current Z parabola (None: the current one stays)."""
        if fit is not None:
            self._cz, self._ata2, self._cz_t_from = fit

    def _z_pieces(self, t_until: float) -> tuple[list[tuple[float, np.ndarray]], list[float]]:
        """Piecewise Z parabolas [(t_start, (a, b, c)), ...] with elastic analytic bounces
        up to t_until (trace time), and the bounce times."""
        a, b, c = (float(q) for q in self._cz)
        pieces = [(-np.inf, np.array([a, b, c]))]
        t_from = self._cz_t_from
        bounces: list[float] = []
        for _ in range(_MAX_BOUNCES):
            tb = parabola_bounce_time(a, b, c, self.z_table_m, t_from)
            if tb is None or tb >= t_until:
                break
            a, b, c = reflect_parabola(a, b, tb, self.z_table_m, 1.0)
            pieces.append((tb, np.array([a, b, c])))
            bounces.append(tb)
            t_from = tb + 1e-9
        return pieces, bounces

    @staticmethod
    def _eval_z(pieces, t: np.ndarray) -> np.ndarray:
        z = np.empty_like(t)
        for i, tt in enumerate(t):
            coef = pieces[0][1]
            for t_start, cf in pieces:
                if tt >= t_start:
                    coef = cf
            z[i] = coef[0] * tt * tt + coef[1] * tt + coef[2]
        return z

    # ------------------------------------------------------------------ Predictor hooks
    def _hypotheses(self, obs: BallObservation) -> list[Hypothesis]:
        if self._cx is None or self._cz is None:
            return []
        tr = obs.t_capture_s - self._t0
        pieces, _ = self._z_pieces(tr + 1e-9)
        z_hat = np.array([self._cx[0] * tr + self._cx[1], self._cy[0] * tr + self._cy[1],
                          self._eval_z(pieces, np.array([tr]))[0]])
        v1 = np.array([tr, 1.0])
        v2 = np.array([tr * tr, tr, 1.0])
        var_xy = self._r * (1.0 + float(v1 @ self._ata1 @ v1))
        var_z = self._r * (1.0 + float(v2 @ self._ata2 @ v2))
        return [Hypothesis(z_hat, np.diag([var_xy, var_xy, var_z]))]

    def _ingest(self, obs: BallObservation, tag: object) -> None:
        if self._t0 is None:
            self._t0 = obs.t_capture_s
        self._t.append(obs.t_capture_s)
        self._p.append(obs.xyz_robot.copy())
        n = len(self._t)
        if self._refractory > 0:
            self._refractory -= 1
        elif n - self._seg >= 3:
            p = self.cfg.predictor
            zs = [q[2] for q in self._p[-3:]]
            if detect_bounce(self._t[-3:], zs, self.z_table_m, p.bounce_accel_mps2,
                             p.bounce_band_m):
                old = self._seg
                self._seg = self._first_post_bounce(n, int(np.argmin(zs)))
                # the stand-in until the new segment has 3 points: the pre-bounce points'
                self._use_z(self._z_fit(old, self._seg))
                self._refractory = 2
                self.bounces_seen += 1
        self._fit()

    def _first_post_bounce(self, n: int, lowest: int) -> int:
        """Where the new Z segment starts, the detector having fired on the last three of
        n points with the ``lowest``-th (0..2) of them lowest: after the lowest -- unless
        it is the middle one and comes after the bounce time of the parabola through the
        points up to the first of the three (all before the bounce), then at it (it was
        the first point after the bounce; kept out of the pre-bounce fit)."""
        k = n - 3 + lowest
        if lowest != 1:
            return k + 1
        pre = self._z_fit(self._seg, n - 2)
        if pre is None:
            return k + 1
        a, b, c = (float(q) for q in pre[0])
        tb = parabola_bounce_time(a, b, c, self.z_table_m, pre[2])
        return k if tb is not None and self._t[k] - self._t0 > tb else k + 1

    def _predict_impact(self) -> Impact | None:
        if self._cy is None or self._cz is None:
            return None
        ay, by = self._cy
        if ay >= 0:
            return None
        t_i = -by / ay
        t_last = self._t[-1] - self._t0
        if t_i < t_last - 0.5 or t_i - t_last > 3.0:
            return None
        pieces, tbs = self._z_pieces(t_i)
        x_i = self._cx[0] * t_i + self._cx[1]
        z_i = float(self._eval_z(pieces, np.array([t_i]))[0])
        bounces = []
        for tb in tbs:
            bounces.append((tb + self._t0, self._cx[0] * tb + self._cx[1],
                            self._cy[0] * tb + self._cy[1], self.z_table_m))
        v1 = np.array([t_i, 1.0])
        v2 = np.array([t_i * t_i, t_i, 1.0])
        cov = np.diag([self._r * float(v1 @ self._ata1 @ v1),
                       self._r * float(v2 @ self._ata2 @ v2)])
        return Impact(x_m=float(x_i), z_m=z_i, t_s=float(t_i + self._t0), covariance=cov,
                      bounces=tuple(bounces))

    def _trajectory(self, ts: np.ndarray) -> np.ndarray:
        tr = np.asarray(ts, dtype=np.float64) - self._t0
        pieces, _ = self._z_pieces(float(tr[-1]) + 1e-9)
        return np.column_stack([self._cx[0] * tr + self._cx[1], self._cy[0] * tr + self._cy[1],
                                self._eval_z(pieces, tr)])
