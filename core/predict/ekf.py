"""Drag- and spin-aware extended Kalman filter + integrating predictor (SPEC section 8).

State (10): x = [p (3), v (3), k_d, s (3)], robot frame. Flight model (continuous time):

    p' = v
    v' = -g z_hat - k_d |v| v + s x v        (gravity, quadratic drag, Magnus lift)
    k_d' = 0, s' = 0                          (random walks through the process noise)

k_d = rho C_d A / (2 m) starts at the literature prior (C_d ~ 0.45) and is kept inside
[C_d,min, C_d,max]; the lift vector s = k_l omega (k_l = rho C_l A r / (2 m)) is estimated from
the curvature of the track (the component along v is unobservable and stays at its prior).
Nothing here reads ``cfg.sim``: the priors and bounds are ``predictor.ekf`` (the table's
restitution and friction priors: ``calibration.table_bounce`` where one is stored).

Start: p and v at the newest of the first ``init_points`` observations by a generalised
least-squares fit with each observation's own covariance (``_start_fit``), k_d at its prior,
s = 0.

Between images the state is integrated with RK4 (one step per image interval); a crossing of
Z_table (ball centre) inside a step, between the table's side lines and short of its far end
(``cfg.table``), is located by cubic Hermite interpolation and the bounce model of
``core.predict.bounce.table_bounce`` is applied there (restitution e, Coulomb friction mu on
the contact-point velocity; spin omega = s / k_l). Covariance:

    P = Phi P Phi^T + Q,  Phi = I + A dt + A^2 dt^2 / 2,  A = df/dx at the prior state

(through a bounce: the bounce map's Jacobian d(v', s') / d(v, s), which couples the rebound
velocity to the spin -- an observed rebound corrects the spin estimate -- and -e on z; the
e, mu uncertainty is added as velocity noise).
Measurement: z = H x = p, R = sigma_eps^2 c c^T + sigma_lat^2 diag(1, 0, 1) (monocular,
distance-dependent; see ``core.predict.measurements``). The update is filterpy's
ExtendedKalmanFilter.update.

Outliers: the gate tests the model's prediction and, near the table, the other bounce
decision (bounced / not bounced) as a second hypothesis, so that a bounce a few centimetres
off the model's timing is not mistaken for an outlier.

Impact: integrate from the current state with ``integrate_step_s`` (coarse) steps until Y
crosses 0, then locate the crossing inside the step (Hermite + one exact RK4 step). The
impact covariance is a linearised map of P: positions move by dp + tau dv + tau^2 / 2 da, and
a Y error becomes a time error converted with v_x / v_y, v_z / v_y at impact.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from core.config import EkfConfig, RigConfig
from core.frames import GRAVITY_MPS2, BallObservation, Impact
from core.predict.base import Hypothesis, Predictor
from core.predict.bounce import table_bounce
from core.predict.bounce_learning import BounceLearning, table_priors
from core.predict.measurements import measurement_cov

G = GRAVITY_MPS2
#: Bounces before the impact plane beyond which the integration gives up (no prediction).
MAX_BOUNCES = 3
_H = np.hstack([np.eye(3), np.zeros((3, 7))])


def _rk4(p, v, h, kd, s):
    """One RK4 step of (p, v) over h with constant k_d, s (tuples of floats); the
    acceleration a(v) = -g z - k_d |v| v + s x v is inlined for speed."""
    sx, sy, sz = s
    vx, vy, vz = v
    sqrt = math.sqrt
    sp = sqrt(vx * vx + vy * vy + vz * vz)
    a1x = -kd * sp * vx + sy * vz - sz * vy
    a1y = -kd * sp * vy + sz * vx - sx * vz
    a1z = -G - kd * sp * vz + sx * vy - sy * vx
    hh = 0.5 * h
    v2x, v2y, v2z = vx + hh * a1x, vy + hh * a1y, vz + hh * a1z
    sp = sqrt(v2x * v2x + v2y * v2y + v2z * v2z)
    a2x = -kd * sp * v2x + sy * v2z - sz * v2y
    a2y = -kd * sp * v2y + sz * v2x - sx * v2z
    a2z = -G - kd * sp * v2z + sx * v2y - sy * v2x
    v3x, v3y, v3z = vx + hh * a2x, vy + hh * a2y, vz + hh * a2z
    sp = sqrt(v3x * v3x + v3y * v3y + v3z * v3z)
    a3x = -kd * sp * v3x + sy * v3z - sz * v3y
    a3y = -kd * sp * v3y + sz * v3x - sx * v3z
    a3z = -G - kd * sp * v3z + sx * v3y - sy * v3x
    v4x, v4y, v4z = vx + h * a3x, vy + h * a3y, vz + h * a3z
    sp = sqrt(v4x * v4x + v4y * v4y + v4z * v4z)
    a4x = -kd * sp * v4x + sy * v4z - sz * v4y
    a4y = -kd * sp * v4y + sz * v4x - sx * v4z
    a4z = -G - kd * sp * v4z + sx * v4y - sy * v4x
    h6 = h / 6.0
    # p' = p + h/6 (v1 + 2 v2 + 2 v3 + v4);  v' = v + h/6 (a1 + 2 a2 + 2 a3 + a4)
    return ((p[0] + h6 * (vx + 2 * v2x + 2 * v3x + v4x),
             p[1] + h6 * (vy + 2 * v2y + 2 * v3y + v4y),
             p[2] + h6 * (vz + 2 * v2z + 2 * v3z + v4z)),
            (vx + h6 * (a1x + 2 * a2x + 2 * a3x + a4x),
             vy + h6 * (a1y + 2 * a2y + 2 * a3y + a4y),
             vz + h6 * (a1z + 2 * a2z + 2 * a3z + a4z)))


def _hermite_root(q0, q1, d0, d1, level):
    """Fraction tau in [0, 1] where the cubic Hermite through (q0, d0), (q1, d1) (d = slope
    times the step) reaches ``level``; Newton from the linear guess."""
    tau = (q0 - level) / (q0 - q1) if q0 != q1 else 0.5
    tau = min(max(tau, 0.0), 1.0)
    for _ in range(4):
        t2, t3 = tau * tau, tau * tau * tau
        h00, h10, h01, h11 = 2 * t3 - 3 * t2 + 1, t3 - 2 * t2 + tau, -2 * t3 + 3 * t2, t3 - t2
        f = h00 * q0 + h10 * d0 + h01 * q1 + h11 * d1 - level
        df = (6 * t2 - 6 * tau) * q0 + (3 * t2 - 4 * tau + 1) * d0 + \
            (-6 * t2 + 6 * tau) * q1 + (3 * t2 - 2 * tau) * d1
        if abs(df) < 1e-12:
            break
        tau = min(max(tau - f / df, 0.0), 1.0)
    return tau


def _rebound_fit(tau: np.ndarray, pts: np.ndarray, var: np.ndarray, acc0: np.ndarray,
                 jerk: np.ndarray) -> tuple[np.ndarray, float]:
    """Velocity and height (at tau = 0) of a rebound from its observations p_i at tau_i,
    weighted least squares per axis with the acceleration a(tau) = a0 + j tau known:

        p_i - a0 tau_i^2 / 2 - j tau_i^3 / 6 = p_0 + v tau_i

    Returns (v (3,), p_0 along z)."""
    fit = np.empty((3, 2))  # per axis (p_0, v)
    design = np.column_stack([np.ones_like(tau), tau])
    for ax in range(3):
        w = 1.0 / np.sqrt(var[:, ax])
        y = pts[:, ax] - 0.5 * acc0[ax] * tau * tau - jerk[ax] * tau ** 3 / 6.0
        fit[ax], *_ = np.linalg.lstsq(design * w[:, None], y * w, rcond=None)
    return fit[:, 1].copy(), float(fit[2, 0])


def _contact_time_error(height_m: float, slope_mps: float, accel_mps2: float,
                        max_s: float = 0.03) -> float | None:
    """How much earlier than the filter's bounce time t_b the ball left the table, from the
    rebound's fit: with tau = t - t_b and the true contact at tau = -delta (the ball centre
    at the table then), z - z_c = v' (tau + delta) + a (tau + delta)^2 / 2, so the fitted
    line's height at tau = 0 and its slope are

        h = v' delta + a delta^2 / 2,   s = v' + a delta
        =>  a delta^2 / 2 - s delta + h = 0,  delta = 2 h / (s + sqrt(s^2 - 2 a h)),
            v' = s - a delta.

    A bounce time a few ms late (the filter's pre-bounce track is extrapolated: the ball is
    below the view just before most bounces) otherwise reads e low by ~|a| delta / v_z:
    ~0.02 at 5 ms. None when the fit says no consistent rebound (no real root, v' < 0.1 m/s
    or |delta| > ``max_s``)."""
    disc = slope_mps * slope_mps - 2.0 * accel_mps2 * height_m
    if disc < 0 or slope_mps + math.sqrt(disc) <= 0:
        return None
    delta = 2.0 * height_m / (slope_mps + math.sqrt(disc))
    if slope_mps - accel_mps2 * delta < 0.1 or abs(delta) > max_s:
        return None
    return delta


class BallModel:
    """Flight + bounce integration with the EKF's parameters (literature priors; the table's
    bounce calibrated where it is)."""

    def __init__(self, cfg: RigConfig, z_table_m: float, ecfg: EkfConfig | None = None
                 ) -> None:
        """``ecfg``: the EKF's priors in force (``table_priors(cfg)`` when not given)."""
        e = ecfg if ecfg is not None else table_priors(cfg)
        area = math.pi * cfg.ball.radius_m ** 2
        self.radius_m = cfg.ball.radius_m
        self.kd_per_cd = e.air_density_kgpm3 * area / (2 * cfg.ball.mass_kg)
        self.k_lift = e.air_density_kgpm3 * e.lift_coefficient_prior * area * \
            cfg.ball.radius_m / (2 * cfg.ball.mass_kg)
        self.restitution = e.restitution_prior
        self.friction = e.friction_prior
        self.z_table_m = z_table_m
        # the table's side lines and far end (rig geometry, cfg.table); the near end is not
        # applied: a ball at table height in the last 25 cm before the paddle is below the
        # workspace anyway, and recorded tracks (table position in Y unknown) bounce there
        self.x_half_m = cfg.table.width_m / 2
        self.y_far_m = cfg.table.far_edge_y_m

    def on_table(self, p) -> bool:
        return abs(p[0]) <= self.x_half_m and p[1] <= self.y_far_m

    def bounce(self, v, s):
        """(v', s') after a table bounce; spin omega = s / k_l."""
        omega = np.asarray(s, dtype=np.float64) / self.k_lift
        v2, w2 = table_bounce(v, omega, self.restitution, self.friction, self.radius_m)
        return tuple(float(q) for q in v2), tuple(float(q) for q in w2 * self.k_lift)

    def bounce_sensitivity(self, v, s) -> tuple[np.ndarray, np.ndarray]:
        """(d(v', s') / de, d(v', s') / dmu) of the bounce map (6-vectors, central
        differences): how the rebound depends on the restitution and the friction the model
        assumes. A contact that ends rolling does not depend on mu (zero), one that slips
        throughout moves its tangential velocity by (1 + e) |v_z| per unit mu."""
        e0, mu0 = self.restitution, self.friction
        omega = np.asarray(s, dtype=np.float64) / self.k_lift
        out = []
        for de, dmu in ((1e-3, 0.0), (0.0, 1e-3)):
            vp, wp = table_bounce(v, omega, e0 + de, mu0 + dmu, self.radius_m)
            vm, wm = table_bounce(v, omega, e0 - de, max(mu0 - dmu, 0.0), self.radius_m)
            h = 2e-3 if dmu == 0.0 or mu0 >= 1e-3 else mu0 + 1e-3
            out.append(np.concatenate([vp - vm, (wp - wm) * self.k_lift]) / h)
        return out[0], out[1]

    def bounce_jacobian(self, v, s) -> np.ndarray:
        """d(v', s') / d(v, s) of the bounce map (6x6, central differences): the post-bounce
        velocity depends on the spin through the contact-point velocity, so an observed
        rebound updates the spin estimate through this coupling."""
        x0 = np.array([*v, *s], dtype=np.float64)
        jac = np.empty((6, 6))
        for i in range(6):
            d = 1e-4 * max(1.0, abs(x0[i]))
            xp, xm = x0.copy(), x0.copy()
            xp[i] += d
            xm[i] -= d
            vp, sp = self.bounce(tuple(xp[:3]), tuple(xp[3:]))
            vm, sm = self.bounce(tuple(xm[:3]), tuple(xm[3:]))
            jac[:, i] = (np.array([*vp, *sp]) - np.array([*vm, *sm])) / (2 * d)
        return jac

    def step(self, p, v, h, kd, s, bounce: bool = True, stop_y0: bool = False):
        """Integrate one step h with events. Returns (p, v, s, h_done, event) where event is
        None, ("bounce", dt_into_step, p, v_pre) or ("impact", dt_into_step)."""
        zt = self.z_table_m
        if bounce and p[2] < zt and v[2] < 0 and self.on_table(p):  # under the table: bounce
            v_pre = v
            v, s = self.bounce(v, s)
            p = (p[0], p[1], zt)
            return p, v, s, 0.0, ("bounce", 0.0, p, v_pre)
        pn, vn = _rk4(p, v, h, kd, s)
        tau_b = tau_y = None
        if bounce and pn[2] < zt <= p[2] and vn[2] < 0:
            tau_b = _hermite_root(p[2], pn[2], v[2] * h, vn[2] * h, zt)
        if stop_y0 and pn[1] < 0 <= p[1]:
            tau_y = _hermite_root(p[1], pn[1], v[1] * h, vn[1] * h, 0.0)
        if tau_y is not None and (tau_b is None or tau_y <= tau_b):
            hy = tau_y * h
            pe, ve = _rk4(p, v, hy, kd, s)
            return pe, ve, s, hy, ("impact", hy)
        if tau_b is not None:
            hb = tau_b * h
            pe, ve = _rk4(p, v, hb, kd, s) if hb > 0 else (p, v)
            if not self.on_table(pe):  # past the side lines: the ball falls by the table
                return pn, vn, s, h, None
            v_pre = ve
            ve, s = self.bounce(ve, s)
            pe = (pe[0], pe[1], zt)
            return pe, ve, s, hb, ("bounce", hb, pe, v_pre)
        return pn, vn, s, h, None


