"""The opponent: varied, realistic shots from the far end onto the robot's half.

Each candidate shot is drawn from its own random stream ``default_rng([seed, index])``, so
the sequence is reproducible from the seed and does not depend on how it is batched:

1. a *kind* (drive, topspin, backspin, sidespin, lob, smash; ``KINDS`` gives weights and
   ranges, intersected with the sim.launcher speed range and capped at its spin_max_rps)
   -> launch speed |v0|, spin (rev/s, magnitude and axis), launch point (behind or just
   above the far end, Y in [2.9, 3.4] m, X in [-0.6, 0.6] m, a kind-dependent height above
   the table) and a bounce target (x, y) on the robot's half, at least ``MARGIN_M`` inside
   the edges, the side lines and the net, on the line toward an aim point |x| <= 0.8 m on
   the impact plane;
2. the launch direction (elevation theta, azimuth phi from -Y toward +X) that makes the
   free flight land on the target is found by shooting: damped Newton iterations on the
   simulated landing point, Jacobian by finite differences, all candidates integrated
   together (``BallPhysics.land_many``); the first guess is the drag-free parabola. Kinds
   with ``elev_deg`` (pushes/chops, lobs) fix the elevation and solve for the speed
   instead, so a short push comes out slow and a long one faster;
3. the full flight (table, net) is simulated and the shot is kept only if it clears the net,
   its first bounce is the target on the robot's half, it does not bounce again before the
   impact plane and it crosses Y = 0 moving toward -Y. Otherwise the candidate is dropped
   and the next one is drawn.

Spin axes are built relative to the horizontal launch direction d: topspin is along
Z x d (for d = -Y that is +X, see ``core.sim.ball``), sidespin along +-Z, plus a small
random tilt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from core.config import RigConfig
from core.io.tracks import Track
from core.sim.ball import BallPhysics, BallState, Trajectory

#: Bounce targets stay this far inside the table edges, side lines and the net (m).
MARGIN_M = 0.08
#: Half-width of the band on the impact plane the opponent aims at (m).
AIM_X_M = 0.8
#: Tracks are cut after the first sample beyond this Y (m).
TRACK_END_Y_M = -0.3
#: RK4 step of the aiming flights (s); the kept shot is re-simulated at sim.ball.dt_s.
NEWTON_DT_S = 0.002
#: Candidates solved together at least (more per batch is nearly free: it is vectorised).
MIN_BATCH = 4
#: A stream whose settings give (almost) no valid shot is refused instead of searched for
#: ever: after this many candidates per shot asked for, plus MIN_CANDIDATES (the default
#: launcher keeps ~4 of 5).
MAX_CANDIDATES_PER_SHOT = 50
MIN_CANDIDATES = 200
#: Flight-time limit for one shot (s).
MAX_FLIGHT_S = 4.0


@dataclass(frozen=True)
class ShotKind:
    """Ranges one kind of shot is drawn from (uniformly). Spins in rev/s: top (+ topspin,
    - backspin) and side (about Z, random sign). height: launch height above the table
    surface. depth: bounce target as a fraction of the robot's half, 0 = near edge,
    1 = net. high_arc: aim with the high (lob) solution. elev_deg: when set, the launch
    elevation is drawn from this range and the *speed* is solved for (it must then fall in
    speed_mps), which makes short balls slow, as pushes are."""

    name: str
    weight: float
    speed_mps: tuple[float, float]
    top_rps: tuple[float, float]
    side_rps: tuple[float, float]
    height_m: tuple[float, float]
    depth: tuple[float, float]
    high_arc: bool = False
    elev_deg: tuple[float, float] | None = None


KINDS: tuple[ShotKind, ...] = (
    ShotKind("drive", 0.25, (7.0, 11.0), (10.0, 35.0), (0.0, 10.0), (0.15, 0.45), (0.1, 0.7)),
    ShotKind("topspin", 0.20, (6.0, 10.0), (35.0, 60.0), (0.0, 10.0), (0.10, 0.50), (0.1, 0.7)),
    ShotKind("backspin", 0.20, (3.0, 8.0), (-50.0, -10.0), (0.0, 10.0), (0.05, 0.30),
             (0.2, 0.95), elev_deg=(8.0, 35.0)),
    ShotKind("sidespin", 0.15, (5.0, 9.0), (-15.0, 25.0), (20.0, 50.0), (0.10, 0.40),
             (0.1, 0.8)),
    ShotKind("lob", 0.10, (5.0, 10.0), (10.0, 40.0), (0.0, 10.0), (0.30, 1.00),
             (0.05, 0.5), high_arc=True, elev_deg=(45.0, 65.0)),
    ShotKind("smash", 0.10, (10.0, 13.0), (0.0, 20.0), (0.0, 5.0), (0.60, 1.10), (0.1, 0.6)),
)
KIND_NAMES = tuple(k.name for k in KINDS)


@dataclass
class Shot:
    """One launched ball. spin_rps: angular velocity in rev/s (robot frame, (3,));
    state0: the launch state (t = 0); bounce_target_xy: where it was aimed to bounce (m);
    trajectory: the verified full flight (set by the Launcher)."""

    kind: str
    speed_mps: float
    spin_rps: np.ndarray
    state0: BallState
    bounce_target_xy: tuple[float, float]
    index: int = -1
    trajectory: Trajectory | None = field(default=None, repr=False, compare=False)


@dataclass
class _Candidate:
    index: int
    kind: ShotKind
    speed: float
    spin_radps: np.ndarray
    pos0: np.ndarray
    target: tuple[float, float]
    theta0: float
    phi0: float
    by_speed: bool = False
    speed_range: tuple[float, float] = (0.0, math.inf)


class Launcher:
    """Shots from the far end, deterministic from ``seed`` (see the module docstring).
    ``shot()``/``shots(n)`` continue one stream; ``tracks(n)`` returns the next n shots'
    flights sampled at ``sim.launcher.sample_rate_hz`` until Y < -0.3 m."""

    def __init__(self, cfg: RigConfig, seed: int) -> None:
        self.cfg = cfg
        self.seed = int(seed)
        self.lcfg = cfg.sim.launcher
        self.physics = BallPhysics(cfg.sim.ball, cfg.ball, cfg.table)
        self.sample_dt_s = 1.0 / self.lcfg.sample_rate_hz
        self._next_index = 0
        self._buffer: list[Shot] = []
        self.candidates_tried = 0
        self.rejected: dict[str, int] = {}
        w = np.array([k.weight for k in KINDS])
        self._kind_p = w / w.sum()

    # --------------------------------------------------------------------- public API
    def shot(self) -> Shot:
        return self.shots(1)[0]

    def shots(self, n: int) -> list[Shot]:
        """The next ``n`` valid shots of the stream."""
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        budget = self.candidates_tried + MAX_CANDIDATES_PER_SHOT * n + MIN_CANDIDATES
        while len(self._buffer) < n:
            if self.candidates_tried > budget:
                why = ", ".join(f"{k} {v}" for k, v in sorted(
                    self.rejected.items(), key=lambda kv: -kv[1]))
                raise ValueError(
                    f"the launcher found {len(self._buffer)} of {n} shots in "
                    f"{self.candidates_tried} candidates: its settings leave almost no shot "
                    "that clears the net, lands once on this side and reaches the paddle "
                    "(sim.launcher.speed_min_mps / speed_max_mps / spin_max_rps, the table's "
                    f"size and place); rejected: {why}")
            need = n - len(self._buffer)
            size = max(MIN_BATCH, int(need * 1.3))
            batch = [self._draw(self._next_index + i) for i in range(size)]
            self._next_index += len(batch)
            self._buffer.extend(self._solve(batch))
        out, self._buffer = self._buffer[:n], self._buffer[n:]
        return out

    def trajectory(self, shot: Shot) -> Trajectory:
        """The shot's full flight, sampled at the launcher rate, until Y < -0.5 m."""
        if shot.trajectory is None:
            shot.trajectory = self.physics.simulate(shot.state0, MAX_FLIGHT_S,
                                                    self.sample_dt_s, y_stop_m=-0.5)
        return shot.trajectory

    def tracks(self, n: int) -> list[Track]:
        """The next ``n`` shots as tracks (track_id 0..n-1, t from launch) that end with the
        first sample beyond Y = -0.3 m."""
        return [shot_track(i, self.trajectory(s)) for i, s in enumerate(self.shots(n))]

    # -------------------------------------------------------------------- internals
    def _range(self, lo_hi: tuple[float, float], lo: float, hi: float) -> tuple[float, float]:
        a, b = max(lo_hi[0], lo), min(lo_hi[1], hi)
        return (a, b) if a <= b else (lo, hi)

    def _draw(self, index: int) -> _Candidate:
        rng = np.random.default_rng([self.seed, index])
        lc, tb = self.lcfg, self.cfg.table
        kind = KINDS[int(rng.choice(len(KINDS), p=self._kind_p))]
        speed_range = self._range(kind.speed_mps, lc.speed_min_mps, lc.speed_max_mps)
        speed = float(rng.uniform(*speed_range))
        elev = math.radians(float(rng.uniform(*kind.elev_deg))) if kind.elev_deg else None
        top = float(rng.uniform(*kind.top_rps))
        side = float(rng.uniform(*kind.side_rps)) * (1.0 if rng.random() < 0.5 else -1.0)
        tilt = rng.normal(0.0, 0.15, size=2)  # rad, random axis tilt
        x0 = float(rng.uniform(-0.6, 0.6))
        y0 = float(rng.uniform(2.9, 3.4))
        z0 = tb.z_surface_m + float(rng.uniform(*kind.height_m))
        y_lo, y_hi = tb.near_edge_y_m + MARGIN_M, tb.net_y_m - MARGIN_M
        d = float(rng.uniform(*kind.depth))
        yb = y_lo + d * (y_hi - y_lo)
        # the opponent aims at a point x_aim on the impact plane (mostly within reach); the
        # bounce lies on the straight line (plan view) from the launch point to it
        x_aim = float(rng.uniform(-AIM_X_M, AIM_X_M))
        half = tb.width_m / 2 - MARGIN_M
        xb = float(np.clip(x0 + (x_aim - x0) * (y0 - yb) / y0, -half, half))
        # horizontal launch direction toward the target; topspin axis = Z x d_h
        phi = math.atan2(xb - x0, y0 - yb)
        dh = np.array([math.sin(phi), -math.cos(phi), 0.0])
        top_axis = np.cross([0.0, 0.0, 1.0], dh)
        w = top * top_axis + side * np.array([0.0, 0.0, 1.0])
        w = w + tilt[0] * abs(top) * dh + tilt[1] * abs(side) * top_axis
        mag = float(np.linalg.norm(w))
        if mag > lc.spin_max_rps > 0:
            w *= lc.spin_max_rps / mag
        elif lc.spin_max_rps == 0:
            w = np.zeros(3)
        dist, drop = math.hypot(xb - x0, y0 - yb), z0 - self.physics.z_contact
        if elev is None:
            theta = _parabola_elevation(speed, dist, drop, kind.high_arc)
        else:
            theta, speed = elev, _parabola_speed(elev, dist, drop)
        return _Candidate(index, kind, speed, 2 * math.pi * w, np.array([x0, y0, z0]),
                          (xb, yb), theta, phi, elev is not None, speed_range)

    def _reject(self, why: str) -> None:
        self.rejected[why] = self.rejected.get(why, 0) + 1

    def _solve(self, cands: list[_Candidate]) -> list[Shot]:
        """Shoot all candidates onto their targets, verify the full flights, keep the good."""
        self.candidates_tried += len(cands)
        ok = [c for c in cands if math.isfinite(c.theta0) and math.isfinite(c.speed)]
        for _ in range(len(cands) - len(ok)):
            self._reject("too slow to reach")
        if not ok:
            return []
        theta, speed, phi, conv = self._newton(ok)
        states, keep = [], []
        for c, th, sp, ph, cv in zip(ok, theta, speed, phi, conv, strict=True):
            if not cv:
                self._reject("no aim found")
                continue
            if not c.speed_range[0] <= sp <= c.speed_range[1]:
                self._reject("speed out of range")
                continue
            c.speed = float(sp)
            v0 = sp * np.array([math.sin(ph) * math.cos(th), -math.cos(ph) * math.cos(th),
                                math.sin(th)])
            states.append(BallState(0.0, c.pos0, v0, c.spin_radps))
            keep.append(c)
        trajs = self.physics.simulate_many(states, MAX_FLIGHT_S, self.sample_dt_s,
                                           y_stop_m=-0.5)
        shots = []
        for c, st, tr in zip(keep, states, trajs, strict=True):
            why = self._check(c, tr)
            if why:
                self._reject(why)
                continue
            shots.append(Shot(c.kind.name, c.speed, c.spin_radps / (2 * math.pi), st, c.target,
                              c.index, tr))
        return shots

    def _newton(self, cands: list[_Candidate], tol_m: float = 1e-3, max_iter: int = 8):
        """Damped Newton on landing(q, phi) = target for all candidates at once, where q is
        the elevation theta (speed fixed) or, for ``by_speed`` candidates, the speed
        (elevation fixed). The step delta = -J^-1 r (J by forward differences) is scaled by
        a per-candidate factor lam that halves whenever the miss grows (the step is then
        retried from the best point) and doubles back toward 1 after a success.
        Returns (theta, speed, phi, converged)."""
        K = len(cands)
        pos0 = np.array([c.pos0 for c in cands]).T
        spin = np.array([c.spin_radps for c in cands]).T
        target = np.array([c.target for c in cands]).T
        by_speed = np.array([c.by_speed for c in cands])
        theta = np.array([c.theta0 for c in cands])
        speed = np.array([c.speed for c in cands])
        # the unknowns: q (theta or speed) and phi
        q = np.where(by_speed, speed, theta)
        phi = np.array([c.phi0 for c in cands])
        eps = np.where(by_speed, 1e-3, 1e-4)
        q_step = np.where(by_speed, 1.5, 0.15)
        q_lo, q_hi = np.where(by_speed, 0.5, -0.8), np.where(by_speed, 25.0, 1.45)
        active = np.ones(K, dtype=bool)
        conv = np.zeros(K, dtype=bool)
        best_err = np.full(K, np.inf)
        best = np.vstack([q, phi])
        step = np.zeros((2, K))
        lam = np.ones(K)

        def velocity(idx, qq, pp):
            th = np.where(by_speed[idx], theta[idx], qq)
            sp = np.where(by_speed[idx], qq, speed[idx])
            return sp * np.array([np.sin(pp) * np.cos(th), -np.cos(pp) * np.cos(th), np.sin(th)])

        for _ in range(max_iter):
            i = np.flatnonzero(active)
            if len(i) == 0:
                break
            i3 = np.tile(i, 3)
            qq = np.concatenate([q[i], q[i] + eps[i], q[i]])
            pp = np.concatenate([phi[i], phi[i], phi[i] + eps[i]])
            xy, _tl = self.physics.land_many(pos0[:, i3], velocity(i3, qq, pp), spin[:, i3],
                                             t_max_s=MAX_FLIGHT_S, dt_s=NEWTON_DT_S)
            n = len(i)
            f0, f1, f2 = xy[:, :n], xy[:, n:2 * n], xy[:, 2 * n:]
            r = f0 - target[:, i]
            err = np.hypot(r[0], r[1])
            finite = np.isfinite(err) & np.isfinite(f1).all(0) & np.isfinite(f2).all(0)
            err = np.where(finite, err, np.inf)
            done = err < tol_m
            conv[i[done]] = True
            best[:, i[done]] = q[i[done]], phi[i[done]]
            active[i[done]] = False
            lost = ~finite & np.isinf(best_err[i])  # the first guess does not even land
            active[i[lost]] = False
            worse = ~done & ~lost & (err >= best_err[i])
            # a worse point: go back to the best one with half the step
            wi = i[worse]
            lam[wi] *= 0.5
            q[wi] = best[0, wi] + lam[wi] * step[0, wi]
            phi[wi] = best[1, wi] + lam[wi] * step[1, wi]
            active[wi[lam[wi] < 1e-3]] = False
            go = ~done & ~worse & finite
            if not go.any():
                continue
            g = i[go]
            best_err[g] = err[go]
            best[:, g] = q[g], phi[g]
            lam[g] = np.minimum(1.0, 2.0 * lam[g])
            # J = d(landing xy)/d(q, phi); Newton step  delta = -J^-1 r
            e = eps[i]
            j11, j21 = (f1[0] - f0[0]) / e, (f1[1] - f0[1]) / e
            j12, j22 = (f2[0] - f0[0]) / e, (f2[1] - f0[1]) / e
            det = j11 * j22 - j12 * j21
            det = np.where(np.abs(det) > 1e-12, det, np.nan)
            dq = -(j22 * r[0] - j12 * r[1]) / det
            dph = -(-j21 * r[0] + j11 * r[1]) / det
            step[0, g] = np.clip(dq[go], -q_step[g], q_step[g])
            step[1, g] = np.clip(dph[go], -0.10, 0.10)
            q[g] = np.clip(best[0, g] + lam[g] * step[0, g], q_lo[g], q_hi[g])
            phi[g] = best[1, g] + lam[g] * step[1, g]
            active[g[~np.isfinite(q[g] + phi[g])]] = False
        theta_out = np.where(by_speed, theta, best[0])
        speed_out = np.where(by_speed, best[0], speed)
        return theta_out, speed_out, best[1], conv

    def _check(self, c: _Candidate, tr: Trajectory) -> str:
        """Why a flight is not a valid shot ('' when it is)."""
        tb = self.cfg.table
        if tr.hit_net:
            return "net"
        if not tr.bounces:
            return "no bounce"
        b = tr.bounces[0]
        if not (tb.near_edge_y_m + MARGIN_M - 1e-3 <= b.pos_m[1] <= tb.net_y_m - MARGIN_M + 1e-3
                and abs(b.pos_m[0]) <= tb.width_m / 2 - MARGIN_M + 1e-3):
            return "bounce off target"
        i_cross = _first_crossing_index(tr.pos_m[:, 1], tr.vel_mps[:, 1])
        if i_cross is None:
            return "no crossing"
        if len(tr.bounces) > 1 and tr.bounces[1].t_s <= tr.t_s[i_cross + 1]:
            return "second bounce"
        return ""


