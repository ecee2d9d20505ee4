"""The simulated 3-axis Cartesian robot: setpoint -> paddle, feedback and camera-lens motion.

Signal chain per axis (SPEC section 1, seed section 5 / appendix C), all on simulated time::

    u (setpoint, CAN) --ZOH @ cycle_s--> u_l --transport delay d_t--> planner (2nd order,
    wn = plant_wn_hz, zeta = plant_zeta, |v| <= v_act, |a| <= a_act) --> r (intermediate
    setpoint = what the robot *reports*) --motor lag tau_m--> m (actuator) --+stroke(t)-->
    p (paddle centre) --rod resonance (rod_resonance_hz, rod_zeta)--> c (camera) ;
    lens = c + camera.lens_offset_m

Planner (continuous form, integrated exactly on 1 ms sub-steps with a zero-order-held input,
then saturated):

    r'' = wn^2 (u_l(t - d_t) - r) - 2 zeta wn r'         (then |r'| <= v_act, |r''| <= a_act)

Motor loop (first order):            tau_m m' = r - m
Rod (base-driven 2nd order):         c'' = wr^2 (p - c) - 2 zeta_r wr c'

Delays. ``plant_delay_s`` is the mean delay from a setpoint to the reported r as the loop
reads it (what a step test finds, tests/core/sim/test_robot.py): the command waits on
average half a cycle for the next 14 ms latch, and the 14 ms feedback is on average half a
cycle old when the loop reads it, so the pure transport delay inside is
``d_t = plant_delay_s - cycle_s`` (11 ms by default). A sampled-data identification at the
loop rate adds its own half-period setpoint hold on top (core.ident.report does the same), so
with the default ``plant_delay_s = 0.025`` a 50 Hz identification finds SPEC section 1's 35 ms
(H_robot) and, with the camera's 135 ms latency, its 170 ms camera path.
The actuator lags the reported intermediate setpoint by ``motor_lag_s`` (half a cycle): the
robot reports a slightly *future* position, which cancels the feedback's own age (the seed:
"because of the delay in feedback the error introduced by sending a future position is
neglectable"). So u -> actual paddle is also ~35 ms, and u -> camera seen in an image
captured 135 ms before it is delivered is ~170 ms (SPEC section 1).

Hit stroke (pre-programmed Y move, robot planner; not subject to the setpoint limits).
With L = stroke_latency_s, D = stroke_duration_s, depth = stroke_depth_m,
T = (D - L) / 2 and v_c = depth pi / (2 T) (the forward speed through the contact, 2.2 m/s
by default), the Y offset at tau = t - t_start is::

    0 <= tau < L       : v_c tau^2 (tau - L) / L^2          backswing from rest, back to 0
    L <= tau < L + T   : depth sin(pi/2 (tau - L) / T)      forward through contact
    L+T <= tau < D     : depth (1 + cos(pi (tau - L - T) / T)) / 2    return
    otherwise          : 0

so the paddle passes its setpoint Y (contact-ready) exactly at t_start + L, moving forward
at v_c, with continuous velocity throughout: the backswing starts from rest (velocity 0,
acceleration -2 v_c / L), reaches -4 v_c L / 27 (2 cm) at 2 L / 3 and arrives at the
contact position at v_c. (Until 2026-12-14 it was -w sin(pi tau / L), w = depth L / (2 T),
which starts with a velocity step from rest to -2.2 m/s that no actuator makes.) A hit
controller therefore starts the stroke at t_impact - stroke_latency_s.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections import deque

import numpy as np

from core.config import RigConfig

#: Integration sub-step upper bound (s); the actual sub-step divides the robot cycle.
MAX_SUBSTEP_S = 0.001
#: How much motion history the lookups keep (s).
HISTORY_S = 3.0


def _c2d_second_order(wn: float, zeta: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation of x' = A x + B u, A = [[0, 1], [-wn^2, -2 zeta wn]],
    B = [0, wn^2]: returns (Ad, Bd) with x_{k+1} = Ad x_k + Bd u_k."""
    from scipy.linalg import expm

    a = np.array([[0.0, 1.0, 0.0], [-wn * wn, -2 * zeta * wn, wn * wn], [0.0, 0.0, 0.0]])
    m = expm(a * h)
    return m[:2, :2].copy(), m[:2, 2].copy()


