"""Reachability ceiling: could the robot be on the true impact at t*, knowing it from t0?

The evaluation's oracle (``core.eval.oracle_track``). The physical robot
(``core.sim.robot.RobotModel``: latch, transport delay, second-order planner, motor lag) is
linear per axis while no actuator limit is reached, so the paddle position at the crossing
time t* is affine in the setpoints u_k sent at the camera frames t_k in [t0, t*):

    p(t*) = p_park(t*) + sum_k g_k (u_k - park),   g_k = dp(t*) / du_k

g_k is measured: one simulation per frame with that frame's setpoint moved by ``DELTA_M``
(x and z at once: the axes are independent). A setpoint sequence the robot link's limiter
lets through unchanged satisfies, per axis,

    lo <= u_k <= hi,   |u_k - u_{k-1}| <= v_max dt,   |u_k - 2 u_{k-1} + u_{k-2}| <= a_max dt^2

with u_{-1} = u_{-2} = park (the robot waits there at rest). The plan is, per axis, the
linear program

    minimise  e + EPS sum_k |u_k - u_{k-1}|   subject to those bounds and |p(t*) - x*| <= e

(scipy's HiGHS; the small second term picks the plan with the least motion among those
that arrive). It is then *executed*: sent through the limiter (whose stopping margin, left
out of the program, may still trim it near the workspace edge) to the simulated robot
(whose actuator limits act there). ``reached`` is that run's paddle within the paddle
square about the true crossing at t* -- an achieved run, not only the program's claim. Per
axis no setpoint sequence the limiter passes ends nearer the crossing at t* (only one leaning
on the actuator's saturation, which the linear model leaves out, could).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.config import RigConfig
from core.control.limits import SetpointLimiter

#: Probe size for the responses g_k (m); the model is linear, any small value gives the same.
DELTA_M = 0.01
#: Weight of the plan's total motion against its miss distance (m per m).
EPS = 1e-4
#: Axes planned (x, z: the impact plane); y stays at park.
AXES = (0, 2)


@dataclass(frozen=True)
class Plan:
    """A setpoint plan and its execution on the simulated robot."""

    t_frames_s: np.ndarray      # (K,) frame times the setpoints are sent at
    setpoints_xyz: np.ndarray   # (K, 3) the planned setpoints (before the limiter)
    paddle_xyz: np.ndarray      # (3,) paddle centre at t* in the executed run
    predicted_xyz: np.ndarray   # (3,) what the linear model promised at t*


def frame_times(cfg: RigConfig, t0_s: float, t_star_s: float) -> np.ndarray:
    """The loop's chances to send a setpoint in [t0, t*): t0 (the delivery of the first
    focused image) and every camera period after it."""
    period = cfg.camera.frame_period_s
    n = max(0, math.ceil((t_star_s - t0_s) / period - 1e-9))
    return t0_s + np.arange(n) * period


def run_setpoints(cfg: RigConfig, t_frames_s: np.ndarray, setpoints_xyz: np.ndarray,
                  t_star_s: float, limiter: SetpointLimiter | None = None) -> np.ndarray:
    """Paddle centre at t* when ``setpoints_xyz[k]`` is sent at ``t_frames_s[k]`` (through
    ``limiter`` when given, which starts at park at rest one frame before the first), the
    robot starting at park at rest."""
    from core.sim.robot import RobotModel

    model = RobotModel(cfg)
    park = np.asarray(cfg.workspace.park_xyz_m, dtype=np.float64)
    if limiter is not None and len(t_frames_s):
        limiter.reset(park, float(t_frames_s[0]) - cfg.camera.frame_period_s)
    for t, u in zip(t_frames_s, setpoints_xyz, strict=True):
        model.advance(float(t))
        sp = limiter.apply(u, float(t)) if limiter is not None else u
        model.command(sp, float(t))
    model.advance(t_star_s)
    return model.paddle_at(t_star_s)


def responses(cfg: RigConfig, t_frames_s: np.ndarray, t_star_s: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """(p_park(t*) (3,), g (K, 3)): the paddle at t* with park sent on every frame, and its
    change per metre of setpoint moved on frame k alone (x and z; y left at 0).

    The three axes have the same dynamics (one planner, motor and delay per robot) and do
    not interact, so one simulation probes three frames at once: frame k on x, k + 1 on y,
    k + 2 on z, each axis's response standing for all."""
    park = np.asarray(cfg.workspace.park_xyz_m, dtype=np.float64)
    n = len(t_frames_s)
    base_plan = np.tile(park, (n, 1))
    p0 = run_setpoints(cfg, t_frames_s, base_plan, t_star_s)
    g = np.zeros((n, 3))
    for k0 in range(0, n, 3):
        plan = base_plan.copy()
        probed = [(k0 + ax, ax) for ax in range(3) if k0 + ax < n]
        for k, ax in probed:
            plan[k, ax] += DELTA_M
        dp = (run_setpoints(cfg, t_frames_s, plan, t_star_s) - p0) / DELTA_M
        for k, ax in probed:
            g[k, list(AXES)] = dp[ax]
    return p0, g


