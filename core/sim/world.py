"""The simulated world: a sequence of balls in flight, the robot's camera, and the truth.

``World`` is the ``SceneSource`` the simulated camera renders from (``core.io.cameras``):
``ball_at(t)`` is the true ball centre and velocity (robot frame) at world time t, or None
when no ball is in flight; ``lens_at(t)`` / ``lens_vel_at(t)`` come from the robot model's
own motion history (``core.sim.robot.RobotModel``), so the eye-in-hand camera sees what the
moving paddle sees.

Balls are ground-truth tracks (SPEC section 9 files, ``core.io.tracks.Track``, or launcher
shots) placed on the world clock: ball i flies from ``t_start_s`` for the track's duration.
Positions are interpolated linearly between the track's samples (>= 100 Hz: the chord error
of a parabola is g dt^2 / 8 <= 0.12 mm), velocities by the central difference of the
enclosing samples. Except across a bounce: in a sample interval where the vertical
velocity turns from falling to rising by more than ``BOUNCE_DVZ_MPS`` (gravity alone changes
it by 0.1 m/s in 10 ms), the ball moves on the incoming interval's velocity until the
contact and on the outgoing one's after it, the contact time where the two meet in height
(``Ball._bounce_at``); the chord instead floated the ball up to 11 mm above the table and
gave the blur a vertical velocity off by up to 9 m/s, in one frame of about a quarter of
the shots.

Truth for scoring (SPEC section 2): the crossing of Y = 0 moving toward -Y at t*, (x*, z*);
a ball is a **hit** when the *actual* paddle centre at t* satisfies
max(|x_p - x*|, |z_p - z*|) <= paddle half-size; it is **reachable** when (x*, z*) lies in
the workspace. The product never reads any of this; the evaluation and the booth's hit
counter do.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from core.config import RigConfig


@dataclass(frozen=True, slots=True)
class TrueCrossing:
    """Where and when the true ball centre crosses Y = 0 (world time, robot frame)."""

    t_s: float
    x_m: float
    z_m: float


#: a sample interval whose neighbours' vertical velocities turn from falling to rising by
#: more than this holds a bounce (module docstring), m/s
BOUNCE_DVZ_MPS = 1.0


def first_crossing(t_s: np.ndarray, xyz_m: np.ndarray) -> TrueCrossing | None:
    """The first downward (toward -Y) crossing of Y = 0 by linear interpolation."""
    y = xyz_m[:, 1]
    idx = np.nonzero((y[:-1] > 0) & (y[1:] <= 0))[0]
    if idx.size == 0:
        return None
    i = int(idx[0])
    w = y[i] / (y[i] - y[i + 1])
    p = xyz_m[i] + w * (xyz_m[i + 1] - xyz_m[i])
    return TrueCrossing(float(t_s[i] + w * (t_s[i + 1] - t_s[i])), float(p[0]), float(p[2]))


class Ball:
    """One ball flight on the world clock (a track shifted to start at ``t_start_s``)."""

    def __init__(self, ball_id: int, t_s: np.ndarray, xyz_m: np.ndarray, t_start_s: float,
                 source_id: int | None = None) -> None:
        t = np.asarray(t_s, dtype=np.float64)
        p = np.asarray(xyz_m, dtype=np.float64)
        if t.ndim != 1 or p.shape != (t.size, 3) or t.size < 2:
            raise ValueError(f"ball {ball_id}: need >= 2 samples of (t, x, y, z)")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p)) and np.all(np.diff(t) > 0)):
            raise ValueError(f"ball {ball_id}: samples must be finite with increasing time")
        self.ball_id = int(ball_id)
        self.source_id = ball_id if source_id is None else int(source_id)
        self.t = t - t[0] + float(t_start_s)
        self.xyz = p
        c = first_crossing(self.t, self.xyz)
        self.crossing: TrueCrossing | None = c
        self._bounce_at = self._bounces()

    @classmethod
    def from_track(cls, track, t_start_s: float, ball_id: int | None = None) -> Ball:
        """From a ``core.io.tracks.Track`` (attributes track_id, t_s, xyz_m)."""
        tid = int(track.track_id)
        b = cls(tid if ball_id is None else ball_id, track.t_s, track.xyz_m, t_start_s,
                source_id=tid)
        crossing = getattr(track, "crossing", None)
        if callable(crossing):  # the track file's own definition of t* (cubic interpolation)
            c = crossing()
            shift = float(t_start_s) - float(np.asarray(track.t_s)[0])
            b.crossing = None if c is None else TrueCrossing(c.t_s + shift, c.x_m, c.z_m)
        return b

    @property
    def t_start_s(self) -> float:
        return float(self.t[0])

    @property
    def t_end_s(self) -> float:
        return float(self.t[-1])

    def in_flight(self, t_s: float) -> bool:
        return self.t[0] <= t_s <= self.t[-1]

    def _bounces(self) -> dict[int, tuple[float, np.ndarray, np.ndarray]]:
        """Sample interval i -> (contact time, incoming velocity, outgoing velocity) for
        the intervals a bounce lies in (module docstring)."""
        t, p = self.t, self.xyz
        if t.size < 4:
            return {}
        v = np.diff(p, axis=0) / np.diff(t)[:, None]   # secant velocity of each interval
        out = {}
        for i in np.nonzero((v[:-2, 2] < 0) & (v[2:, 2] > 0)
                            & (v[2:, 2] - v[:-2, 2] > BOUNCE_DVZ_MPS))[0] + 1:
            v_in, v_out = v[i - 1], v[i + 1]
            # z_i + v_in (tc - t_i) = z_{i+1} + v_out (tc - t_{i+1})
            tc = (p[i + 1, 2] - p[i, 2] + v_in[2] * t[i] - v_out[2] * t[i + 1]) \
                / (v_in[2] - v_out[2])
            out[int(i)] = (float(min(max(tc, t[i]), t[i + 1])), v_in, v_out)
        return out

    def state_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(position, velocity) at world time t (inside the flight)."""
        t = self.t
        i = int(np.searchsorted(t, t_s, side="right")) - 1
        i = min(max(i, 0), t.size - 2)
        b = self._bounce_at.get(i)
        if b is not None:
            tc, v_in, v_out = b
            if t_s < tc:
                return self.xyz[i] + v_in * (t_s - t[i]), v_in.copy()
            return self.xyz[i + 1] + v_out * (t_s - t[i + 1]), v_out.copy()
        w = (t_s - t[i]) / (t[i + 1] - t[i])
        pos = self.xyz[i] + w * (self.xyz[i + 1] - self.xyz[i])
        vel = (self.xyz[i + 1] - self.xyz[i]) / (t[i + 1] - t[i])
        return pos, vel


