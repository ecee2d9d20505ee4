"""The robot position loop: the seed's PID on the robot's position feedback (appendix C.3).

Architecture (seed section 5: "the addition of the fed back robot positions serves as an
integrator"): the setpoint sent to the robot is the latest fed-back position plus the
controller output, per axis, on the error e = target - feedback (robot frame, m):

    u = r_fb + C(s) e,    C(s) = P (1 + s / wd) / (1 + s / (beta wd))  [ x (1 + wi / s) ]

with P = ``pid_p``, wd = 2 pi ``pid_d_hz`` (seed: P = 1, D = 0.75 Hz, the D action as the
corner frequency of the lead, like the tracking PD) and a derivative roll-off at beta wd
(beta = ``rolloff``, default 2.75: the lead stops at 2.75 x 0.75 = 2.1 Hz, well
below the 7.5 Hz rod resonance). The feedback addition already makes the loop type 1 (zero
steady-state error for a step): at rest u = r (the plant's DC gain is 1), so C(0) e = 0,
e = 0. The seed's explicit integral (I = 0.45 Hz, wi = 2 pi ``pid_i_hz``) is available with
``integral=True``; on top of the feedback addition it makes the loop type 2, and in this
simulator that gives ~37 % step overshoot (measured), so it is off by default.

Discretised with Tustin (s = 2/T (z - 1)/(z + 1)) at the loop period T = ``dt_s``:

    S_k = S_{k-1} + T/2 (e_k + e_{k-1})                       integral of e (integral=True)
    w_k = e_k + wi S_k                                        (w_k = e_k without integral)
    y_k = [(1 + a) w_k + (1 - a) w_{k-1} - (1 - b) y_{k-1}] / (1 + b),
          a = 2 / (T wd),  b = 2 / (T beta wd)                lead-lag
    u_k = r_fb,k + P y_k

Anti-windup by conditional integration: when the output is clamped to the workspace (if one
is given) and e pushes further out, the integral keeps its previous value on that axis.

With the seed's gains, run at the camera rate (50 Hz) on the latest 14 ms feedback of
``core.sim.robot.RobotModel`` (default plant_delay_s = 0.025, plant_zeta = 0.5), the closed
loop target -> reported position fits a second order with wn = 3.18 Hz, zeta = 0.60, 9.7 %
overshoot and a fitted delay of 31 ms (tests/core/control/test_robot_pid.py). SPEC section 1
asks 3.3 Hz, 0.6, 20 ms: wn and zeta hold within 10 %, but a 20 ms *time-domain* delay is
below the plant's own dead time (latch + transport ~ 25 ms), so it cannot be reproduced
together with SPEC's 35 ms H_robot delay; the seed's 20 ms is a low-frequency
frequency-domain approximation in which the PID's lead hides part of the dead time.
"""

from __future__ import annotations

import math

import numpy as np

from core.config import ControlConfig, WorkspaceConfig

#: Derivative roll-off: the lead's pole sits at ROLLOFF * pid_d_hz.
DEFAULT_ROLLOFF = 2.75


class RobotPID:
    """Three independent axes of the series PID above; arrays are robot-frame (3,), m."""

    def __init__(self, ctrl: ControlConfig, dt_s: float, ws: WorkspaceConfig | None = None,
                 rolloff: float = DEFAULT_ROLLOFF, integral: bool = False) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        if not rolloff > 1:
            raise ValueError(f"rolloff must exceed 1, got {rolloff}")
        self.p = ctrl.pid_p
        self.wi = 2 * math.pi * ctrl.pid_i_hz if integral else 0.0
        self.wd = 2 * math.pi * ctrl.pid_d_hz
        self.dt_s = float(dt_s)
        self.rolloff = float(rolloff)
        self._a = 2.0 / (dt_s * self.wd)
        self._b = 2.0 / (dt_s * rolloff * self.wd)
        if ws is not None:
            self._lo = np.array([ws.x_min_m, ws.y_min_m, ws.z_min_m])
            self._hi = np.array([ws.x_max_m, ws.y_max_m, ws.z_max_m])
        else:
            self._lo = self._hi = None
        self.reset()

    def reset(self, xyz: np.ndarray | None = None) -> None:
        """Bumpless start: zero error, zero controller state (u = r_fb). ``xyz`` is accepted
        for symmetry with other controllers; the output follows the feedback anyway."""
        self._e_prev = np.zeros(3)
        self._s = np.zeros(3)
        self._w_prev = np.zeros(3)
        self._y_prev = np.zeros(3)
        self.output = None if xyz is None else np.asarray(xyz, dtype=np.float64).copy()

    def _lead(self, w: np.ndarray) -> np.ndarray:
        # y_k = [(1 + a) w_k + (1 - a) w_{k-1} - (1 - b) y_{k-1}] / (1 + b)
        a, b = self._a, self._b
        return ((1 + a) * w + (1 - a) * self._w_prev - (1 - b) * self._y_prev) / (1 + b)

    def step(self, target_xyz: np.ndarray, feedback_xyz: np.ndarray) -> np.ndarray:
        """One control period: returns the position setpoint u_k (m, robot frame)."""
        target = np.asarray(target_xyz, dtype=np.float64).reshape(3)
        fb = np.asarray(feedback_xyz, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(target)) and np.all(np.isfinite(fb))):
            raise ValueError(f"RobotPID: non-finite input target={target.tolist()} "
                             f"feedback={fb.tolist()}")
        e = target - fb
        # S_k = S_{k-1} + T/2 (e_k + e_{k-1})
        s_new = self._s + 0.5 * self.dt_s * (e + self._e_prev)
        # w_k = e_k + wi S_k
        w = e + self.wi * s_new
        y = self._lead(w)
        # u_k = r_fb,k + P y_k
        u = fb + self.p * y
        if self._lo is not None:
            over = (u > self._hi) & (e > 0)
            under = (u < self._lo) & (e < 0)
            freeze = over | under
            if self.wi > 0 and np.any(freeze):
                s_new = np.where(freeze, self._s, s_new)
                w = e + self.wi * s_new
                y = self._lead(w)
                u = fb + self.p * y
            u = np.clip(u, self._lo, self._hi)
        self._s, self._e_prev, self._w_prev, self._y_prev = s_new, e, w, y
        self.output = u
        return u.copy()