def _first_crossing_index(y: np.ndarray, vy: np.ndarray) -> int | None:
    """Index i of the first sample pair with y[i] >= 0 > y[i+1] (moving toward -Y)."""
    idx = np.flatnonzero((y[:-1] >= 0) & (y[1:] < 0))
    return int(idx[0]) if len(idx) else None


def _parabola_elevation(v: float, dist_m: float, drop_m: float, high: bool) -> float:
    """Drag-free launch elevation (rad) that lands ``dist_m`` away and ``drop_m`` lower:
    with T = tan(theta) and a = g d^2 / (2 v^2):  a T^2 - d T + (a - drop) = 0. NaN when the
    speed cannot reach."""
    g = 9.81
    a = g * dist_m * dist_m / (2 * v * v)
    disc = dist_m * dist_m - 4 * a * (a - drop_m)
    if disc < 0:
        return math.nan
    root = (dist_m + math.sqrt(disc)) if high else (dist_m - math.sqrt(disc))
    return math.atan(root / (2 * a))


def _parabola_speed(theta: float, dist_m: float, drop_m: float) -> float:
    """Drag-free launch speed at elevation ``theta`` that lands ``dist_m`` away and
    ``drop_m`` lower: v^2 = g d^2 / (2 cos^2(theta) (d tan(theta) + drop)); NaN if none."""
    den = 2 * math.cos(theta) ** 2 * (dist_m * math.tan(theta) + drop_m)
    return math.sqrt(9.81 * dist_m * dist_m / den) if den > 0 else math.nan


def shot_track(track_id: int, tr: Trajectory, end_y_m: float = TRACK_END_Y_M) -> Track:
    """A trajectory as a track: its samples (without an off-grid net sample) up to and
    including the first one beyond ``end_y_m``."""
    y = tr.pos_m[:, 1]
    beyond = np.flatnonzero(y < end_y_m)
    n = int(beyond[0]) + 1 if len(beyond) else len(y)
    return Track(track_id, tr.t_s[:n].copy(), tr.pos_m[:n].copy())