def _phi(a: np.ndarray, h: float) -> np.ndarray:
    """The state transition over h to second order: I + A h + A^2 h^2 / 2."""
    return np.eye(len(a)) + a * h + (a @ a) * (0.5 * h * h)


class EkfPredictor(Predictor):
    """EKF over position, velocity, drag factor and lift vector; impact by RK4 integration."""

    name = "ekf"

    def __init__(self, cfg: RigConfig, learning: BounceLearning | None = None) -> None:
        e = table_priors(cfg)
        self._ecfg = e
        self._model = BallModel(cfg, cfg.calibration.table_z_m + cfg.ball.radius_m, e)
        kpc = self._model.kd_per_cd
        self._kd0 = kpc * e.drag_coefficient_prior
        self._kd_lo = kpc * e.drag_coefficient_min
        self._kd_hi = kpc * e.drag_coefficient_max
        self._kd_sig = kpc * e.drag_coefficient_sigma
        # the session's rebounds (shared with the loop's other EKFs when it hands one in)
        self._learning = learning if learning is not None else BounceLearning()
        self._model.restitution, self._model.friction = self._learning.estimate(e)
        super().__init__(cfg)

    # ------------------------------------------------------------------ filter
    def min_measurements(self) -> int:
        """``predictor.ekf.min_measurements``: the filter starts from a fit through
        ``predictor.ekf.init_points`` observations (the first prediction needs both)."""
        return self._ecfg.min_measurements

    def resume_gap_s(self) -> float:
        """``predictor.ekf.resume_gap_s``: a ball out of view for longer than the new-ball gap
        (a lob above the camera's view) is resumed when it reappears where the filter
        expects it -- its velocity, drag and spin estimates are kept."""
        return self._ecfg.resume_gap_s

    def _restart(self) -> None:
        self._ekf: ExtendedKalmanFilter | None = None
        self._t_state: float | None = None
        self._early: list[BallObservation] = []  # observations before the filter starts
        self._cand: dict = {}
        self._pending = None  # a bounce the filter went through, to learn e and mu from
        self._post: list = []  # observations after that bounce
        self.bounces_seen = 0

    def _jacobian(self, x: np.ndarray) -> np.ndarray:
        """A = df/dx of the flight model at x (10x10)."""
        v = x[3:6]
        kd = x[6]
        s = x[7:10]
        sp = float(np.linalg.norm(v)) + 1e-9
        a = np.zeros((10, 10))
        a[0:3, 3:6] = np.eye(3)
        sx = np.array([[0, -s[2], s[1]], [s[2], 0, -s[0]], [-s[1], s[0], 0]])
        vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        a[3:6, 3:6] = -kd * (sp * np.eye(3) + np.outer(v, v) / sp) + sx
        a[3:6, 6] = -sp * v
        a[3:6, 7:10] = -vx
        return a

    def _q(self, dt: float) -> np.ndarray:
        e = self._ecfg
        q = np.zeros((10, 10))
        qa = e.q_accel_m2ps3
        for i in range(3):
            q[i, i] = qa * dt ** 3 / 3
            q[i, i + 3] = q[i + 3, i] = qa * dt ** 2 / 2
            q[i + 3, i + 3] = qa * dt
        q[6, 6] = e.q_drag_ps * dt * self._kd0 ** 2  # relative random walk
        q[7:10, 7:10] = np.eye(3) * e.q_lift_ps3 * dt
        return q

    def _propagate(self, x, p_cov, dt, mode="auto", t_force=0.0):
        """Prior (x, P, bounced) after dt. mode: "auto" (bounce when the model crosses the
        table), "off" (no bounce), "force" (bounce after t_force, snapped to the table)."""
        m = self._model
        pos, vel = tuple(x[0:3]), tuple(x[3:6])
        kd, s = float(x[6]), tuple(x[7:10])
        t_done = 0.0
        bounced = None
        s_pre = s
        info = None  # (time into dt, v before) of a bounce
        if mode == "force":
            if t_force > 0:
                pos, vel = _rk4(pos, vel, t_force, kd, s)
            v_pre = vel
            vel, s = m.bounce(vel, s)
            pos = (pos[0], pos[1], m.z_table_m)
            bounced = v_pre
            t_done = t_force
            info = (t_force, v_pre)
        # a frame's dt is one step (and one transition Phi from the Jacobian at x); a
        # longer one (a ball resumed after a gap, up to resume_gap_s) is integrated in steps
        # of at most integrate_step_s, Phi the product of theirs: one RK4 step and one
        # second-order Phi over 1 s missed the state by 4-20 cm
        stepped = dt > self._ecfg.integrate_step_s
        h_max = self._ecfg.integrate_step_s if stepped else dt
        phi = _phi(self._jacobian(x), t_done) if stepped and t_done > 0 else np.eye(10)
        guard, guard_max = 0, 8 + math.ceil(dt / h_max) if h_max > 0 else 8
        while dt - t_done > 1e-9 and guard < guard_max:
            guard += 1
            x_k = np.array([*pos, *vel, kd, *s]) if stepped else None
            pos, vel, s, h, ev = m.step(pos, vel, min(h_max, dt - t_done), kd, s,
                                        bounce=(mode == "auto" and bounced is None))
            if stepped:
                phi = _phi(self._jacobian(x_k), h) @ phi
            if ev is not None and ev[0] == "bounce":
                bounced = ev[3]
                info = (t_done + ev[1], ev[3])
            t_done += h
        xn = np.array([*pos, *vel, kd, *s])
        if not stepped:
            phi = _phi(self._jacobian(x), dt)
        pn = phi @ p_cov @ phi.T + self._q(dt)
        if bounced is not None:
            e = self._ecfg
            b = np.eye(10)
            b[2, 2] = -m.restitution
            jb = m.bounce_jacobian(bounced, s_pre)  # (v, s) -> (v', s'), spin coupling
            idx = [3, 4, 5, 7, 8, 9]
            b[np.ix_(idx, idx)] = jb
            pn = b @ pn @ b.T
            # the e, mu uncertainty: G_e G_e^T sigma_e^2 + G_mu G_mu^T sigma_mu^2 on (v, s)
            g_e, g_mu = m.bounce_sensitivity(bounced, s_pre)
            pn[np.ix_(idx, idx)] += (e.restitution_sigma ** 2 * np.outer(g_e, g_e) +
                                     e.friction_sigma ** 2 * np.outer(g_mu, g_mu))
            # ... and the contact model's own error (full rank: a rolling contact's
            # rebound would otherwise be certain along the directions it collapses)
            pn[3:6, 3:6] += e.bounce_velocity_sigma_mps ** 2 * np.eye(3)
            pn[7:10, 7:10] += e.bounce_spin_sigma_ps ** 2 * np.eye(3)
        return xn, 0.5 * (pn + pn.T), info

    def _hypotheses(self, obs: BallObservation) -> list[Hypothesis]:
        self._cand = {}
        if self._ekf is None:
            return []
        x, p_cov = self._ekf.x.reshape(-1), self._ekf.P
        dt = obs.t_capture_s - self._t_state
        r = measurement_cov(obs, self.cfg)
        xa, pa, bounced = self._propagate(x, p_cov, dt, "auto")
        hyps = [Hypothesis(xa[0:3], pa[0:3, 0:3] + r, "auto")]
        self._cand["auto"] = (xa, pa, bounced)
        zt = self._model.z_table_m
        near = min(x[2], xa[2]) < zt + self.cfg.predictor.bounce_band_m
        if near and bounced:
            xo, po, _ = self._propagate(x, p_cov, dt, "off")
            hyps.append(Hypothesis(xo[0:3], po[0:3, 0:3] + r, "off"))
            self._cand["off"] = (xo, po, None)
        elif near and x[5] < 0 and obs.xyz_robot[2] > xa[2]:
            vz = abs(x[5]) + 1e-6
            e = self._model.restitution
            back = (obs.xyz_robot[2] - xa[2]) / ((1 + e) * vz)
            t_force = min(max(dt - back, 0.0), dt)
            xf, pf, _ = cand = self._propagate(x, p_cov, dt, "force", t_force)
            hyps.append(Hypothesis(xf[0:3], pf[0:3, 0:3] + r, "force"))
            self._cand["force"] = cand
        return hyps

    def _start_fit(self, obs: list[BallObservation]) -> tuple[np.ndarray, np.ndarray]:
        """(p, v) at the newest of ``obs`` and their 6x6 covariance: the generalised least
        squares fit of z_i = p + v tau_i + a tau_i^2 / 2 (tau_i = t_i - t_newest <= 0, R_i
        each observation's own covariance), with a the flight model's acceleration at the
        prior drag and no lift, evaluated at the fit's own velocity (a second pass):

            [p; v] = (sum H_i^T R_i^-1 H_i)^-1 sum H_i^T R_i^-1 (z_i - a tau_i^2 / 2),
            H_i = [I, tau_i I].

        Two observations give the two-point start (p = z_2, v = the chord slope with the
        acceleration's mid-interval term, cov(v) = (R_1 + R_2) / dt^2); three or more give a
        velocity that one far-off depth cannot turn around (a two-point start from a depth
        8 % too far has the ball flying away, and the gate then rejects the good images
        after it)."""
        t_new = obs[-1].t_capture_s
        taus = [o.t_capture_s - t_new for o in obs]
        hs = [np.hstack([np.eye(3), tau * np.eye(3)]) for tau in taus]
        # H_i^T R_i^-1, and the normal matrix: neither depends on the acceleration
        hts = [h.T @ np.linalg.inv(measurement_cov(o, self.cfg))
               for h, o in zip(hs, obs, strict=True)]
        cov = np.linalg.inv(sum(ht @ h for ht, h in zip(hts, hs, strict=True)))
        zs = [np.asarray(o.xyz_robot, dtype=np.float64) for o in obs]
        gravity = np.array([0.0, 0.0, -G])
        a = gravity
        for _ in range(2):
            eta = sum(ht @ (z - 0.5 * tau * tau * a)
                      for ht, z, tau in zip(hts, zs, taus, strict=True))
            theta = cov @ eta
            v = theta[3:6]
            a = gravity - self._kd0 * float(np.linalg.norm(v)) * v
        return theta, 0.5 * (cov + cov.T)

    def _init_filter(self, obs: list[BallObservation]) -> None:
        e = self._ecfg
        theta, cov = self._start_fit(obs)
        x = np.concatenate([theta, [self._kd0], np.zeros(3)])
        p_cov = np.zeros((10, 10))
        p_cov[0:3, 0:3] = cov[0:3, 0:3]
        pv = cov[3:6, 3:6]
        w, vec = np.linalg.eigh(pv)
        if w.max() > e.init_vel_sigma_mps ** 2:  # cap it (keeps it positive definite)
            p_cov[3:6, 3:6] = (vec * np.minimum(w, e.init_vel_sigma_mps ** 2)) @ vec.T
        else:
            p_cov[3:6, 3:6] = pv
            p_cov[0:3, 3:6] = cov[0:3, 3:6]
            p_cov[3:6, 0:3] = cov[3:6, 0:3]
        p_cov[6, 6] = self._kd_sig ** 2
        p_cov[7:10, 7:10] = np.eye(3) * e.lift_sigma_prior_ps ** 2
        ekf = ExtendedKalmanFilter(dim_x=10, dim_z=3)
        ekf.x = x.reshape(10, 1)
        ekf.P = p_cov
        self._ekf = ekf
        self._t_state = obs[-1].t_capture_s

    def _ingest(self, obs: BallObservation, tag: object) -> None:
        if self._ekf is None:
            self._early.append(obs)
            if len(self._early) >= self._ecfg.init_points:
                self._init_filter(self._early)
                self._early = []
            return
        xn, pn, bounced = self._cand.get(tag or "auto") or self._propagate(
            self._ekf.x.reshape(-1), self._ekf.P, obs.t_capture_s - self._t_state, "auto")
        t_prev = self._t_state
        if bounced:
            self.bounces_seen += 1
            self._pending = (t_prev + bounced[0], bounced[1], 0)
            self._post = []
        ekf = self._ekf
        ekf.x = xn.reshape(10, 1)
        ekf.P = pn
        ekf.x_prior, ekf.P_prior = ekf.x.copy(), pn.copy()
        r = measurement_cov(obs, self.cfg)
        ekf.update(obs.xyz_robot.reshape(3, 1), lambda _x: _H, lambda xx: _H @ xx, R=r)
        x = ekf.x.reshape(-1)
        x[6] = min(max(x[6], self._kd_lo), self._kd_hi)
        sn = float(np.linalg.norm(x[7:10]))
        if sn > self._ecfg.lift_max_ps:
            x[7:10] *= self._ecfg.lift_max_ps / sn
        ekf.x = x.reshape(10, 1)
        ekf.P = 0.5 * (ekf.P + ekf.P.T)
        self._t_state = obs.t_capture_s
        self._cand = {}
        if self._pending is not None:
            self._post.append((obs.t_capture_s, obs.xyz_robot.copy(), np.diag(r).copy()))
            if not bounced:
                self._learn_bounce()

    def _learn_bounce(self) -> None:
        """Session estimate of restitution and friction from observed rebounds: once the
        ball has been seen for ``learn_after_s`` after a bounce, the rebound velocity v' is
        fitted to those observations (``_rebound_fit``: least squares with the model's
        acceleration along the rebound) and compared with the filter's pre-bounce velocity
        v, both at the contact time the rebound's height shows (``_contact_time_error``):
        e_obs = -v_z' / v_z and the friction reading mu_obs = |dv_t| / ((1 + e) |v_z|) (mu
        where the contact slipped throughout, less where it ended rolling). The estimate
        (``core.predict.bounce_learning``: the restitutions' running mean and the readings'
        slip/roll mixture, with the literature prior counted bounce_prior_weight times, kept
        inside the literature bounds) survives
        reset() and, through the loop's shared ``BounceLearning``, a new predictor (same
        ball, same table)."""
        t_b, v_pre, n = self._pending
        n += 1
        e = self._ecfg
        self._pending = (t_b, v_pre, n)
        if self._t_state - t_b < e.learn_after_s or n < 4:
            return
        self._pending = None
        if not e.learn_bounce or v_pre[2] > -0.5:
            return
        # rebound velocity from the raw post-bounce observations (unbiased by the prior):
        # _rebound_fit with the model's flight acceleration along the rebound, tau from the
        # filter's bounce time (its height at the contact then says how far off that was:
        # _contact_time_error)
        x = self._ekf.x.reshape(-1)
        v, kd, sl = x[3:6], float(x[6]), x[7:10]

        def accel(vel):
            return np.array([0.0, 0.0, -G]) - kd * float(np.linalg.norm(vel)) * vel + \
                np.cross(sl, vel)

        tau = np.array([o[0] - t_b for o in self._post])
        pts = np.array([o[1] for o in self._post])
        var = np.array([o[2] for o in self._post])
        if len(tau) < 3:
            return
        acc_now = accel(v)
        vel, z_fit = _rebound_fit(tau, pts, var, acc_now, np.zeros(3))
        # drag is largest just after the contact: the acceleration there, from the first
        # fit's rebound velocity, and a linear change to the filter's now
        acc = accel(vel)
        if tau[-1] > 1e-3:
            vel, z_fit = _rebound_fit(tau, pts, var, acc, (acc_now - acc) / tau[-1])
        m = self._model
        v_pre = np.array(v_pre, dtype=np.float64)
        delta = _contact_time_error(z_fit - m.z_table_m, vel[2], acc[2])
        if delta is not None:  # both velocities at the contact the rebound shows
            vel -= acc * delta   # v' = s - a delta
            v_pre -= acc * delta  # v(t_b - delta) = v(t_b) - a delta
        e_obs = -vel[2] / v_pre[2]
        dvt = math.hypot(vel[0] - v_pre[0], vel[1] - v_pre[1])
        # mu if the contact slipped throughout, less if it ended rolling: which one is left
        # to the learner's mixture (the spin before the bounce is hardly known here)
        mu_obs = dvt / ((1 + e_obs) * abs(v_pre[2]))
        self._learning.add(min(max(e_obs, 0.5), 1.0), mu_obs)
        m.restitution, m.friction = self._learning.estimate(e)

    def bounce_parameters(self) -> tuple[float, float, int]:
        """(restitution, friction, rebounds learned from) currently used by the model."""
        return self._model.restitution, self._model.friction, self._learning.n_rebounds

    # ------------------------------------------------------------------ prediction
    def state(self) -> np.ndarray | None:
        """Current state [p, v, k_d, s] (copy) or None."""
        return None if self._ekf is None else self._ekf.x.reshape(-1).copy()

    def drag_coefficient(self) -> float | None:
        """Estimated C_d (k_d / (rho A / 2 m))."""
        x = self.state()
        return None if x is None else float(x[6] / self._model.kd_per_cd)

    def _integrate(self, record: list | None = None):
        """From the state to the Y = 0 crossing: (t, p, v, bounces) or None."""
        x = self._ekf.x.reshape(-1)
        pos, vel = tuple(x[0:3]), tuple(x[3:6])
        kd, s = float(x[6]), tuple(x[7:10])
        if vel[1] >= 0 or pos[1] <= 0:
            return None
        t = self._t_state
        t_end = t + self._ecfg.horizon_s
        h = self._ecfg.integrate_step_s
        bounces = []
        m = self._model
        steps = 0
        while t < t_end:
            # a ball bouncing ever lower on the table (a bounce whose rebound dies out within
            # a step) would never advance t: it rolls, it is not flying to the paddle
            steps += 1
            if len(bounces) > MAX_BOUNCES or steps > 4 * self._ecfg.horizon_s / h + 50:
                return None
            s_pre = s
            pos, vel, s, hd, ev = m.step(pos, vel, h, kd, s, bounce=True, stop_y0=True)
            t += hd
            if record is not None:
                record.append((t, pos))
            if ev is not None:
                if ev[0] == "impact":
                    return t, pos, vel, bounces, x
                bounces.append((t, pos, ev[3], s_pre))
            if vel[1] >= 0:
                return None
        return None

    def _predict_impact(self) -> Impact | None:
        if self._ekf is None:
            return None
        res = self._integrate()
        if res is None:
            return None
        t_i, p_i, v_i, bounces, x = res
        tau = t_i - self._t_state
        a = self._jacobian(x)
        mm = np.zeros((3, 10))
        mm[:, 0:3] = np.eye(3)
        mm[:, 3:6] = tau * np.eye(3)
        mm[:, 6:10] = 0.5 * tau * tau * a[3:6, 6:10]
        vy = v_i[1] if abs(v_i[1]) > 1e-6 else -1e-6
        j = np.vstack([mm[0] - v_i[0] / vy * mm[1], mm[2] - v_i[2] / vy * mm[1]])
        cov = j @ self._ekf.P @ j.T
        e = self._ecfg
        for tb, _pb, vpre, spre in bounces:
            # a rebound velocity error dv' (from e, mu: G_e, G_mu) moves the impact by
            # (dv'_x - v_x / v_y dv'_y, dv'_z - v_z / v_y dv'_y) (t_i - t_b)
            after = t_i - tb
            g_e, g_mu = self._model.bounce_sensitivity(vpre, spre)
            for sig, g in ((e.restitution_sigma, g_e), (e.friction_sigma, g_mu)):
                d = np.array([g[0] - v_i[0] / vy * g[1], g[2] - v_i[2] / vy * g[1]]) * after
                cov += sig * sig * np.outer(d, d)
        cov = 0.5 * (cov + cov.T)
        return Impact(x_m=float(p_i[0]), z_m=float(p_i[2]), t_s=float(t_i), covariance=cov,
                      bounces=tuple((float(b[0]), float(b[1][0]), float(b[1][1]),
                                     float(b[1][2])) for b in bounces))

    def _trajectory(self, ts: np.ndarray) -> np.ndarray:
        rec: list = [(self._t_state, tuple(self._ekf.x.reshape(-1)[0:3]))]
        self._integrate(rec)
        tr = np.array([r[0] for r in rec])
        pr = np.array([r[1] for r in rec])
        return np.column_stack([np.interp(ts, tr, pr[:, i]) for i in range(3)])
