"""Keep the robot's *response* inside the workspace, not only its setpoints (a reference
governor on the lateral axes x and z).

The setpoint limiter (``core.control.limits``) keeps every setpoint inside the workspace,
but the robot's planner is an under-damped second order (``robot_model``: SPEC's H_robot,
zeta ~ 0.5, ~16 % step overshoot): a setpoint on the edge of the box, reached at speed,
puts the paddle up to ~0.1 m beyond it (a move across the workspace to x = 0.75 peaked at
x = 0.85; one down to z = -0.10 at z = -0.145). The box is the robot's safe envelope, so this
module holds the setpoint back where that would happen.

Per axis, with u the setpoint the mode asks for and the planner's state estimate s1 at
now + d (``ArrivalPlanner.state_ahead``), ``ArrivalPlanner.held_extremes`` predicts the range
[r_min(u), r_max(u)] the robot's position sweeps when u is held from now on (stepped through
the same limiter arithmetic as the link's). r_max is non-decreasing in u (a linear plant
behind a limiter that is monotone in its target), so when r_max(u) > hi + tol the governor
sends the largest u' in [lo, u] with r_max(u') <= hi + tol, found by regula falsi
(Illinois), mirrored for lo: a brake, as hard as it must be and no harder. When not even
u' = lo keeps it inside (its momentum alone carries it out: a state the governor does not
lead into while the model holds), it holds where the robot is, u' = min(u, r1).
Elsewhere, in the middle of the box, it leaves the setpoint alone. Re-run every frame
(receding horizon), so a setpoint held back is let go as the robot comes to rest. The y axis
(the stroke's, held at the impact plane) is left as it is. The controller applies it to
every mode's setpoint, and the runtime to those a live experiment sends itself (a pose
survey's poses; an identification's excitation, mid-box, is left alone by it).
"""

from __future__ import annotations

import numpy as np

from core.config import WorkspaceConfig
from core.control.arrival import ArrivalPlanner
from core.control.limits import workspace_bounds

#: How far the predicted response may leave the box (m): the prediction's frame grid and
#: the model's mismatch with the robot are of this order.
ENVELOPE_TOL_M = 0.002
#: Regula falsi steps per held-back axis, and the setpoint resolution it stops at (m).
SEARCH_STEPS = 8
SEARCH_TOL_M = 0.001

LATERAL_AXES = (0, 2)


class ResponseGovernor:
    """``apply(setpoint, now_s)``: the setpoint with x and z held back where the robot's
    predicted response to it would leave the workspace (module docstring)."""

    def __init__(self, planner: ArrivalPlanner, ws: WorkspaceConfig,
                 tol_m: float = ENVELOPE_TOL_M) -> None:
        self.planner = planner
        lo, hi = workspace_bounds(ws)
        self.lo = (lo - tol_m).tolist()
        self.hi = (hi + tol_m).tolist()
        self.held_back = 0  # frames on which an axis was held back (telemetry, tests)

    def apply(self, setpoint_xyz: np.ndarray, now_s: float) -> np.ndarray:
        s1 = self.planner.state_ahead(now_s)
        out = np.asarray(setpoint_xyz, dtype=np.float64).copy()
        if s1 is None:
            return out
        changed = False
        for ax in LATERAL_AXES:
            u = float(out[ax])
            u_new = self._axis(ax, u, s1[:, ax])
            if u_new != u:
                out[ax], changed = u_new, True
        self.held_back += changed
        return out

    def _axis(self, ax: int, u: float, s1: np.ndarray) -> float:
        lo, hi = self.lo[ax], self.hi[ax]
        if self.planner.held_stays_inside(ax, u, s1, lo, hi):  # most frames: mid-box
            return u
        r_min, r_max = self.planner.held_extremes(ax, u, s1, lo, hi)
        if r_max > hi:
            return self._search(ax, s1, u, r_max - hi, lo, min(u, float(s1[0])), +1)
        if r_min < lo:
            return self._search(ax, s1, u, lo - r_min, hi, max(u, float(s1[0])), -1)
        return u

    def _excess(self, ax: int, u: float, s1: np.ndarray, side: int) -> float:
        """How far the response to u held leaves the box on ``side`` (> 0: it does)."""
        lo, hi = self.lo[ax], self.hi[ax]
        r_min, r_max = self.planner.held_extremes(ax, u, s1, lo, hi)
        return r_max - hi if side > 0 else lo - r_min

    def _search(self, ax: int, s1: np.ndarray, u_bad: float, f_bad: float, u_good: float,
                u_hold: float, side: int) -> float:
        """The u between u_good (the far edge: the hardest brake) and u_bad (the asked one,
        whose response leaves the box by f_bad > 0) nearest u_bad that keeps it inside;
        u_hold (where the robot is) when not even the hardest brake does."""
        f_good = self._excess(ax, u_good, s1, side)
        if f_good > 0:
            return u_hold
        last = 0
        for _ in range(SEARCH_STEPS):
            if abs(u_bad - u_good) < SEARCH_TOL_M:
                break
            u = u_bad - f_bad * (u_bad - u_good) / (f_bad - f_good)
            f = self._excess(ax, u, s1, side)
            if f > 0:
                u_bad, f_bad = u, f
                if last > 0:
                    f_good /= 2  # Illinois: the kept end's value halved
                last = 1
            else:
                u_good, f_good = u, f
                if last < 0:
                    f_bad /= 2
                last = -1
                if -f < SEARCH_TOL_M:
                    break
        return u_good
