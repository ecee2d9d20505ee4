"""Ball flight physics: gravity, quadratic drag, Magnus lift, the table bounce and the net.

The simulator's ground truth (never read by the predictors). Robot frame (SPEC section 2):
X right, Y toward the opponent, Z up; SI units; spin ``omega`` is the angular-velocity vector
in rad/s.

Flight (``accel``), with k_d = rho C_d A / (2 m), k_m = rho C_l A r / (2 m), A = pi r^2:

    a = g - k_d |v| v + k_m (omega x v),        g = (0, 0, -9.81)

C_l (``lift_coefficient``) is the slope of the lift coefficient in the spin parameter
S = r |omega| / |v|, i.e. |F_m| = 1/2 rho A (C_l S) |v|^2 for omega perpendicular to v.
Sign convention: for a ball travelling toward -Y, **topspin is omega along +X** (the top of
the ball moves forward, toward -Y): omega x v = w_x v_y Z-hat with v_y < 0 points down, so
topspin dips and backspin (omega along -X) floats. Sidespin omega along +Z curves a -Y ball
toward +X. Spin is constant in flight (its decay over a 1-2 s flight is a few percent).

Integration: classical RK4 on (position, velocity) with a fixed step <= ``sim.ball.dt_s``
(at most 1 ms). Events are found and resolved *inside* the step:

- table bounce: the ball centre reaches Z = z_surface + r moving down while the contact
  point lies inside the table rectangle (Y in [near edge, far edge], |X| <= width / 2). The
  contact time tau inside the step solves z0 + v_z tau + a_z tau^2 / 2 = z_contact; the ball
  is integrated to tau, bounced, and integrated for the rest of the step. A ball outside the
  rectangle falls past the table.
- the net: a vertical plane at the table's mid-length from the surface up to
  net_height_m, extending 15.25 cm beyond each side line. The ball centre crossing that plane
  with its bottom below the net top (and its top above the surface) hits the net;
  ``simulate`` ends the trajectory there with ``hit_net = True``; ``step`` lets the ball
  drop (the net absorbs the Y velocity: v_y -> -0.05 v_y).

Bounce (impulses per unit mass, table normal n = +Z, ball inertia I = k m r^2 with
k = 2/3 for the hollow ball):

    v_z' = -e v_z                                 (e: ``restitution``)
    u    = v_t + omega x (-r n) = (v_x - r w_y, v_y + r w_x)   contact-point slip velocity
    J_n  = (1 + e) |v_z|                          normal impulse / m
    J_t  = -k / (1 + k) u                if k / (1 + k) |u| <= mu J_n   (ends rolling)
         = -mu J_n u / |u|               otherwise                      (slips throughout)
    v_t' = v_t + J_t
    omega' = omega + (-r n) x J_t / (k r^2) = omega + (J_ty, -J_tx, 0) / (k r)

This is the slip-then-roll (Garwin with zero tangential restitution) model: friction
opposes the contact point's slip until it stops slipping, so a backspin ball loses speed and
backspin, a topspin ball gains speed, and spin about Z is unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from core.config import BallConfig, BallPhysicsConfig, TableConfig
from core.frames import GRAVITY_MPS2

#: Inertia factor k in I = k m r^2 (thin hollow sphere).
INERTIA_FACTOR = 2.0 / 3.0
#: The net extends this far beyond each side line (ITTF: 15.25 cm).
NET_OVERHANG_M = 0.1525
#: The floor lies this far below the table surface (ITTF table height 76 cm).
FLOOR_BELOW_TABLE_M = 0.76
#: simulate_many integrates batches larger than this as arrays (a numpy step costs about as
#: much as 30-50 single-ball float steps).
VECTORISE_MIN = 40
#: Fraction of the Y velocity the net gives back when it stops the ball (``step`` only).
NET_REBOUND = 0.05


@dataclass
class BallState:
    """Ball state at time ``t_s``: centre position (m), velocity (m/s), spin (rad/s), robot
    frame. Each vector has shape (3,)."""

    t_s: float
    pos_m: np.ndarray
    vel_mps: np.ndarray
    spin_radps: np.ndarray

    def __post_init__(self) -> None:
        self.t_s = float(self.t_s)
        self.pos_m = np.asarray(self.pos_m, dtype=np.float64).reshape(3)
        self.vel_mps = np.asarray(self.vel_mps, dtype=np.float64).reshape(3)
        self.spin_radps = np.asarray(self.spin_radps, dtype=np.float64).reshape(3)


@dataclass
class StepResult:
    """What ``BallPhysics.advance`` returns: the state after the step and the events in it.
    bounces: post-bounce states of table bounces inside the step."""

    state: BallState
    bounces: list[BallState] = field(default_factory=list)
    hit_net: bool = False


@dataclass
class Trajectory:
    """A simulated flight sampled at fixed times (the last sample may be off the grid when
    the ball hits the net).

    t_s (N,), pos_m (N, 3), vel_mps (N, 3), spin_radps (N, 3). bounces: post-bounce states
    of each table bounce, in time order; bounce_vel_in_mps (M, 3): the velocity just before
    each bounce. hit_net: the flight ended in the net.
    """

    t_s: np.ndarray
    pos_m: np.ndarray
    vel_mps: np.ndarray
    spin_radps: np.ndarray
    bounces: list[BallState] = field(default_factory=list)
    hit_net: bool = False
    bounce_vel_in_mps: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    def state_at(self, t_s: float) -> BallState:
        """State at ``t_s`` by cubic Hermite interpolation of position (with the sampled
        velocities as end slopes), linear in velocity's derivative and in spin; an interval
        that contains a bounce is split at the bounce. Raises ValueError outside the span."""
        t = float(t_s)
        t0, t1 = float(self.t_s[0]), float(self.t_s[-1])
        if not (t0 - 1e-12 <= t <= t1 + 1e-12):
            raise ValueError(f"t={t:.6f} s outside the trajectory [{t0:.6f}, {t1:.6f}] s")
        n = len(self.t_s)
        if n == 1:
            return BallState(t0, self.pos_m[0], self.vel_mps[0], self.spin_radps[0])
        i = int(np.clip(np.searchsorted(self.t_s, t, side="right") - 1, 0, n - 2))
        ta, tb = float(self.t_s[i]), float(self.t_s[i + 1])
        a = (ta, self.pos_m[i], self.vel_mps[i], self.spin_radps[i])
        b = (tb, self.pos_m[i + 1], self.vel_mps[i + 1], self.spin_radps[i + 1])
        for k, bs in enumerate(self.bounces):
            if ta < bs.t_s <= tb:
                if t < bs.t_s:
                    b = (bs.t_s, bs.pos_m, self.bounce_vel_in_mps[k], self.spin_radps[i])
                else:
                    a = (bs.t_s, bs.pos_m, bs.vel_mps, bs.spin_radps)
                break
        return _hermite(a, b, t)


def _hermite(a: tuple, b: tuple, t: float) -> BallState:
    """Cubic Hermite between (t, p, v, w) end points a and b, evaluated at t."""
    ta, pa, va, wa = a
    tb, pb, vb, wb = b
    h = tb - ta
    if h <= 1e-12:
        return BallState(t, pb, vb, wb)
    s = (t - ta) / h
    s2, s3 = s * s, s * s * s
    h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
    pos = h00 * pa + h10 * h * va + h01 * pb + h11 * h * vb
    # derivative of the Hermite polynomial
    d00, d10, d01, d11 = 6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, -6 * s2 + 6 * s, 3 * s2 - 2 * s
    vel = (d00 * pa + d01 * pb) / h + d10 * va + d11 * vb
    spin = (1 - s) * wa + s * wb
    return BallState(t, pos, vel, spin)


# ------------------------------------------------------------------ component-wise kernels
# These work on Python floats and on numpy arrays alike (one ball or a batch).
def _accel(vx, vy, vz, wx, wy, wz, kd, km, g, sqrt):
    """a = g - k_d |v| v + k_m (omega x v), component-wise."""
    s = sqrt(vx * vx + vy * vy + vz * vz)
    ax = -kd * s * vx + km * (wy * vz - wz * vy)
    ay = -kd * s * vy + km * (wz * vx - wx * vz)
    az = -g - kd * s * vz + km * (wx * vy - wy * vx)
    return ax, ay, az


def _rk4(px, py, pz, vx, vy, vz, wx, wy, wz, h, kd, km, g, sqrt):
    """One classical RK4 step of dp/dt = v, dv/dt = a(v, omega) (a does not depend on p)."""
    a1x, a1y, a1z = _accel(vx, vy, vz, wx, wy, wz, kd, km, g, sqrt)
    hh = 0.5 * h
    v2x, v2y, v2z = vx + hh * a1x, vy + hh * a1y, vz + hh * a1z
    a2x, a2y, a2z = _accel(v2x, v2y, v2z, wx, wy, wz, kd, km, g, sqrt)
    v3x, v3y, v3z = vx + hh * a2x, vy + hh * a2y, vz + hh * a2z
    a3x, a3y, a3z = _accel(v3x, v3y, v3z, wx, wy, wz, kd, km, g, sqrt)
    v4x, v4y, v4z = vx + h * a3x, vy + h * a3y, vz + h * a3z
    a4x, a4y, a4z = _accel(v4x, v4y, v4z, wx, wy, wz, kd, km, g, sqrt)
    h6 = h / 6.0
    # p' = p + h/6 (v1 + 2 v2 + 2 v3 + v4);  v' = v + h/6 (a1 + 2 a2 + 2 a3 + a4)
    return (
        px + h6 * (vx + 2 * v2x + 2 * v3x + v4x),
        py + h6 * (vy + 2 * v2y + 2 * v3y + v4y),
        pz + h6 * (vz + 2 * v2z + 2 * v3z + v4z),
        vx + h6 * (a1x + 2 * a2x + 2 * a3x + a4x),
        vy + h6 * (a1y + 2 * a2y + 2 * a3y + a4y),
        vz + h6 * (a1z + 2 * a2z + 2 * a3z + a4z),
    )


def _contact_time(dz, vz, az, h, sqrt):
    """Smallest tau in [0, h] with dz + vz tau + az tau^2 / 2 = 0 (dz = z0 - z_contact >= 0,
    the ball moving down), in the cancellation-free form tau = 2 dz / (-vz + sqrt(vz^2 - 2 az
    dz)); falls back to the linear estimate when the quadratic has no root."""
    disc = vz * vz - 2.0 * az * dz
    if isinstance(disc, float):
        den = -vz + sqrt(max(disc, 0.0))
        tau = 2.0 * dz / den if den > 1e-12 else h
        return min(max(tau, 0.0), h)
    den = -vz + sqrt(np.maximum(disc, 0.0))
    tau = np.where(den > 1e-12, 2.0 * dz / np.where(den > 1e-12, den, 1.0), h)
    return np.clip(tau, 0.0, h)


def _bounce(vx, vy, vz, wx, wy, wz, e, mu, r, k=INERTIA_FACTOR):
    """Table impulse (n = +Z) on arrays or floats; returns (vx, vy, vz, wx, wy, wz) after.
    See the module docstring for the equations."""
    vx, vy, vz = np.asarray(vx, float), np.asarray(vy, float), np.asarray(vz, float)
    wx, wy, wz = np.asarray(wx, float), np.asarray(wy, float), np.asarray(wz, float)
    jn = (1.0 + e) * np.abs(vz)
    # contact-point slip velocity u = v_t + omega x (-r n)
    ux = vx - r * wy
    uy = vy + r * wx
    u = np.hypot(ux, uy)
    roll = k / (1.0 + k)
    rolls = roll * u <= mu * jn
    # slipping throughout: u > mu J_n / roll >= 0, so the quotient is below roll (dividing
    # only there: a denormal u of a rolling contact would overflow)
    scale = np.where(rolls, roll, mu * jn / np.where(rolls, 1.0, u))
    jx, jy = -scale * ux, -scale * uy
    kr = k * r
    return vx + jx, vy + jy, -e * vz, wx + jy / kr, wy - jx / kr, wz.copy()


# ------------------------------------------------------------------------------- physics
class BallPhysics:
    """The ball's equations of motion and their integration (see the module docstring)."""

    def __init__(self, phys: BallPhysicsConfig, ball: BallConfig, table: TableConfig) -> None:
        self.phys, self.ball, self.table = phys, ball, table
        r, m = ball.radius_m, ball.mass_kg
        area = math.pi * r * r
        self.g = GRAVITY_MPS2
        self.r = r
        # k_d = rho C_d A / (2 m);  k_m = rho C_l A r / (2 m)
        self.kd = 0.5 * phys.air_density_kgpm3 * phys.drag_coefficient * area / m
        self.km = 0.5 * phys.air_density_kgpm3 * phys.lift_coefficient * area * r / m
        self.e = phys.restitution
        self.mu = phys.friction
        self.dt_max = min(phys.dt_s, 0.001)
        self.z_contact = table.z_surface_m + r
        self.y_near, self.y_far = table.near_edge_y_m, table.far_edge_y_m
        self.half_width = table.width_m / 2
        self.net_y = table.net_y_m
        self.net_top = table.z_surface_m + table.net_height_m
        self.net_half_len = table.width_m / 2 + NET_OVERHANG_M
        self.z_floor = table.z_surface_m - FLOOR_BELOW_TABLE_M + r

    # -------------------------------------------------------------------------- helpers
    def accel(self, pos: np.ndarray, vel: np.ndarray, spin: np.ndarray) -> np.ndarray:
        """Flight acceleration (3,) at a state (position does not enter)."""
        del pos
        ax, ay, az = _accel(*map(float, vel), *map(float, spin), self.kd, self.km, self.g,
                            math.sqrt)
        return np.array([ax, ay, az])

    def on_table(self, x, y):
        """Whether a contact point (x, y) lies on the table (floats or arrays)."""
        return (y >= self.y_near) & (y <= self.y_far) & (abs(x) <= self.half_width)

    def hits_net(self, x, z):
        """Whether a ball whose centre crosses the net plane at (x, z) touches the net."""
        return ((abs(x) <= self.net_half_len) & (z - self.r < self.net_top)
                & (z + self.r > self.table.z_surface_m))

    def _substeps(self, dt_s: float) -> tuple[int, float]:
        n = max(1, math.ceil(dt_s / self.dt_max - 1e-9))
        return n, dt_s / n

    # ---------------------------------------------------------------- one ball (floats)
    def _step1(self, t, s, h, events):
        """One RK4 step of length h (<= dt_max) for one ball on Python floats, with the table
        bounce and the net resolved inside. s = (px, py, pz, vx, vy, vz, wx, wy, wz).
        Appends ("bounce", t_b, pos, v_in, v_out, w_out) / ("net", t_n, pos, v) to events."""
        kd, km, g, sq = self.kd, self.km, self.g, math.sqrt
        px, py, pz, vx, vy, vz, wx, wy, wz = s
        n = _rk4(px, py, pz, vx, vy, vz, wx, wy, wz, h, kd, km, g, sq)
        zc = self.z_contact
        if pz >= zc > n[2]:
            az = _accel(vx, vy, vz, wx, wy, wz, kd, km, g, sq)[2]
            tau = _contact_time(pz - zc, vz, az, h, sq)
            c = _rk4(px, py, pz, vx, vy, vz, wx, wy, wz, tau, kd, km, g, sq)
            if c[5] < 0 and self.on_table(c[0], c[1]):
                out = [float(q) for q in _bounce(c[3], c[4], c[5], wx, wy, wz, self.e,
                                                 self.mu, self.r)]
                events.append(("bounce", t + tau, (c[0], c[1], zc), (c[3], c[4], c[5]),
                               tuple(out[:3]), tuple(out[3:])))
                vx2, vy2, vz2, wx, wy, wz = out
                n = _rk4(c[0], c[1], zc, vx2, vy2, vz2, wx, wy, wz, h - tau, kd, km, g, sq)
        ny = self.net_y
        if (py > ny) != (n[1] > ny):
            f = (py - ny) / (py - n[1])
            xc, zc_ = px + f * (n[0] - px), pz + f * (n[2] - pz)
            if self.hits_net(xc, zc_):
                vxc, vyc, vzc = vx + f * (n[3] - vx), vy + f * (n[4] - vy), vz + f * (n[5] - vz)
                events.append(("net", t + f * h, (xc, ny, zc_), (vxc, vyc, vzc)))
                # the net absorbs the ball; it drops from there for the rest of the step
                n = _rk4(xc, ny, zc_, vxc, -NET_REBOUND * vyc, vzc, wx, wy, wz, (1 - f) * h,
                         kd, km, g, sq)
        return (*n, wx, wy, wz)

    def advance(self, state: BallState, dt_s: float) -> StepResult:
        """Advance one ball by ``dt_s`` (split into RK4 steps <= dt_max) and report the
        bounces and net contact inside."""
        if dt_s < 0:
            raise ValueError(f"dt_s must be >= 0, got {dt_s}")
        s = (*map(float, state.pos_m), *map(float, state.vel_mps), *map(float, state.spin_radps))
        t = state.t_s
        events: list = []
        if dt_s > 0:
            n, h = self._substeps(dt_s)
            for j in range(n):
                s = self._step1(state.t_s + j * h, s, h, events)
            t = state.t_s + dt_s
        res = StepResult(BallState(t, s[0:3], s[3:6], s[6:9]))
        for ev in events:
            if ev[0] == "bounce":
                res.bounces.append(BallState(ev[1], ev[2], ev[4], ev[5]))
            else:
                res.hit_net = True
        return res

    def step(self, state: BallState, dt_s: float) -> BallState:
        """The state ``dt_s`` later (bounce and net resolved inside the step)."""
        return self.advance(state, dt_s).state

    def simulate(self, state0: BallState, t_end_s: float, sample_dt_s: float,
                 y_stop_m: float = -0.5) -> Trajectory:
        """Fly one ball from ``state0`` and sample it every ``sample_dt_s`` until ``t_end_s``,
        until a sample has Y < ``y_stop_m``, until it reaches the floor, or until it hits
        the net (then the last sample is the net contact and ``hit_net`` is True)."""
        if sample_dt_s <= 0:
            raise ValueError(f"sample_dt_s must be > 0, got {sample_dt_s}")
        n_sub, h = self._substeps(sample_dt_s)
        s = (*map(float, state0.pos_m), *map(float, state0.vel_mps),
             *map(float, state0.spin_radps))
        t0 = state0.t_s
        ts, rows = [t0], [s]
        bounces, v_in = [], []
        hit_net = False
        k = 0
        while ts[-1] < t_end_s - 1e-12 and s[1] >= y_stop_m and s[2] >= self.z_floor:
            events: list = []
            for j in range(n_sub):
                s = self._step1(t0 + (k * n_sub + j) * h, s, h, events)
                if events and events[-1][0] == "net":
                    break
            for ev in events:
                if ev[0] == "bounce":
                    bounces.append(BallState(ev[1], ev[2], ev[4], ev[5]))
                    v_in.append(ev[3])
                else:
                    hit_net = True
                    ts.append(ev[1])
                    rows.append((*ev[2], *ev[3], *s[6:9]))
            if hit_net:
                break
            k += 1
            ts.append(t0 + k * sample_dt_s)
            rows.append(s)
        arr = np.array(rows, dtype=np.float64)
        return Trajectory(np.array(ts), arr[:, 0:3].copy(), arr[:, 3:6].copy(),
                          arr[:, 6:9].copy(), bounces, hit_net,
                          np.array(v_in, dtype=np.float64).reshape(-1, 3))

    # ---------------------------------------------------------------- many balls (arrays)
    def simulate_many(self, states0: list[BallState], t_end_s: float, sample_dt_s: float,
                      y_stop_m: float = -0.5, vectorise: bool | None = None
                      ) -> list[Trajectory]:
        """``simulate`` for a batch of balls at once (vectorised over balls; same physics,
        same stop rules). Each ball starts at its own ``t_s`` and is sampled on its own
        grid; ``t_end_s`` is absolute, as in ``simulate``. vectorise: integrate the batch as
        numpy arrays (None: when there are more than ``VECTORISE_MIN`` balls; below that
        the per-ball float loop of ``simulate`` is faster)."""
        K = len(states0)
        if K == 0:
            return []
        if not (K > VECTORISE_MIN if vectorise is None else vectorise):
            return [self.simulate(s, t_end_s, sample_dt_s, y_stop_m) for s in states0]
        if sample_dt_s <= 0:
            raise ValueError(f"sample_dt_s must be > 0, got {sample_dt_s}")
        n_sub, h = self._substeps(sample_dt_s)
        S = np.array([[*st.pos_m, *st.vel_mps, *st.spin_radps] for st in states0],
                     dtype=np.float64).T.copy()  # (9, K)
        t0 = np.array([st.t_s for st in states0])
        ids = np.arange(K)          # original index of each column
        n_steps = max(0, math.ceil((t_end_s - t0.min()) / sample_dt_s - 1e-9))
        buf = np.full((n_steps + 1, 9, K), np.nan)   # samples on each ball's grid
        buf[0] = S
        n_rec = np.ones(K, dtype=int)
        net_sample: dict[int, tuple[float, np.ndarray]] = {}
        bounces: list[list] = [[] for _ in range(K)]
        v_in: list[list] = [[] for _ in range(K)]
        hit = np.zeros(K, dtype=bool)
        kd, km, g, sq = self.kd, self.km, self.g, np.sqrt
        zc, ny = self.z_contact, self.net_y
        for k in range(n_steps):
            done_net = np.zeros(S.shape[1], dtype=bool)
            for j in range(n_sub):
                tj = t0[ids] + (k * n_sub + j) * h
                px, py, pz, vx, vy, vz, wx, wy, wz = S
                N = np.array(_rk4(px, py, pz, vx, vy, vz, wx, wy, wz, h, kd, km, g, sq))
                W = S[6:9].copy()
                cand = (pz >= zc) & (N[2] < zc) & ~done_net
                if cand.any():
                    i = np.flatnonzero(cand)
                    a_z = _accel(vx[i], vy[i], vz[i], wx[i], wy[i], wz[i], kd, km, g, sq)[2]
                    tau = _contact_time(pz[i] - zc, vz[i], a_z, h, sq)
                    C = _rk4(px[i], py[i], pz[i], vx[i], vy[i], vz[i], wx[i], wy[i], wz[i],
                             tau, kd, km, g, sq)
                    ok = (C[5] < 0) & self.on_table(C[0], C[1])
                    if ok.any():
                        i, tau = i[ok], tau[ok]
                        cx, cy = C[0][ok], C[1][ok]
                        cv = (C[3][ok], C[4][ok], C[5][ok])
                        out = _bounce(*cv, wx[i], wy[i], wz[i], self.e, self.mu, self.r)
                        R = _rk4(cx, cy, np.full(len(i), zc), *out, h - tau, kd, km, g, sq)
                        for q in range(6):
                            N[q, i] = R[q]
                        for q in range(3):
                            W[q, i] = out[3 + q]
                        for m, col in enumerate(i):
                            o = ids[col]
                            bounces[o].append(BallState(
                                tj[col] + tau[m], (cx[m], cy[m], zc),
                                (out[0][m], out[1][m], out[2][m]),
                                (out[3][m], out[4][m], out[5][m])))
                            v_in[o].append((cv[0][m], cv[1][m], cv[2][m]))
                cross = ((py > ny) != (N[1] > ny)) & ~done_net
                if cross.any():
                    i = np.flatnonzero(cross)
                    f = (py[i] - ny) / (py[i] - N[1, i])
                    xc = px[i] + f * (N[0, i] - px[i])
                    zn = pz[i] + f * (N[2, i] - pz[i])
                    hn = self.hits_net(xc, zn)
                    for m in np.flatnonzero(hn):
                        col = i[m]
                        o = ids[col]
                        fm = f[m]
                        vel = S[3:6, col] + fm * (N[3:6, col] - S[3:6, col])
                        net_sample[o] = (tj[col] + fm * h,
                                         np.array([xc[m], ny, zn[m], *vel, *W[:, col]]))
                        hit[o] = True
                        done_net[col] = True
                S = np.vstack([N, W])
            tk = t0[ids] + (k + 1) * sample_dt_s
            live = ~done_net
            buf[k + 1][:, ids[live]] = S[:, live]
            n_rec[ids[live]] = k + 2
            stop = (done_net | (S[1] < y_stop_m) | (S[2] < self.z_floor)
                    | (tk >= t_end_s - 1e-12))
            if stop.any():
                keep = ~stop
                S, ids = S[:, keep], ids[keep]
                if S.shape[1] == 0:
                    break
        out_traj = []
        for o in range(K):
            arr = buf[:n_rec[o], :, o]
            tt = t0[o] + np.arange(n_rec[o]) * sample_dt_s
            if o in net_sample:
                tt = np.append(tt, net_sample[o][0])
                arr = np.vstack([arr, net_sample[o][1]])
            out_traj.append(Trajectory(tt, arr[:, 0:3].copy(),
                                       arr[:, 3:6].copy(), arr[:, 6:9].copy(), bounces[o],
                                       bool(hit[o]),
                                       np.array(v_in[o], dtype=np.float64).reshape(-1, 3)))
        return out_traj

    def land_many(self, pos0: np.ndarray, vel0: np.ndarray, spin: np.ndarray,
                  t_max_s: float = 3.0, dt_s: float | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Free flight (no table, no net) of a batch until each ball's centre comes down
        through Z = z_surface + r. pos0, vel0, spin: (3, K). Returns (landing xy (2, K),
        landing time (K,)); NaN for a ball that does not come down within ``t_max_s``.
        dt_s: RK4 step (default sim.ball.dt_s; the aiming loop uses a coarser one)."""
        kd, km, g, sq = self.kd, self.km, self.g, np.sqrt
        zc, h = self.z_contact, (self.dt_max if dt_s is None else dt_s)
        K = pos0.shape[1]
        if K <= VECTORISE_MIN:
            xy = np.full((2, K), np.nan)
            tl = np.full(K, np.nan)
            for i in range(K):
                r = self._land1(*map(float, pos0[:, i]), *map(float, vel0[:, i]),
                                *map(float, spin[:, i]), h, t_max_s)
                if r is not None:
                    xy[0, i], xy[1, i], tl[i] = r
            return xy, tl
        S = np.vstack([pos0, vel0]).astype(np.float64)
        W = np.asarray(spin, dtype=np.float64)
        ids = np.arange(K)
        xy = np.full((2, K), np.nan)
        tl = np.full(K, np.nan)
        for k in range(math.ceil(t_max_s / h)):
            px, py, pz, vx, vy, vz = S
            wx, wy, wz = W
            N = np.array(_rk4(px, py, pz, vx, vy, vz, wx, wy, wz, h, kd, km, g, sq))
            land = (pz >= zc) & (N[2] < zc)
            if land.any():
                i = np.flatnonzero(land)
                a_z = _accel(vx[i], vy[i], vz[i], wx[i], wy[i], wz[i], kd, km, g, sq)[2]
                tau = _contact_time(pz[i] - zc, vz[i], a_z, h, sq)
                C = _rk4(px[i], py[i], pz[i], vx[i], vy[i], vz[i], wx[i], wy[i], wz[i], tau,
                         kd, km, g, sq)
                xy[0, ids[i]], xy[1, ids[i]] = C[0], C[1]
                tl[ids[i]] = k * h + tau
                keep = ~land
                S, W, ids = N[:, keep], W[:, keep], ids[keep]
                if len(ids) == 0:
                    break
            else:
                S = N
        return xy, tl

    def _land1(self, px, py, pz, vx, vy, vz, wx, wy, wz, h, t_max_s):
        """``land_many`` for one ball on floats: (x, y, t) of the landing or None."""
        kd, km, g, sq = self.kd, self.km, self.g, math.sqrt
        zc = self.z_contact
        for k in range(math.ceil(t_max_s / h)):
            n = _rk4(px, py, pz, vx, vy, vz, wx, wy, wz, h, kd, km, g, sq)
            if pz >= zc > n[2]:
                az = _accel(vx, vy, vz, wx, wy, wz, kd, km, g, sq)[2]
                tau = _contact_time(pz - zc, vz, az, h, sq)
                c = _rk4(px, py, pz, vx, vy, vz, wx, wy, wz, tau, kd, km, g, sq)
                return c[0], c[1], k * h + tau
            px, py, pz, vx, vy, vz = n
        return None