@dataclass(frozen=True, slots=True)
class BallScore:
    """The truth-side score of one ball (SPEC section 2)."""

    ball_id: int
    source_id: int
    crossing: TrueCrossing
    paddle_xyz: np.ndarray
    dx_m: float
    dz_m: float
    hit: bool
    reachable: bool


def paddle_offset(cfg: RigConfig, paddle_xyz, x_m: float, z_m: float
                  ) -> tuple[float, float, bool]:
    """(dx, dz, hit) of a paddle centre against a crossing at (x, z) (SPEC section 2):
    hit = max(|dx|, |dz|) <= half the paddle size."""
    dx, dz = float(paddle_xyz[0] - x_m), float(paddle_xyz[2] - z_m)
    return dx, dz, max(abs(dx), abs(dz)) <= cfg.paddle.half_size_m


class World:
    """Balls in flight + the robot model's camera pose: a ``SceneSource`` and the truth.

    robot: the simulated robot (``RobotModel``: ``lens_at``, ``lens_vel_at``,
    ``paddle_at``); may be attached later with ``attach_robot``. feed: optional callable
    ``feed(after_s) -> list of tracks`` that supplies the next balls when the world runs dry
    (the launcher on the booth's simulated rig); ``gap_s`` separates consecutive balls.
    """

    def __init__(self, cfg: RigConfig, robot=None, *, feed: Callable[[int], list] | None = None,
                 gap_s: float = 1.5, horizon_s: float = 5.0) -> None:
        self.cfg = cfg
        self.robot = robot
        self.balls: list[Ball] = []
        self.feed = feed
        self.gap_s = float(gap_s)
        self.horizon_s = float(horizon_s)
        self._next_id = 0
        self._lock = threading.Lock()
        self._scored: set[int] = set()
        #: balls whose crossing could not be scored (older than the robot's kept history)
        self.unscored: list[int] = []
        #: lens queries ahead of the robot model (its thread behind real time)
        self.lens_behind = 0
        self._cursor = 0
        self._park = np.asarray(cfg.workspace.park_xyz_m, dtype=np.float64)
        self._lens_offset = np.asarray(cfg.camera.lens_offset_m, dtype=np.float64)

    def attach_robot(self, robot) -> None:
        self.robot = robot

    # ---------------------------------------------------------------- the balls
    def add_track(self, track, t_start_s: float | None = None,
                  not_before_s: float = 0.0) -> Ball:
        """Schedule a track; by default ``gap_s`` after the previous ball ends (and not
        before ``not_before_s``). Thread-safe against ``prune``."""
        with self._lock:
            if t_start_s is None:
                t_start_s = (self.balls[-1].t_end_s + self.gap_s) if self.balls else self.gap_s
                t_start_s = max(t_start_s, float(not_before_s))
            b = Ball.from_track(track, t_start_s, ball_id=self._next_id)
            self._next_id += 1
            self.balls.append(b)
        return b

    def hang_ball(self, xyz_robot, t_start_s: float, duration_s: float) -> Ball:
        """A ball hanging still at ``xyz_robot`` from ``t_start_s`` for ``duration_s`` (the
        identification's target, on a thread in front of the camera): a track of one
        position, sampled every 10 ms."""
        from core.io.tracks import Track

        t = np.arange(0.0, float(duration_s), 0.01)
        xyz = np.tile(np.asarray(xyz_robot, dtype=np.float64), (len(t), 1))
        return self.add_track(Track(-1, t, xyz), t_start_s=t_start_s)

    def _top_up(self, t_s: float) -> None:
        if self.feed is None:
            return
        while not self.balls or self.balls[-1].t_end_s < t_s + self.horizon_s:
            tracks = self.feed(1)
            if not tracks:
                return
            for tr in tracks:
                self.add_track(tr)

    def active_ball(self, t_s: float) -> Ball | None:
        self._top_up(t_s)
        bs = self.balls
        # balls are in time order: advance a cursor past the finished ones (t only grows
        # on the main path; a look-up further back scans from the start)
        if self._cursor < len(bs) and bs[self._cursor].t_start_s > t_s:
            self._cursor = 0
        while self._cursor < len(bs) and bs[self._cursor].t_end_s < t_s:
            self._cursor += 1
        for b in bs[self._cursor:]:
            if b.t_start_s > t_s:
                return None
            if b.in_flight(t_s):
                return b
        return None

    # ------------------------------------------------------------- SceneSource
    def ball_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        b = self.active_ball(t_s)
        return None if b is None else b.state_at(t_s)

    def _robot_time(self, t_s: float) -> float:
        """``t_s``, or the robot model's newest time when its thread is behind (real time on
        a starved host): the camera then shows the lens where the simulated robot last is,
        instead of failing the frame (counted in ``lens_behind``)."""
        t_model = getattr(self.robot, "t_s", t_s)
        if t_s > t_model:
            self.lens_behind += 1
            return t_model
        return t_s

    def lens_at(self, t_s: float) -> np.ndarray:
        if self.robot is None:
            return self._park + self._lens_offset
        return self.robot.lens_at(self._robot_time(t_s))

    def lens_vel_at(self, t_s: float) -> np.ndarray:
        if self.robot is None:
            return np.zeros(3)
        return self.robot.lens_vel_at(self._robot_time(t_s))

    # --------------------------------------------------------------- the truth
    def score(self, ball: Ball, paddle_xyz: np.ndarray) -> BallScore | None:
        """Score a ball against the actual paddle centre at its crossing time."""
        c = ball.crossing
        if c is None:
            return None
        p = np.asarray(paddle_xyz, dtype=np.float64)
        dx, dz, hit = paddle_offset(self.cfg, p, c.x_m, c.z_m)
        ws = self.cfg.workspace
        reachable = ws.x_min_m <= c.x_m <= ws.x_max_m and ws.z_min_m <= c.z_m <= ws.z_max_m
        return BallScore(ball.ball_id, ball.source_id, c, p, dx, dz, hit, reachable)

    def due_scores(self, now_s: float) -> list[BallScore]:
        """Scores of balls whose crossing time has passed (each ball once); needs a robot.

        Only crossings the robot model has already simulated are scored: in real time the
        robot node runs in its own thread and may be a cycle behind the loop's clock. A
        crossing older than the robot model's kept history is listed in ``unscored``.
        """
        out = []
        if self.robot is None:
            return out
        reached_s = min(now_s, getattr(self.robot, "t_s", now_s))
        for b in self.balls:
            if b.t_start_s > now_s:
                break
            if b.ball_id in self._scored or b.crossing is None or b.crossing.t_s > reached_s:
                continue
            self._scored.add(b.ball_id)
            try:
                paddle = self.robot.paddle_at(b.crossing.t_s)
            except ValueError:
                # older than the robot model's kept history: the process was paused (a
                # debugger, SIGSTOP) past the crossing; the ball is not scored
                self.unscored.append(b.ball_id)
                continue
            s = self.score(b, paddle)
            if s is not None:
                out.append(s)
        return out

    def prune(self, before_s: float) -> None:
        """Forget balls that ended before ``before_s`` (long real-time runs)."""
        with self._lock:
            keep = [b for b in self.balls if b.t_end_s >= before_s]
            self._cursor = 0
            self.balls = keep
            ids = {b.ball_id for b in keep}
            self._scored &= ids  # (ids only grow: a forgotten ball never comes back)
