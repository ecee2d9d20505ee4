"""Arrival-timed setpoints: the setpoint that puts the robot on the target at the impact time.

Robot model (the product's belief, ``robot_model``): per axis a second-order planner behind a
transport delay d = plant_delay_s,

    r'' = wn^2 (u(t - d) - r) - 2 zeta wn r'

With the input held at u over an interval tau, the state s = (r, r') moves as

    s(tau) = Phi(tau) (s0 - (u, 0)) + (u, 0),   Phi(tau) = exp(A tau),
    A = [[0, 1], [-wn^2, -2 zeta wn]]

(closed form below, any zeta). ``ArrivalPlanner`` keeps an estimate of s, driven by the
setpoints actually sent and pulled toward the fed-back position, and the inputs still in the
delay pipe. Holding a new setpoint u from now on (it acts from now + d), the position at the
impact time t* is affine in u:

    r(t*) = a + b u,   a = [Phi(tau) s1]_0,  b = 1 - Phi_00(tau),  tau = t* - now - d

with s1 the state at now + d (the pipe's inputs applied). The setpoint that arrives on the
target x* at t* is u = (x* - a) / b, written as target + lead,

    u = x* + (x* - r_hold) / b,   r_hold = a + b x*  (where a plain setpoint x* would be)

With little time left (b small: the robot can no longer get there) the lead is capped at
|u - x*| <= max_gain |x* - r_hold|; with time to spare (b ~ 1 once the overshoot has died
out) u ~ x*; near the under-damped robot's peak time (b > 1) u falls short of the target.

The setpoints go through the safety limiter (velocity and acceleration bounds), which turns
a jump to u into a ramp -- and a lead, once given, cannot be taken back at once. So the linear
u is only the first guess: r(t*) is then computed by stepping the limiter (``limiter``, the
same ``SetpointLimiter`` arithmetic as the robot link's) and the model frame by frame from
the last sent setpoint, and u is corrected by the secant method (at most ``SOLVE_ITERATIONS``
simulations per axis, stopping within ``SOLVE_TOL_M``). What is solved for is the mean of r
over t* - w, t*, t* + w (``window_s``) rather than r(t*) alone: the predicted impact time is
uncertain by tens of milliseconds, and an early ball should not find the robot still on
its way. The controller re-solves it every frame (receding horizon), so new predictions are
taken up as they come.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from core.config import RobotModelConfig
from core.control.limits import SetpointLimiter

#: How many sent setpoints are kept (the delay pipe needs only those of the last d).
_SENT_KEPT = 64
#: Simulations per axis for the limiter-aware solve, and its tolerance on the window's
#: mean position (m).
SOLVE_ITERATIONS = 4
SOLVE_TOL_M = 0.002
#: How far ahead ``held_extremes`` follows a held setpoint at most (s): the limiter's ramp
#: across the workspace (~0.5 s) and the under-damped robot's overshoot after it.
HOLD_HORIZON_S = 1.5


def transition(wn_rad_s: float, zeta: float, tau_s: float) -> np.ndarray:
    """Phi(tau) = exp(A tau), A = [[0, 1], [-wn^2, -2 zeta wn]] (2x2), in closed form:

        exp(A t) = e^(sigma t) (C(t) I + S(t) (A - sigma I)),   sigma = -zeta wn,
        q^2 = sigma^2 - wn^2:  C = cos(nu t), S = sin(nu t) / nu  (q^2 = -nu^2 < 0)
                               C = cosh(q t), S = sinh(q t) / q    (q^2 > 0)
                               C = 1, S = t                        (q^2 = 0)
    """
    p00, p01, p10, p11 = _phi(wn_rad_s, zeta, tau_s)
    return np.array([[p00, p01], [p10, p11]])


def _phi(wn: float, zeta: float, tau: float) -> tuple[float, float, float, float]:
    """The entries (00, 01, 10, 11) of ``transition`` as plain floats (the planner's inner
    loop: numpy's per-call cost dominates 2x2 matrices)."""
    w2 = wn * wn
    sigma = -zeta * wn
    q2 = sigma * sigma - w2
    if q2 < -1e-12 * w2:
        nu = math.sqrt(-q2)
        c, s = math.cos(nu * tau), math.sin(nu * tau) / nu
    elif q2 > 1e-12 * w2:
        q = math.sqrt(q2)
        c, s = math.cosh(q * tau), math.sinh(q * tau) / q
    else:
        c, s = 1.0, tau
    e = math.exp(sigma * tau)
    zw = zeta * wn
    return e * (c + s * zw), e * s, -e * s * w2, e * (c - s * zw)


class ArrivalPlanner:
    """Robot-state estimate + arrival-timed setpoint for the lateral axes (x, z)."""

    def __init__(self, model: RobotModelConfig, max_gain: float = 1.5,
                 feedback_gain: float = 0.3, limiter: SetpointLimiter | None = None,
                 frame_period_s: float = 0.02, window_s: float = 0.04) -> None:
        if max_gain < 1.0:
            raise ValueError(f"arrival max_gain must be >= 1, got {max_gain}")
        if not 0.0 <= feedback_gain <= 1.0:
            raise ValueError(f"arrival feedback_gain must be in [0, 1], got {feedback_gain}")
        self.wn = 2.0 * math.pi * model.plant_wn_hz
        self.zeta = model.plant_zeta
        self.delay_s = model.plant_delay_s
        self.b_min = 1.0 / max_gain
        self.feedback_gain = feedback_gain
        self.limiter = limiter
        self.frame_period_s = float(frame_period_s)
        if not 0.0 <= window_s < 1.0:
            raise ValueError(f"arrival window_s must be in [0, 1) s, got {window_s}")
        self.window_s = float(window_s)
        self._phi_frame = _phi(self.wn, self.zeta, self.frame_period_s)
        # B = max_t |Phi_01(t)|: the free response's |r - u| <= |e| + B |r'| (Phi_00 <= 1)
        t_settle = 10.0 / (self.zeta * self.wn)
        phi01 = [abs(_phi(self.wn, self.zeta, t_settle * k / 2000)[1]) for k in range(2001)]
        self._b_free = max(phi01)
        # L = integral of |g|, g = wn^2 Phi_01 the impulse response (integral of g: 1)
        self._l1_gain = self.wn ** 2 * sum(phi01) * t_settle / 2000
        self.reset()

    def reset(self) -> None:
        """Forget the state (the next feedback starts it again, at rest)."""
        self._t: float | None = None
        self._s = np.zeros((2, 3))  # rows: position, velocity; columns x, y, z
        self._sent: deque[tuple[float, list[float]]] = deque(maxlen=_SENT_KEPT)

    def _input_at(self, t: float, hold: list[float]) -> list[float]:
        """The input acting at t: the newest setpoint sent at or before t - d (``hold``,
        the position, before any)."""
        u = None
        for ts, xyz in self._sent:
            if ts <= t - self.delay_s + 1e-12:
                u = xyz
            else:
                break
        return hold if u is None else u

    def _breaks(self, t0: float, t1: float) -> list[float]:
        """Times in (t0, t1) at which the acting input changes."""
        d = self.delay_s
        return [ts + d for ts, _ in self._sent if t0 < ts + d < t1]

    def _propagate(self, s: np.ndarray, t0: float, t1: float) -> np.ndarray:
        """The state at t1 from s at t0 under the inputs already sent (plain floats per
        axis: s = Phi (s - (u, 0)) + (u, 0) per constant-input segment)."""
        (r, v) = s.tolist()
        hold = list(r)
        ta = t0
        for tb in [*self._breaks(t0, t1), t1]:
            if tb > ta:
                u = self._input_at(ta, hold)
                p00, p01, p10, p11 = _phi(self.wn, self.zeta, tb - ta)
                e = [r[i] - u[i] for i in range(3)]
                r = [p00 * e[i] + p01 * v[i] + u[i] for i in range(3)]
                v = [p10 * e[i] + p11 * v[i] for i in range(3)]
                ta = tb
        return np.array([r, v])

    def update(self, now_s: float, feedback_xyz: np.ndarray | None) -> None:
        """Advance the estimate to now and pull its position toward the fed-back one."""
        if self._t is None:
            if feedback_xyz is None:
                return
            self._s = np.vstack([np.asarray(feedback_xyz, dtype=np.float64), np.zeros(3)])
            self._t = now_s
            return
        if now_s > self._t:
            self._s = self._propagate(self._s, self._t, now_s)
            self._t = now_s
        if feedback_xyz is not None:
            self._s[0] += self.feedback_gain * (np.asarray(feedback_xyz) - self._s[0])

    def note_sent(self, t_s: float, xyz: np.ndarray) -> None:
        """Record a setpoint that went to the robot (the newest per time replaces its own)."""
        xyz = [float(c) for c in np.asarray(xyz, dtype=np.float64).reshape(3)]
        if self._sent and abs(self._sent[-1][0] - t_s) < 1e-9:
            self._sent[-1] = (t_s, xyz)
        elif not self._sent or t_s > self._sent[-1][0]:
            self._sent.append((t_s, xyz))
        # only the input acting at now - d and the pipe after it are ever looked up
        while len(self._sent) > 1 and self._sent[1][0] <= t_s - self.delay_s - 0.1:
            self._sent.popleft()

    def _limiter_state(self, ax: int) -> tuple[float, float]:
        """The limiter's state on axis ``ax`` as the last two sent setpoints give it: the
        position and its velocity (needs two sent)."""
        (t_a, x_a), (t_b, x_b) = self._sent[-2], self._sent[-1]
        sp = float(x_b[ax])
        return sp, (sp - float(x_a[ax])) / max(t_b - t_a, 1e-6)

    def state_ahead(self, now_s: float) -> np.ndarray | None:
        """The estimated state (rows r, r'; columns x, y, z) at now + d, when the setpoint
        sent now starts to act (the pipe's inputs applied); None without a state or with
        fewer than two setpoints sent (the limiter's velocity is not known yet)."""
        if self._t is None or self.limiter is None or len(self._sent) < 2:
            return None
        return self._propagate(self._s, now_s, now_s + self.delay_s)

    def held_stays_inside(self, ax: int, u: float, s1: np.ndarray, lo: float,
                          hi: float) -> bool:
        """A cheap sufficient test that the response to u held stays inside [lo, hi]
        (``held_extremes`` need not run): the limiter's output stays in [m, M] = [min(sp, u),
        max(sp, u)] widened by its stopping distance v_sp^2 / (2 a_max); with c, h the
        middle and half width of [m, M], |r - c| <= |r1 - c| + B |r1'| + L h, L the
        impulse response's integral of |g|."""
        sp, v_sp = self._limiter_state(ax)
        stop = v_sp * v_sp / (2 * self.limiter.a_max)
        m, big_m = min(sp, u) - stop, max(sp, u) + stop
        c, h = (m + big_m) / 2, (big_m - m) / 2
        bound = abs(float(s1[0]) - c) + self._b_free * abs(float(s1[1])) + self._l1_gain * h
        return c + bound <= hi and c - bound >= lo

    def held_extremes(self, ax: int, u: float, s1: np.ndarray, lo: float,
                      hi: float) -> tuple[float, float]:
        """(min r, max r) on axis ``ax`` at the frame steps after now + d (state ``s1``,
        from ``state_ahead``) when u is requested every frame from now on: the limiter steps
        it from the last sent setpoint, as in ``_arrival``. Followed until the limiter has
        arrived on u and the free response about it, |r - u| <= |e| + B |r'| with
        B = max_t |Phi_01(t)|, can no longer leave [lo, hi], for at most
        HOLD_HORIZON_S; so a value outside [lo, hi] is the response's true extreme (on the
        frame grid) and one inside only says it stays inside."""
        dt = self.frame_period_s
        sp, v_sp = self._limiter_state(ax)
        llo, lhi = float(self.limiter.lo[ax]), float(self.limiter.hi[ax])
        u = min(max(u, llo), lhi)
        p00, p01, p10, p11 = self._phi_frame
        r, v = float(s1[0]), float(s1[1])
        r_min = r_max = r
        for _ in range(max(1, math.ceil(HOLD_HORIZON_S / dt))):
            sp_new = self.limiter.step_axis(sp, v_sp, u, llo, lhi, dt)
            v_sp, sp = (sp_new - sp) / dt, sp_new
            e = r - sp
            r, v = p00 * e + p01 * v + sp, p10 * e + p11 * v
            r_min, r_max = min(r_min, r), max(r_max, r)
            if abs(sp - u) < 1e-9 and abs(v_sp) < 1e-9:
                amp = abs(r - u) + self._b_free * abs(v)
                if u + amp <= hi and u - amp >= lo:
                    break
        return r_min, r_max

    def setpoint(self, target_xyz: np.ndarray, t_impact_s: float, now_s: float) -> np.ndarray:
        """Target + lead on x and z (y as given) so that the model arrives at t_impact_s;
        the target itself when the planner has no state or the impact is inside the delay."""
        target = np.asarray(target_xyz, dtype=np.float64)
        tau = t_impact_s - now_s - self.delay_s
        if self._t is None or tau <= 0 or not math.isfinite(tau):
            return target.copy()
        s1 = self._propagate(self._s, now_s, now_s + self.delay_s)
        phi = transition(self.wn, self.zeta, tau)
        b = 1.0 - phi[0, 0]
        # r_hold = a + b x*, with a = Phi00 r1 + Phi01 v1
        r_hold = phi[0, 0] * s1[0] + phi[0, 1] * s1[1] + b * target
        out = target.copy()
        lead = (target - r_hold) / max(b, self.b_min)
        for ax in (0, 2):
            u = float(target[ax] + lead[ax])
            if self.limiter is not None and len(self._sent) >= 2:
                cap = (1.0 / self.b_min) * abs(float(target[ax] - r_hold[ax]))
                u = self._solve_limited(ax, float(target[ax]), u, b, s1[:, ax], tau, cap)
            out[ax] = u
        return out

    def _solve_limited(self, ax: int, x_star: float, u0: float, b_lin: float,
                       s1: np.ndarray, tau: float, cap: float) -> float:
        """The u whose limited setpoint ramp puts the window's mean r on x_star (secant from
        u0, u kept inside the workspace and the lead cap)."""
        lo, hi = float(self.limiter.lo[ax]), float(self.limiter.hi[ax])
        lo_u, hi_u = max(lo, x_star - cap), min(hi, x_star + cap)

        def clip(u: float) -> float:
            return min(max(u, lo_u), hi_u)

        u_prev = clip(u0)
        f_prev = self._arrival(ax, u_prev, s1, tau) - x_star
        if abs(f_prev) < SOLVE_TOL_M:
            return u_prev
        u = clip(u_prev - f_prev / max(b_lin, self.b_min))
        for _ in range(SOLVE_ITERATIONS - 1):
            if u == u_prev:
                break
            f = self._arrival(ax, u, s1, tau) - x_star
            if abs(f) < SOLVE_TOL_M or f == f_prev:
                break
            u, u_prev, f_prev = clip(u - f * (u - u_prev) / (f - f_prev)), u, f
        return u

    def _arrival(self, ax: int, u: float, s1: np.ndarray, tau: float) -> float:
        """Mean r over the arrival window {t* - w, t*, t* + w} (the samples after now + d) on
        one axis when u is requested every frame from now on: the limiter steps from the
        last sent setpoint (and its velocity), each step acting a delay later."""
        dt = self.frame_period_s
        sp, v_sp = self._limiter_state(ax)
        lo, hi = float(self.limiter.lo[ax]), float(self.limiter.hi[ax])
        p00, p01, p10, p11 = self._phi_frame
        w = self.window_s
        samples = [t for t in (tau - w, tau, tau + w) if t > 0] if w > 0 else [tau]
        r, v = float(s1[0]), float(s1[1])
        t0, acc, k = 0.0, 0.0, 0
        while k < len(samples):
            sp_new = self.limiter.step_axis(sp, v_sp, u, lo, hi, dt)
            v_sp, sp = (sp_new - sp) / dt, sp_new
            e = r - sp
            while k < len(samples) and samples[k] <= t0 + dt:  # a sample inside this step
                q00, q01, _, _ = _phi(self.wn, self.zeta, samples[k] - t0)
                acc += q00 * e + q01 * v + sp
                k += 1
            r, v = p00 * e + p01 * v + sp, p10 * e + p11 * v
            t0 += dt
        return acc / len(samples)
