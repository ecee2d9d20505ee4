"""Setpoint safety — the one place it lives: NaN/inf refusal, workspace clamp, velocity and
acceleration limits with a stopping margin (used by ``RobotLink.send_setpoint`` and by the
controllers).

Per axis (the Cartesian axes are driven independently), with workspace [lo, hi], limits
v_max, a_max and the previous sent position x0 and velocity v0, one step of length dt:

    v_des = (clamp(target) - x0) / dt
    v1    = clip(v_des, v0 - a_max dt, v0 + a_max dt)          acceleration
    v1    = clip(v1, -v_max, v_max)                             velocity
    v1   <= a_max (-dt + sqrt(dt^2 + 2 (hi - x0) / a_max))      stopping margin (+ side)
    v1   >= -a_max (-dt + sqrt(dt^2 + 2 (x0 - lo) / a_max))     stopping margin (- side)
    x1    = x0 + v1 dt

The margin bound is x1 + v1^2 / (2 a_max) <= hi solved for v1: after every step the axis can
still brake to rest inside the workspace at a_max. It is an invariant: if it holds before a
step, braking at a_max (v1 = v0 - a_max dt) satisfies it again for any dt, because
x0 + (v0 - a dt) dt + (v0 - a dt)^2 / (2a) = x0 + v0^2 / (2a) - a dt^2 / 2. So the margin
never has to break the acceleration limit; where the two would conflict (only from a state
that did not satisfy the invariant, e.g. a reset at speed) the position limit wins.
"""

from __future__ import annotations

import math

import numpy as np

from core.config import WorkspaceConfig

AXES = "xyz"


class SetpointLimiter:
    """Workspace, rate and acceleration limits for position setpoints (robot frame, m).

    Stateless use: ``limit(prev_xyz, prev_vel, target_xyz, dt_s)``. Stateful use:
    ``reset(xyz)`` then ``apply(target_xyz, t_s)`` (keeps the previous position, velocity
    and time).
    """

    def __init__(self, ws: WorkspaceConfig) -> None:
        self.ws = ws
        self.lo = np.array([ws.x_min_m, ws.y_min_m, ws.z_min_m], dtype=np.float64)
        self.hi = np.array([ws.x_max_m, ws.y_max_m, ws.z_max_m], dtype=np.float64)
        self.v_max = float(ws.v_max_mps)
        self.a_max = float(ws.a_max_mps2)
        self._x: np.ndarray | None = None
        self._v = np.zeros(3)
        self._t: float | None = None

    # ------------------------------------------------------------------ checks
    @staticmethod
    def validate(xyz: np.ndarray) -> np.ndarray:
        """Return ``xyz`` as a float (3,) array; ValueError naming the axis if not finite."""
        a = np.asarray(xyz, dtype=np.float64)
        if a.shape != (3,):
            raise ValueError(f"setpoint must have 3 components (x, y, z), got shape {a.shape}")
        for i, v in enumerate(a):
            if math.isnan(v):
                raise ValueError(f"setpoint {AXES[i]} is NaN")
            if math.isinf(v):
                raise ValueError(f"setpoint {AXES[i]} is infinite ({v})")
        return a

    def clamp_position(self, xyz: np.ndarray) -> np.ndarray:
        """Clip to the workspace box."""
        return np.clip(self.validate(xyz), self.lo, self.hi)

    def inside(self, xyz: np.ndarray, tol_m: float = 1e-9) -> bool:
        a = np.asarray(xyz, dtype=np.float64)
        return bool(np.all(a >= self.lo - tol_m) and np.all(a <= self.hi + tol_m))

    # ------------------------------------------------------------------ limiting
    def _margin_bounds(self, x0: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        a = self.a_max
        room_hi = np.maximum(self.hi - x0, 0.0)
        room_lo = np.maximum(x0 - self.lo, 0.0)
        # v1 <= a (-dt + sqrt(dt^2 + 2 room / a))
        v_hi = a * (-dt + np.sqrt(dt * dt + 2 * room_hi / a))
        v_lo = -a * (-dt + np.sqrt(dt * dt + 2 * room_lo / a))
        return v_lo, v_hi

    def limit_with_velocity(self, prev_xyz: np.ndarray, prev_vel: np.ndarray,
                            target_xyz: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """One limited step; returns (x1, v1). See the module docstring for the equations."""
        target = self.clamp_position(target_xyz)
        x0 = np.clip(self.validate(prev_xyz), self.lo, self.hi)
        v0 = self.validate(prev_vel)
        if not dt_s > 0 or not math.isfinite(dt_s):
            return x0.copy(), v0.copy()       # no time elapsed: no movement
        dt = float(dt_s)
        v_des = (target - x0) / dt
        dv = self.a_max * dt
        v1 = np.clip(v_des, v0 - dv, v0 + dv)
        v1 = np.clip(v1, -self.v_max, self.v_max)
        v_lo, v_hi = self._margin_bounds(x0, dt)
        v1 = np.clip(v1, v_lo, v_hi)
        x1 = np.clip(x0 + v1 * dt, self.lo, self.hi)
        return x1, (x1 - x0) / dt

    def limit(self, prev_xyz: np.ndarray, prev_vel: np.ndarray, target_xyz: np.ndarray,
              dt_s: float) -> np.ndarray:
        """The next position to send: never outside the workspace, |v| <= v_max,
        |a| <= a_max per axis, and always able to stop inside the workspace."""
        return self.limit_with_velocity(prev_xyz, prev_vel, target_xyz, dt_s)[0]

    # ------------------------------------------------------------------ stateful
    def reset(self, xyz: np.ndarray, t_s: float | None = None,
              vel: np.ndarray | None = None) -> None:
        """Start from ``xyz`` (clamped) at rest (or ``vel``) at time ``t_s``."""
        self._x = self.clamp_position(xyz)
        self._v = np.zeros(3) if vel is None else self.validate(vel).copy()
        self._t = t_s

    @property
    def position(self) -> np.ndarray | None:
        return None if self._x is None else self._x.copy()

    @property
    def velocity(self) -> np.ndarray:
        return self._v.copy()

    def apply(self, target_xyz: np.ndarray, t_s: float) -> np.ndarray:
        """Limit ``target_xyz`` requested at ``t_s`` against the previous one; the first call
        after construction starts at the clamped target (call ``reset`` with the robot's
        position first when it is known)."""
        target = self.validate(target_xyz)
        if self._x is None:
            self.reset(target, t_s)
            return self._x.copy()
        dt = 0.0 if self._t is None else t_s - self._t
        if dt <= 0:
            return self._x.copy()            # same instant: no movement allowed
        self._x, self._v = self.limit_with_velocity(self._x, self._v, target, dt)
        self._t = t_s
        return self._x.copy()
