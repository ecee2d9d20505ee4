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


def workspace_bounds(ws: WorkspaceConfig) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) corners of the workspace box (robot frame, m)."""
    return (np.array([ws.x_min_m, ws.y_min_m, ws.z_min_m], dtype=np.float64),
            np.array([ws.x_max_m, ws.y_max_m, ws.z_max_m], dtype=np.float64))


def clamp_to_workspace(xyz: np.ndarray, ws: WorkspaceConfig) -> np.ndarray:
    """The nearest point of the workspace box; a NaN or infinite component is refused
    (ValueError naming the axis)."""
    lo, hi = workspace_bounds(ws)
    return np.clip(SetpointLimiter.validate(xyz), lo, hi)


class SetpointLimiter:
    """Workspace, rate and acceleration limits for position setpoints (robot frame, m).

    Stateless use: ``limit(prev_xyz, prev_vel, target_xyz, dt_s)``. Stateful use:
    ``reset(xyz)`` then ``apply(target_xyz, t_s)`` (keeps the previous position, velocity
    and time).
    """

    def __init__(self, ws: WorkspaceConfig) -> None:
        self.ws = ws
        self.lo, self.hi = workspace_bounds(ws)
        self._lo_l, self._hi_l = self.lo.tolist(), self.hi.tolist()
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
        for i, v in enumerate(a.tolist()):
            if v != v:
                raise ValueError(f"setpoint {AXES[i]} is NaN")
            if v in (math.inf, -math.inf):
                raise ValueError(f"setpoint {AXES[i]} is infinite ({v})")
        return a

    def clamp_position(self, xyz: np.ndarray) -> np.ndarray:
        """Clip to the workspace box."""
        return np.clip(self.validate(xyz), self.lo, self.hi)

    def inside(self, xyz: np.ndarray, tol_m: float = 1e-9) -> bool:
        return all(lo - tol_m <= v <= hi + tol_m
                   for v, lo, hi in zip(np.asarray(xyz, dtype=np.float64).tolist(),
                                        self._lo_l, self._hi_l, strict=True))

    # ------------------------------------------------------------------ limiting
    def step_axis(self, x0: float, v0: float, target: float, lo: float, hi: float,
              dt: float) -> float:
        """One axis of the limited step (module docstring); returns x1. Plain floats: this
        runs for every setpoint sent and numpy's per-call overhead dominates 3-vectors."""
        a = self.a_max
        x0 = min(max(x0, lo), hi)
        target = min(max(target, lo), hi)
        v1 = (target - x0) / dt                                   # v_des
        v1 = min(max(v1, v0 - a * dt), v0 + a * dt)               # acceleration
        v1 = min(max(v1, -self.v_max), self.v_max)                # velocity
        # stopping margin: v1 <= a (-dt + sqrt(dt^2 + 2 (hi - x0) / a)), mirrored for lo
        v_hi = a * (-dt + math.sqrt(dt * dt + 2 * max(hi - x0, 0.0) / a))
        v_lo = -a * (-dt + math.sqrt(dt * dt + 2 * max(x0 - lo, 0.0) / a))
        v1 = min(max(v1, v_lo), v_hi)
        return min(max(x0 + v1 * dt, lo), hi)

    def limit_with_velocity(self, prev_xyz: np.ndarray, prev_vel: np.ndarray,
                            target_xyz: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """One limited step; returns (x1, v1). See the module docstring for the equations."""
        target = self.validate(target_xyz).tolist()
        x0 = np.clip(self.validate(prev_xyz), self.lo, self.hi)
        v0 = self.validate(prev_vel)
        if not dt_s > 0 or not math.isfinite(dt_s):
            return x0.copy(), v0.copy()       # no time elapsed: no movement
        x1l, v1l = self._step(x0.tolist(), v0.tolist(), target, float(dt_s))
        return np.array(x1l), np.array(v1l)

    def _step(self, x0: list[float], v0: list[float], target: list[float],
              dt: float) -> tuple[list[float], list[float]]:
        x1 = [self.step_axis(x0[i], v0[i], target[i], self._lo_l[i], self._hi_l[i], dt)
              for i in range(3)]
        return x1, [(x1[i] - x0[i]) / dt for i in range(3)]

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
        x1, v1 = self._step(self._x.tolist(), self._v.tolist(), target.tolist(), dt)
        self._x, self._v = np.array(x1), np.array(v1)
        self._t = t_s
        return self._x.copy()