def plan_axis(g: np.ndarray, p0: float, target: float, park: float, lo: float, hi: float,
              v_step: float, a_step: float) -> np.ndarray | None:
    """The linear program of the module docstring on one axis: setpoints u (K,) or None
    when it has no solution (it always has one unless the solver fails). ``v_step`` =
    v_max dt, ``a_step`` = a_max dt^2."""
    from scipy.optimize import linprog

    n = len(g)
    if n == 0:
        return None
    # variables: u_0..u_{n-1}, e, s_0..s_{n-1}   (s_k >= |u_k - u_{k-1}|)
    nv = 2 * n + 1
    c = np.zeros(nv)
    c[n] = 1.0
    c[n + 1:] = EPS
    rows, rhs = [], []

    def row() -> np.ndarray:
        return np.zeros(nv)

    # |p0 + g.(u - park) - target| <= e
    off = p0 - target - float(g.sum()) * park
    r = row()
    r[:n], r[n] = g, -1.0
    rows.append(r)
    rhs.append(-off)
    r = row()
    r[:n], r[n] = -g, -1.0
    rows.append(r)
    rhs.append(off)
    for k in range(n):
        # d1 = u_k - u_{k-1}: |d1| <= v_step and |d1| <= s_k
        for sign in (1.0, -1.0):
            r = row()
            r[k] = sign
            known = park if k == 0 else 0.0
            if k > 0:
                r[k - 1] = -sign
            rows.append(r.copy())
            rhs.append(v_step + sign * known)
            r[n + 1 + k] = -1.0
            rows.append(r)
            rhs.append(sign * known)
        # d2 = u_k - 2 u_{k-1} + u_{k-2}: |d2| <= a_step (u_{-1} = u_{-2} = park)
        for sign in (1.0, -1.0):
            r = row()
            r[k] = sign
            known = 0.0
            for j, w in ((k - 1, -2.0), (k - 2, 1.0)):
                if j >= 0:
                    r[j] = sign * w
                else:
                    known -= w * park
            rows.append(r)
            rhs.append(a_step + sign * known)
    bounds = [(lo, hi)] * n + [(0, None)] + [(0, None)] * n
    res = linprog(c, A_ub=np.array(rows), b_ub=np.array(rhs), bounds=bounds, method="highs")
    if res.status != 0:
        return None
    return np.asarray(res.x[:n])


def best_plan(cfg: RigConfig, x_m: float, z_m: float, t_star_s: float, t0_s: float
              ) -> Plan | None:
    """The planned setpoints from t0 for a crossing at (x, z) at t*, executed (module
    docstring); None when no frame is left before t*."""
    t_frames = frame_times(cfg, t0_s, t_star_s)
    if len(t_frames) == 0:
        return None
    ws = cfg.workspace
    lim = SetpointLimiter(ws)
    dt = cfg.camera.frame_period_s
    park = np.asarray(ws.park_xyz_m, dtype=np.float64)
    p0, g = responses(cfg, t_frames, t_star_s)
    plan = np.tile(park, (len(t_frames), 1))
    predicted = p0.copy()
    for ax, target in ((0, x_m), (2, z_m)):
        u = plan_axis(g[:, ax], float(p0[ax]), float(target), float(park[ax]),
                      float(lim.lo[ax]), float(lim.hi[ax]), ws.v_max_mps * dt,
                      ws.a_max_mps2 * dt * dt)
        if u is not None:
            plan[:, ax] = u
            predicted[ax] = p0[ax] + float(g[:, ax] @ (u - park[ax]))
    paddle = run_setpoints(cfg, t_frames, plan, t_star_s, limiter=lim)
    return Plan(t_frames_s=t_frames, setpoints_xyz=plan, paddle_xyz=paddle,
                predicted_xyz=predicted)