class RobotModel:
    """Three independent axes stepped on injected (simulated) time; deterministic.

    Attributes (all robot frame, m; arrays of shape (3,)):
        t_s          time the model has been advanced to (s)
        paddle_xyz   actual paddle centre (incl. the stroke's +Y move)
        lens_xyz     camera lens centre (actuator + rod deflection + lens offset)
        feedback_xyz what the robot reports: the planner's intermediate setpoint (+ stroke)
        stroke_active whether a hit stroke is in progress at t_s
    """

    def __init__(self, cfg: RigConfig, xyz0: np.ndarray | None = None,
                 t0_s: float = 0.0) -> None:
        rc = cfg.robot
        self.cfg = cfg
        #: Model time origin: cycles and sub-steps fall on t0_s + k h (all public times
        #: are absolute clock times).
        self.t0_s = float(t0_s)
        self.cycle_s = rc.cycle_s
        n_sub = max(1, math.ceil(rc.cycle_s / MAX_SUBSTEP_S - 1e-9))
        self.h_s = rc.cycle_s / n_sub
        self._n_sub = n_sub
        self.transport_delay_s = max(0.0, rc.plant_delay_s - rc.cycle_s)
        self.lens_offset = np.asarray(cfg.camera.lens_offset_m, dtype=np.float64)
        self.v_act = rc.actuator_v_max_mps
        self.a_act = rc.actuator_a_max_mps2
        wn = 2 * math.pi * rc.plant_wn_hz
        self._ad, self._bd = _c2d_second_order(wn, rc.plant_zeta, self.h_s)
        wr = 2 * math.pi * rc.rod_resonance_hz
        self._rod_ad, self._rod_bd = _c2d_second_order(wr, rc.rod_zeta, self.h_s)
        self._motor_alpha = (
            1.0 - math.exp(-self.h_s / rc.motor_lag_s) if rc.motor_lag_s > 0 else 1.0
        )
        # The unsaturated sub-step as one linear map of the stacked state
        # S = [r, v, m, c, c'] (5 x 3 axes) and input W = [u, stroke y] (2 x 3):
        # S1 = M S0 + N W  (same equations as the step-by-step path below, composed).
        al, (a00, a01), (a10, a11), (b0, b1) = (self._motor_alpha, self._ad[0], self._ad[1],
                                                 self._bd)
        (q00, q01), (q10, q11), (qb0, qb1) = self._rod_ad[0], self._rod_ad[1], self._rod_bd
        pm = np.array([0.5 * al * a00, 0.5 * al * a01, 0.5 * (2 - al), 0.0, 0.0])  # p_mid
        pm_u = 0.5 * al * b0
        self._M = np.array([
            [a00, a01, 0.0, 0.0, 0.0],
            [a10, a11, 0.0, 0.0, 0.0],
            [al * a00, al * a01, 1 - al, 0.0, 0.0],
            qb0 * pm + np.array([0, 0, 0, q00, q01]),
            qb1 * pm + np.array([0, 0, 0, q10, q11]),
        ])
        self._N = np.array([[b0, 0.0], [b1, 0.0], [al * b0, 0.0],
                            [qb0 * pm_u, qb0], [qb1 * pm_u, qb1]])
        self._W = np.zeros((2, 3))
        # Batches of up to one cycle of sub-steps with a constant input:
        # S_{k+j} = M^j S_k + (sum_{i<j} M^i) N W,  j = 1..n_sub.
        mp, gp = [self._M], [self._N]
        for _ in range(n_sub - 1):
            gp.append(gp[-1] + mp[-1] @ self._N)
            mp.append(mp[-1] @ self._M)
        self._Mp, self._Gp = np.array(mp), np.array(gp)
        self._S: np.ndarray | None = None
        self._S_r: np.ndarray | None = None
        p0 = np.asarray(
            cfg.workspace.park_xyz_m if xyz0 is None else xyz0, dtype=np.float64
        ).copy()
        # State on the sub-step grid k * h_s.
        self._k = 0
        self._r = p0.copy()          # planner position (reported)
        self._v = np.zeros(3)        # planner velocity
        self._m = p0.copy()          # actuator position (motor lag)
        self._c = p0.copy()          # camera (rod tip) position, without lens offset
        self._cv = np.zeros(3)       # camera velocity
        # Commands: pending (t_cmd, xyz) not yet latched; latched history (t_latch, xyz).
        self._pending: deque[tuple[float, np.ndarray]] = deque()
        self._latch_t: list[float] = [-math.inf]
        self._latch_u: list[np.ndarray] = [p0.copy()]
        self._stroke_t0: float | None = None
        self._stroke_starts: list[float] = []
        #: when the strokes actually began (the clock's time, newest last): the truth the
        #: hit-command timing error is scored from
        self.strokes_begun: deque[float] = deque(maxlen=64)
        # History ring (for lookups at arbitrary times).
        n_hist = round(HISTORY_S / self.h_s) + 2
        self._hist_n = n_hist
        self._hist_t = np.full(n_hist, -math.inf)
        self._hist_paddle = np.zeros((n_hist, 3))
        self._hist_lens = np.zeros((n_hist, 3))
        self._hist_lens_v = np.zeros((n_hist, 3))
        self._hist_fb = np.zeros((n_hist, 3))
        self._ys = 0.0
        self._braking = False
        self._hold_t: float | None = None
        self._hold_u = p0.copy()
        self._record()
        self._t_req = 0.0     # local time (t - t0_s) the model was advanced to

    # ------------------------------------------------------------------ inputs
    def command(self, setpoint_xyz: np.ndarray, t_s: float) -> None:
        """Receive a position setpoint at ``t_s``; it is latched at the first robot cycle
        boundary k * cycle_s >= t_s (zero-order hold) and applied after the transport
        delay. Non-finite values are refused with ValueError (the robot side's own check)."""
        sp = np.asarray(setpoint_xyz, dtype=np.float64).reshape(3)
        t_s = t_s - self.t0_s
        if not np.all(np.isfinite(sp)):
            raise ValueError(f"setpoint {sp.tolist()} is not finite (NaN/inf)")
        if self._pending and t_s < self._pending[-1][0]:
            raise ValueError(f"command time {t_s} goes backwards")
        self._pending.append((float(t_s), sp.copy()))

    def start_stroke(self, t_s: float) -> None:
        """Start the pre-programmed hit stroke at ``t_s`` (contact-ready at
        t_s + stroke_latency_s). A stroke already in progress at t_s is not restarted.

        The newest command is the host's plan: strokes scheduled after ``t_s`` and not yet
        begun are dropped (a host that re-planned the hit earlier replaces its first
        command, it does not get two strokes)."""
        t_s = float(t_s - self.t0_s)
        if not math.isfinite(t_s):
            raise ValueError(f"stroke start {t_s} is not finite")
        while self._stroke_starts and self._stroke_starts[-1] > t_s:
            self._stroke_starts.pop()
        self._stroke_starts.append(t_s)

    def stop(self, t_s: float) -> None:
        """Controlled stop at ``t_s`` (now or later): pending setpoints are dropped, the
        planner brakes every axis at the actuator's a_max to rest and then holds there
        (the point of rest becomes the latched setpoint)."""
        t_loc = max(t_s - self.t0_s, self._k * self.h_s)
        self.advance(t_loc + self.t0_s)
        self._pending.clear()
        self._braking = True

    @property
    def braking(self) -> bool:
        return self._braking

    # ------------------------------------------------------------------ stroke profile
    def stroke_offset(self, tau_s: float) -> tuple[float, float]:
        """(y offset, y velocity) of the stroke at ``tau_s`` after its start (see module)."""
        rc = self.cfg.robot
        lat, dur, depth = rc.stroke_latency_s, rc.stroke_duration_s, rc.stroke_depth_m
        half = max((dur - lat) / 2, 1e-6)
        if tau_s < 0 or tau_s >= dur:
            return 0.0, 0.0
        if tau_s < lat:  # C1 from rest to the forward phase's v_c at tau = lat
            v_c = depth * math.pi / (2 * half)
            return (v_c * tau_s * tau_s * (tau_s - lat) / (lat * lat),
                    v_c * (3 * tau_s * tau_s - 2 * lat * tau_s) / (lat * lat))
        if tau_s < lat + half:
            s = (tau_s - lat) / half
            return (depth * math.sin(math.pi / 2 * s),
                    depth * math.pi / (2 * half) * math.cos(math.pi / 2 * s))
        s = (tau_s - lat - half) / half
        return (depth * (1 + math.cos(math.pi * s)) / 2,
                -depth * math.pi / (2 * half) * math.sin(math.pi * s))

    def _stroke_at(self, t: float) -> tuple[float, float]:
        dur = self.cfg.robot.stroke_duration_s
        # Begin a new stroke only when none is running.
        while self._stroke_starts and self._stroke_starts[0] <= t + 1e-12:
            t0 = self._stroke_starts.pop(0)
            if self._stroke_t0 is None or t0 >= self._stroke_t0 + dur:
                self._stroke_t0 = t0
                self.strokes_begun.append(t0 + self.t0_s)
        if self._stroke_t0 is None:
            return 0.0, 0.0
        tau = t - self._stroke_t0
        if tau >= dur:
            self._stroke_t0 = None
            return 0.0, 0.0
        return self.stroke_offset(tau)

    # ------------------------------------------------------------------ integration
    def _latched_at(self, t: float) -> np.ndarray:
        i = bisect_right(self._latch_t, t + 1e-12) - 1
        return self._latch_u[i]

    def _latch(self, t_cycle: float) -> None:
        """At a cycle boundary: latch the newest pending command received by then."""
        newest = None
        while self._pending and self._pending[0][0] <= t_cycle + 1e-12:
            newest = self._pending.popleft()[1]
        if newest is not None:
            self._latch_t.append(t_cycle)
            self._latch_u.append(newest)
            # Keep the latch history short (only the delay window is ever looked up).
            if len(self._latch_t) > 64:
                del self._latch_t[:32]
                del self._latch_u[:32]

    def _substep(self) -> None:
        h = self.h_s
        t = self._k * h
        if self._k % self._n_sub == 0:
            self._latch(t)
        if self._hold_t is not None and t - self.transport_delay_s < self._hold_t:
            u = self._hold_u               # after a stop: the hold point, not older commands
        else:
            u = self._latched_at(t - self.transport_delay_s)
        r0, v0 = self._r, self._v
        if not self._braking and self._fast_step(u, v0):
            return
        if self._braking:
            # Controlled stop: |v| decreases at a_act; normal dynamics resume at rest.
            dv = self.a_act * h
            v1 = np.where(np.abs(v0) <= dv, 0.0, v0 - np.sign(v0) * dv)
            self._r, self._v = r0 + 0.5 * (v0 + v1) * h, v1
            if not np.any(v1):
                self._braking = False
                self._hold_t, self._hold_u = t, self._r.copy()
                self._latch_t.append(t)
                self._latch_u.append(self._r.copy())
            self._finish_substep(h)
            return
        # Planner: exact linear step, then actuator saturation.
        r1 = self._ad[0, 0] * r0 + self._ad[0, 1] * v0 + self._bd[0] * u
        v_lin = self._ad[1, 0] * r0 + self._ad[1, 1] * v0 + self._bd[1] * u
        dv_max = self.a_act * h
        v1 = np.clip(np.clip(v_lin, v0 - dv_max, v0 + dv_max), -self.v_act, self.v_act)
        if not np.array_equal(v1, v_lin):
            # Saturated axes: integrate the limited velocity instead.
            r1 = np.where(v1 != v_lin, r0 + 0.5 * (v0 + v1) * h, r1)
        self._r, self._v = r1, v1
        self._finish_substep(h)

    def _fast_step(self, u: np.ndarray, v0: np.ndarray) -> bool:
        """The linear sub-step (no saturation): S1 = M S0 + N W. False (nothing changed)
        when an actuator limit would be reached; the step-by-step path handles that."""
        t1 = (self._k + 1) * self.h_s
        ys, _ = self._stroke_at(t1)
        w = self._W
        w[0] = u
        w[1, 1] = ys
        s0 = self._S
        if s0 is None or self._S_r is not self._r:   # state changed by the slow path
            s0 = np.stack((self._r, v0, self._m, self._c, self._cv))
        s1 = self._M @ s0 + self._N @ w
        v1 = s1[1]
        if (np.abs(v1).max() >= self.v_act
                or np.abs(v1 - v0).max() >= self.a_act * self.h_s):
            return False
        self._S = s1
        self._r, self._v, self._m, self._c, self._cv = s1   # row views of s1
        self._S_r = self._r
        self._k += 1
        self._ys = ys
        self._record()
        return True

    def _finish_substep(self, h: float) -> None:
        r1 = self._r
        # Motor lag.
        m0 = self._m
        self._m = m0 + self._motor_alpha * (r1 - m0)
        self._k += 1
        t1 = self._k * h
        ys, _ = self._stroke_at(t1)
        p_mid = 0.5 * (m0 + self._m)
        p_mid = p_mid + np.array([0.0, ys, 0.0])
        # Rod: driven by the paddle/actuator position (mid-step value as ZOH input).
        c0, cv0 = self._c, self._cv
        self._c = self._rod_ad[0, 0] * c0 + self._rod_ad[0, 1] * cv0 + self._rod_bd[0] * p_mid
        self._cv = self._rod_ad[1, 0] * c0 + self._rod_ad[1, 1] * cv0 + self._rod_bd[1] * p_mid
        self._ys = ys
        self._record()

    def _record(self) -> None:
        i = self._k % self._hist_n
        ys = self._ys
        self._hist_t[i] = self._k * self.h_s
        self._hist_paddle[i] = self._m
        self._hist_paddle[i, 1] += ys
        self._hist_fb[i] = self._r
        self._hist_fb[i, 1] += ys
        np.add(self._c, self.lens_offset, out=self._hist_lens[i])
        self._hist_lens_v[i] = self._cv

    def advance(self, t_s: float) -> None:
        """Integrate up to ``t_s`` on the fixed sub-step grid (the grid point at or just
        after t_s; the state queried at t_s is interpolated). Never goes backwards."""
        t_s = t_s - self.t0_s
        if t_s < self._t_req - 1e-12:
            raise ValueError(f"RobotModel cannot go backwards ({t_s + self.t0_s} < "
                             f"{self.t_s})")
        k_target = math.ceil(t_s / self.h_s - 1e-9)
        while self._k < k_target:
            if not self._batch(k_target):
                self._substep()
        # Published only once the grid covers it: another thread (the runtime scoring a
        # crossing while the robot node advances) may read ``t_s`` at any moment.
        self._t_req = max(self._t_req, float(t_s))

    def _batch(self, k_target: int) -> bool:
        """Run the sub-steps from k up to the next event (cycle boundary, change of the
        delayed input, k_target) as one linear batch, exactly as the step-by-step path would:
        only when not braking, no stroke runs or starts in it, and no actuator limit is
        reached (else False: nothing changed)."""
        h, k, n = self.h_s, self._k, self._n_sub
        if self._braking or self._stroke_t0 is not None:
            return False
        t = k * h
        if k % n == 0:
            self._latch(t)
        k_end = min(k_target, (k // n + 1) * n)
        if self._stroke_starts and self._stroke_starts[0] <= k_end * h + 1e-12:
            return False
        d = self.transport_delay_s
        if self._hold_t is not None and t - d < self._hold_t:
            u = self._hold_u
            k_end = min(k_end, math.ceil((self._hold_t + d) / h - 1e-9))
        else:
            i = bisect_right(self._latch_t, t - d + 1e-12)
            u = self._latch_u[i - 1]
            if i < len(self._latch_t):   # a newer latch reaches the planner inside?
                k_end = min(k_end, math.ceil((self._latch_t[i] + d) / h - 1e-9))
        n_steps = k_end - k
        if n_steps < 2:
            return False
        v0 = self._v
        s0 = self._S
        if s0 is None or self._S_r is not self._r:
            s0 = np.stack((self._r, v0, self._m, self._c, self._cv))
        w = self._W
        w[0] = u
        w[1, 1] = 0.0
        seq = self._Mp[:n_steps] @ s0 + self._Gp[:n_steps] @ w          # (n, 5, 3)
        vel = seq[:, 1, :]
        if np.abs(vel).max() >= self.v_act:
            return False
        # velocity change per sub-step (np.diff with v0 prepended, element for element)
        dv = np.empty_like(vel)
        np.subtract(vel[1:], vel[:-1], out=dv[1:])
        np.subtract(vel[0], v0, out=dv[0])
        if np.abs(dv, out=dv).max() >= self.a_act * h:
            return False
        ks = np.arange(k + 1, k_end + 1)
        i0 = (k + 1) % self._hist_n
        # the ring's rows for k+1 .. k_end: one contiguous slice unless it wraps
        idx = slice(i0, i0 + n_steps) if i0 + n_steps <= self._hist_n else ks % self._hist_n
        self._hist_t[idx] = ks * h
        self._hist_fb[idx] = seq[:, 0]
        self._hist_paddle[idx] = seq[:, 2]
        self._hist_lens[idx] = seq[:, 3] + self.lens_offset
        self._hist_lens_v[idx] = seq[:, 4]
        self._S = seq[-1].copy()
        self._r, self._v, self._m, self._c, self._cv = self._S
        self._S_r = self._r
        self._k = k_end
        self._ys = 0.0
        return True

    # ------------------------------------------------------------------ outputs
    @property
    def t_s(self) -> float:
        return self._t_req + self.t0_s

    def _interp(self, arr: np.ndarray, t_s: float) -> np.ndarray:
        h = self.h_s
        t_s = t_s - self.t0_s
        k_newest = self._k
        k_oldest = max(0, self._k - self._hist_n + 1)
        kf = t_s / h
        if kf > k_newest + 1e-6:
            raise ValueError(f"t={t_s + self.t0_s:.4f} s is ahead of the model (advanced "
                             f"to {k_newest * h + self.t0_s:.4f} s)")
        if kf < k_oldest - 1e-6:
            raise ValueError(f"t={t_s + self.t0_s:.4f} s is older than the kept history "
                             f"({k_oldest * h + self.t0_s:.4f} s)")
        k0 = min(max(math.floor(kf), k_oldest), k_newest)
        k1 = min(k0 + 1, k_newest)
        a0 = arr[k0 % self._hist_n]
        if k1 == k0:
            return a0.copy()
        w = kf - k0
        return (1 - w) * a0 + w * arr[k1 % self._hist_n]

    @property
    def paddle_xyz(self) -> np.ndarray:
        return self._interp(self._hist_paddle, self.t_s)

    @property
    def lens_xyz(self) -> np.ndarray:
        return self._interp(self._hist_lens, self.t_s)

    @property
    def feedback_xyz(self) -> np.ndarray:
        return self._interp(self._hist_fb, self.t_s)

    @property
    def velocity_xyz(self) -> np.ndarray:
        """Planner velocity at the newest grid point (m/s)."""
        return self._v.copy()

    @property
    def stroke_active(self) -> bool:
        return self._stroke_t0 is not None

    @property
    def latched_setpoint(self) -> np.ndarray:
        """The setpoint latched most recently (before the transport delay)."""
        return self._latch_u[-1].copy()

    def paddle_at(self, t_s: float) -> np.ndarray:
        """Actual paddle centre at ``t_s`` (within the last ~3 s; linear interpolation)."""
        return self._interp(self._hist_paddle, t_s)

    def lens_at(self, t_s: float) -> np.ndarray:
        """Camera lens centre at ``t_s`` (within the last ~3 s)."""
        return self._interp(self._hist_lens, t_s)

    def lens_vel_at(self, t_s: float) -> np.ndarray:
        """Camera lens velocity at ``t_s`` (m/s, within the last ~3 s)."""
        return self._interp(self._hist_lens_v, t_s)

    def feedback_at(self, t_s: float) -> np.ndarray:
        """The reported position at ``t_s`` (within the last ~3 s)."""
        return self._interp(self._hist_fb, t_s)
