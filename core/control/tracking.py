"""Tracking mode: a PD controller on the camera error, one setpoint per camera frame
(SPEC sections 1 and 5; seed section 5.2).

The camera error is the ball's position relative to the paddle centre in the robot's X and
Z directions, measured by the camera (pose estimate relative to the lens plus the known
lens offset), so that a zero error means the paddle centre lines up with the ball. Like the
seed, the controller output is added to the *fed-back robot position*, which makes the open
loop an integrator (the -1 slope of the seed's H_tot) and removes the steady-state error:

    e_k   = (X_ball - X_paddle, Z_ball - Z_paddle)           camera error, m
    T_d   = 1 / (2 pi f_D)                                    D corner f_D (Hz) -> time constant
    u_k   = r_k + s P (e_k + T_d (e_k - e_{k-1}) / (t_k - t_{k-1}))

Seed gains (configs/rig.toml ``[control]``): X P = 0.57, f_D = 0.50 Hz; Z P = 0.43,
f_D = 0.45 Hz. The seed's P acts in its own (pixel-derived) units; ``tracking_scale`` s maps
it onto our metre-per-metre increment per frame. Y is not controlled by tracking: the
paddle stays at the park depth.

**The seed's tracking loop is not reproduced.** SPEC 1 gives X: crossover 0.72 Hz, PM 59.2
deg, GM 6.4 dB, 90 % step in 405 ms. On this rig's plant (H_robot 1.5 Hz / zeta 0.5 / 35 ms,
the rod, the 170 ms camera path; ``core.ident.report.model_numbers``) no scale gives those
together: s = 0.28 (the default) has X crossover 0.19 Hz, PM 93 deg, GM 10.2 dB (Z 0.14 Hz,
95 deg, 11.9 dB) and reaches 90 % of a step in ~2.2 s (X) / ~3.0 s (Z) without overshoot
on ``core.sim.robot.RobotModel``; s = 0.5 has crossover 0.42 Hz and GM 5.2 dB (below the
seed's); s = 0.7 crossover 0.86 Hz, GM 2.3 dB, zeta 0.16; s = 1 is unstable. The phase
crossover sits at 1.84 Hz here, so the seed's margins at its crossover need a plant with
less high-frequency lag than the one SPEC's identified numbers give. s = 0.28 was set
against a 3.3 Hz robot loop (``tests/core/control/test_tracking.py``: ~0.3 s, ~7 %), which
is not the plant tracking drives (the setpoints go to the robot's own position loop,
H_robot). Tracking mode's hit figures therefore come from a loop slower than the seed's;
a faster one (s = 0.44, the seed's 6.4 dB gain margin here) hits the same 7 of 45 reachable
balls on the first 60 ``sim-tracks --seed 1`` shots (median |dx| 0.25 m against 0.29 m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.config import ControlConfig


@dataclass(frozen=True, slots=True)
class PDGains:
    """Proportional gain and derivative corner frequency (Hz) of one axis."""

    p: float
    d_hz: float

    @property
    def td_s(self) -> float:
        """Derivative time constant T_d = 1 / (2 pi f_D)."""
        return 1.0 / (2.0 * math.pi * self.d_hz)


class TrackingPD:
    """PD on the camera error in X and Z, added to the fed-back robot position."""

    def __init__(self, ctrl: ControlConfig, y_hold_m: float = 0.0) -> None:
        self.gx = PDGains(ctrl.tracking_p_x, ctrl.tracking_d_hz_x)
        self.gz = PDGains(ctrl.tracking_p_z, ctrl.tracking_d_hz_z)
        self.scale = float(ctrl.tracking_scale)
        self.y_hold_m = float(y_hold_m)
        self._prev_err: np.ndarray | None = None
        self._prev_t: float | None = None

    def reset(self) -> None:
        """Forget the previous error (new ball, or focus lost): no derivative kick."""
        self._prev_err = None
        self._prev_t = None

    def step(self, err_xz_m: np.ndarray, robot_xyz: np.ndarray, t_s: float) -> np.ndarray:
        """Setpoint (x, y, z) for a camera error ``err_xz_m`` measured at ``t_s``."""
        e = np.asarray(err_xz_m, dtype=np.float64)
        de = np.zeros(2)
        if self._prev_err is not None and self._prev_t is not None and t_s > self._prev_t:
            # de/dt by a backward difference over the true interval between images
            de = (e - self._prev_err) / (t_s - self._prev_t)
        self._prev_err, self._prev_t = e, t_s
        # u = r + s P (e + T_d de/dt), per axis
        ux = robot_xyz[0] + self.scale * self.gx.p * (e[0] + self.gx.td_s * de[0])
        uz = robot_xyz[2] + self.scale * self.gz.p * (e[1] + self.gz.td_s * de[1])
        return np.array([ux, self.y_hold_m, uz], dtype=np.float64)
