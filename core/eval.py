"""Replay track files through the full chain on simulated time and score them (SPEC 2, 9).

For every track and mode: the track is placed on the world clock (``core.sim.world``), the
camera images are rendered from its ground-truth positions with the camera model (noise,
blur, flicker, occlusion, distractors, distortion, latency as configured), and the whole rig
runs on simulated time (``core.runtime.RigRuntime``): vision -> pose -> robot frame ->
predictor -> controller -> CAN setpoints on a virtual bus -> the simulated robot node. The
score uses the truth only:

* hit: at the true crossing time t*, the *actual* paddle centre is within the paddle square:
  max(|dx|, |dz|) <= half the paddle size (SPEC section 2);
* unreachable: the true crossing lies outside the workspace (kept out of the hit rate);
* hit-command timing error: t_hit - t*, t_hit = stroke start + stroke latency;
* impact-prediction error against the time before impact, t* - t (t = loop time of the
  prediction: what the product has at that moment); also counted from the capture time of the
  newest image the prediction used (t* - t_capture: the camera latency not included).

The **oracle** is the ceiling any predictor is measured against: could a robot with the same
dynamics (the same ``RobotModel`` behind the same safety limiter) be on the true impact (x*,
z*) at t*, knowing it from the moment the vision first focuses on the ball (the delivery time
of the first focused frame, camera parked)? ``core.reach`` answers it with the best setpoint
plan (a linear program over the setpoints of the frames left), executed on the simulated
robot. The oracle reachability is the fraction of reachable tracks that plan hits. Beside
it, the **truth-fed controller** (``oracle_controller``): the product's own controller told
the true impact on every frame from then on -- how much of the ceiling the controller alone
gives away, before any prediction error.

Shots are played in **sessions** (``session_shots`` consecutive tracks of the file, in file
order, on one table): what the product learns about the table carries from one shot to the
next within a session, as it does at the booth -- the EKF's estimate of the table's
restitution and friction from the rebounds it has watched (``core.predict.bounce_learning``);
every session starts from the priors (the calibrated table bounce, else the literature's:
``table_priors``). Nothing else carries over (each track has
its own world, robot and randomness from (seed, track_id)); the results do not depend on
``jobs``, which runs sessions (not tracks) in parallel. ``session_shots = 1``: every shot
alone, from the priors.

Hit rates carry a 95 % Wilson score interval:

    p_hat = k / n,  centre = (p_hat + z^2 / 2n) / (1 + z^2 / n),
    half  = z / (1 + z^2 / n) * sqrt(p_hat (1 - p_hat) / n + z^2 / 4n^2),   z = 1.96
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field

import numpy as np

from core.config import RigConfig
from core.control.controller import ControlInput, Controller, in_workspace_xz
from core.frames import Impact
from core.numeric_threads import one_core
from core.sim.world import TrueCrossing, World, paddle_offset
from core.telemetry import HitEvent, Mode, Telemetry

#: World time at which the ball starts (the camera runs and the robot is parked before).
LEAD_IN_S = 0.2
#: Simulated time after the crossing (so the hit is scored and the robot is seen returning).
TAIL_S = 0.1
#: Prediction-error figure of merit: the newest prediction made this long before impact.
PRED_HORIZON_S = 0.2
#: Shots per session (see the module docstring): a booth plays hundreds on one table; 25 is
#: short enough that 300 shots still run in 12 parallel sessions per mode.
SESSION_SHOTS = 25

EVAL_MODES = (Mode.KALMAN, Mode.POLY, Mode.EKF, Mode.TRACKING)
#: Seed of the rendered hall shared by all tracks (see ``_Worker.renderer``).
SCENE_SEED = 0

#: Issue #4's targets, printed under the table: the drag/spin-aware estimator's hits against
#: the oracle on simulated shots and on recorded tracks, its err@200, the speed per core.
TARGET_EKF_VS_ORACLE_SIM = 0.95
TARGET_EKF_VS_ORACLE_RECORDED = 0.90
TARGET_PRED_ERROR_200MS_M = 0.03
TARGET_SPEED_X = 20.0


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion k / n ((0, 1) for n = 0)."""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z / den * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def track_seed(seed: int, track_id: int) -> int:
    """Per-track render seed: deterministic, independent of --jobs and track order."""
    return (int(seed) * 1_000_003 + int(track_id) * 7919 + 17) % (2**31 - 1)


@dataclass
class TrackResult:
    """One track through the chain in one mode (times on the world clock)."""

    track_id: int
    mode: str
    has_crossing: bool
    reachable: bool
    hit: bool = False
    dx_m: float | None = None
    dz_m: float | None = None
    t_cross_s: float | None = None
    x_cross_m: float | None = None
    z_cross_m: float | None = None
    hit_timing_error_s: float | None = None
    first_focus_s: float | None = None
    n_frames: int = 0
    n_focus: int = 0
    n_faults: int = 0
    timed_out: bool = False
    wall_s: float = 0.0
    cpu_s: float = 0.0  # CPU time of this process's thread (all of the chain runs on it)
    sim_s: float = 0.0
    # the table's bounce the EKF started this shot from: (restitution, friction, rebounds of
    # the session it was learned from); None in the other modes
    bounce_start: tuple[float, float, int] | None = None
    # (t* - t, x_hat - x*, z_hat - z*, t_hat - t*, t* - t_capture of the newest image used)
    # per frame with a prediction
    pred_errors: list[tuple[float, float, float, float, float]] = field(default_factory=list)
    # (t, x_ball, y_ball, z_ball) estimated positions (for the example plots)
    ball_track: list[tuple[float, float, float, float]] = field(default_factory=list)


@dataclass
class OracleResult:
    """The oracle's score of one track: ``reached`` / ``dx_m`` / ``dz_m`` by the best plan
    (``core.reach``), ``controller_*`` by the truth-fed controller; ``parked_hit``: the robot
    standing still at the park position would already be within the paddle square at t*
    (the do-nothing baseline)."""

    track_id: int
    reachable: bool
    reached: bool
    t_focus_s: float | None
    dx_m: float | None = None
    dz_m: float | None = None
    parked_hit: bool = False
    controller_reached: bool = False
    controller_dx_m: float | None = None
    controller_dz_m: float | None = None


# ----------------------------------------------------------------------- one track
class _Worker:
    """Per-process state reused across tracks: the camera renderer is expensive to build
    (ray tables, noise tiles); its per-frame randomness is re-seeded per track. Likewise
    the vision pipeline (its colour tables): reset to its initial state for every run."""

    def __init__(self, cfg: RigConfig) -> None:
        self.cfg = cfg
        self._renderer = None
        self._vision = None

    def vision(self):
        """The shared vision pipeline, reset (no traces, no focus) for the next run."""
        from core.vision.pipeline import VisionPipeline

        if self._vision is None:
            self._vision = VisionPipeline(self.cfg)
        self._vision.reset()
        return self._vision

    def renderer(self, seed: int):
        """The shared renderer: its scene (room, people, distractor places, noise tiles) is
        built once from a fixed seed — the same hall for every track in every process, so
        results do not depend on which process ran which track — and its per-frame
        randomness (noise offsets, occlusions, distractor appearances) follows ``seed``."""
        from core.sim.camera import CameraRenderer

        if self._renderer is None:
            self._renderer = CameraRenderer(self.cfg, seed=SCENE_SEED)
        self._renderer.seed = int(seed)
        return self._renderer

    def runtime(self, world: World, mode: Mode, seed: int, bounce_learning=None):
        from core.runtime import RigRuntime

        # no predicted path in the telemetry: it is drawn by the scene, never scored
        return RigRuntime(self.cfg, realtime=False, seed=seed, world=world, mode=mode,
                          renderer=self.renderer(seed), vision=self.vision(), path_samples=0,
                          bounce_learning=bounce_learning)


def _world_for(cfg: RigConfig, track) -> tuple[World, TrueCrossing | None, float]:
    w = World(cfg, gap_s=0.0)
    b = w.add_track(track, t_start_s=LEAD_IN_S)
    # run until just after the crossing (the score needs the paddle at t*; a recording may
    # stop right after it, the ball then simply leaves the scene)
    t_end = b.t_end_s if b.crossing is None else b.crossing.t_s + TAIL_S
    return w, b.crossing, max(t_end, LEAD_IN_S + 0.1)


def run_track(cfg: RigConfig, track, mode: Mode, seed: int = 0,
              worker: _Worker | None = None, bounce_learning=None) -> TrackResult:
    """Run one track through the full chain in ``mode`` and score it. ``bounce_learning``:
    the session's ``BounceLearning`` (the EKF starts from it and adds this shot's rebound);
    None: a fresh one (the shot alone)."""
    worker = worker or _Worker(cfg)
    mode = Mode(mode)
    world, cross, t_end = _world_for(cfg, track)
    tseed = track_seed(seed, track.track_id)
    res = TrackResult(track_id=int(track.track_id), mode=mode.value,
                      has_crossing=cross is not None,
                      reachable=cross is not None and in_workspace_xz(cross.x_m, cross.z_m,
                                                                      cfg.workspace))
    if cross is not None:
        res.t_cross_s, res.x_cross_m, res.z_cross_m = cross.t_s, cross.x_m, cross.z_m
    if mode is Mode.EKF:
        from core.predict.bounce_learning import BounceLearning, table_priors

        if bounce_learning is None:
            bounce_learning = BounceLearning()
        res.bounce_start = (*bounce_learning.estimate(table_priors(cfg)),
                            bounce_learning.n_rebounds)
    t0, c0 = time.perf_counter(), time.thread_time()
    rt = worker.runtime(world, mode, tseed, bounce_learning)
    rt.start()
    try:
        recs = rt.advance(t_end)
    finally:
        rt.stop()
    res.wall_s = time.perf_counter() - t0
    res.cpu_s = time.thread_time() - c0
    res.sim_s = t_end
    t_cap = None  # capture time of the newest image with a ball observation
    for r in recs:
        if isinstance(r, Telemetry):
            res.n_frames += 1
            res.n_faults += len(r.faults)
            if r.focus:
                res.n_focus += 1
                if res.first_focus_s is None:
                    res.first_focus_s = r.t_s
            if r.ball_xyz_robot is not None:
                res.ball_track.append((r.t_s, *r.ball_xyz_robot))
                t_cap = r.t_capture_s if r.t_capture_s is not None else r.t_s
            if r.impact is not None and cross is not None and r.t_s <= cross.t_s:
                res.pred_errors.append((cross.t_s - r.t_s, r.impact.x_m - cross.x_m,
                                        r.impact.z_m - cross.z_m, r.impact.t_s - cross.t_s,
                                        cross.t_s - (t_cap if t_cap is not None else r.t_s)))
        elif isinstance(r, HitEvent):
            res.hit = bool(r.hit)
            res.dx_m, res.dz_m = r.dx_m, r.dz_m
            res.hit_timing_error_s = r.hit_timing_error_s
    if cross is not None and res.dx_m is None:
        raise RuntimeError(f"track {track.track_id}: the crossing at {cross.t_s:.3f} s was "
                           f"not scored (simulated up to {t_end:.3f} s)")
    return res


def first_focus_time(cfg: RigConfig, track, seed: int = 0,
                     worker: _Worker | None = None) -> float | None:
    """Delivery time of the first focused frame with the robot parked (idle mode)."""
    worker = worker or _Worker(cfg)
    world, _cross, t_end = _world_for(cfg, track)
    rt = worker.runtime(world, Mode.IDLE, track_seed(seed, track.track_id))
    rt.start()
    try:
        period = cfg.camera.frame_period_s
        t = rt.clock.now()
        while t < t_end:
            t = min(t + period, t_end)
            for r in rt.advance(t):
                if isinstance(r, Telemetry) and r.focus:
                    return r.t_s
    finally:
        rt.stop()
    return None


def oracle_track(cfg: RigConfig, track, seed: int = 0,
                 worker: _Worker | None = None) -> OracleResult:
    """Could the robot reach the true impact, knowing it from the first focused image?"""
    _world, cross, _ = _world_for(cfg, track)
    reachable = cross is not None and in_workspace_xz(cross.x_m, cross.z_m, cfg.workspace)
    if cross is None:
        return OracleResult(int(track.track_id), False, False, None)
    t_focus = first_focus_time(cfg, track, seed, worker)
    parked = paddle_offset(cfg, cfg.workspace.park_xyz_m, cross.x_m, cross.z_m)[2]
    out = OracleResult(int(track.track_id), reachable, False, t_focus, parked_hit=parked)
    if t_focus is None or not reachable:
        return out
    from core.reach import best_plan

    plan = best_plan(cfg, cross.x_m, cross.z_m, cross.t_s, t_focus)
    if plan is not None:
        out.dx_m, out.dz_m, out.reached = paddle_offset(cfg, plan.paddle_xyz, cross.x_m,
                                                        cross.z_m)
    p = drive_to_known_impact(cfg, Impact(cross.x_m, cross.z_m, cross.t_s), t_focus)
    out.controller_dx_m, out.controller_dz_m, out.controller_reached = paddle_offset(
        cfg, p, cross.x_m, cross.z_m)
    return out


def drive_to_known_impact(cfg: RigConfig, impact: Impact, t_from_s: float) -> np.ndarray:
    """The paddle position at ``impact.t_s`` when the controller (prediction mode, with the
    safety limiter) is told the impact on every frame from ``t_from_s`` on (the loop's
    chances: t_from and every camera period after it) and drives the simulated robot
    directly, the robot and the limiter waiting at park at rest before (the truth-fed
    controller's run)."""
    from core.reach import frame_times
    from core.sim.robot import RobotModel

    model = RobotModel(cfg)
    lim = _limiter(cfg)
    lim.reset(np.asarray(cfg.workspace.park_xyz_m, dtype=np.float64),
              t_from_s - cfg.camera.frame_period_s)
    ctl = Controller(cfg, limiter=lim)
    ctl.set_mode(Mode.EKF)
    for t in frame_times(cfg, t_from_s, impact.t_s):
        t = float(t)
        model.advance(t)
        o = ctl.step(ControlInput(now_s=t, robot_xyz=model.feedback_xyz, impact=impact,
                                  ball_seen=True))
        model.command(o.setpoint_xyz, t)
    model.advance(impact.t_s)
    return model.paddle_at(impact.t_s)


def _limiter(cfg: RigConfig):
    from core.loop import _default_limiter

    return _default_limiter(cfg)


# --------------------------------------------------------------------- one core
#: (get, set) thread-count entry points of OpenBLAS builds (numpy's and scipy's wheels
#: each bring their own, with prefixed names).
# ------------------------------------------------------------------ many tracks
_W: _Worker | None = None
_ONE_CORE = None


#: Wall-clock limit per track and mode (s): a stage that never returns must not hang the
#: whole evaluation; the track is then reported as failed (``timed_out``).
TRACK_TIMEOUT_S = 120.0


class _TrackTimeout(BaseException):  # not swallowed by the loop's fault handling
    pass


def _guarded(cfg: RigConfig, track, mode: str, seed: int, worker: _Worker,
             bounce_learning=None):
    """Run one task under a wall-clock alarm (main thread of this process only)."""
    import signal
    import threading

    use_alarm = threading.current_thread() is threading.main_thread()

    def on_alarm(_sig, _frm):
        raise _TrackTimeout

    if use_alarm:
        prev = signal.signal(signal.SIGALRM, on_alarm)
        signal.setitimer(signal.ITIMER_REAL, TRACK_TIMEOUT_S)
    try:
        if mode == "oracle":
            return oracle_track(cfg, track, seed, worker)
        return run_track(cfg, track, Mode(mode), seed, worker, bounce_learning)
    except (_TrackTimeout, Exception) as err:
        why = (f"exceeded {TRACK_TIMEOUT_S:.0f} s of wall time" if isinstance(err, _TrackTimeout)
               else f"{type(err).__name__}: {err}")
        print(f"\neval: track {track.track_id} ({mode}) {why}: reported as failed",
              file=sys.stderr)
        if mode == "oracle":
            return OracleResult(int(track.track_id), False, False, None)
        c = track.crossing()
        reach = c is not None and in_workspace_xz(c.x_m, c.z_m, cfg.workspace)
        return TrackResult(int(track.track_id), mode, c is not None, reach, timed_out=True,
                           n_faults=1)
    finally:
        if use_alarm:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, prev)


def _session(cfg: RigConfig, tracks: Sequence, mode: str, seed: int, worker: _Worker
             ) -> list[tuple[str, int, object]]:
    """One session: its tracks in order in one mode, the table's learning carried along."""
    from core.predict.bounce_learning import BounceLearning

    learning = BounceLearning()
    return [(mode, tr.track_id, _guarded(cfg, tr, mode, seed, worker, learning))
            for tr in tracks]


def play_session(cfg: RigConfig, tracks: Sequence, seed: int = 0):
    """Play ``tracks`` one after another in ekf mode through the full chain (rendered
    images, vision, the EKF, the controller, the simulated robot over CAN) and return the
    session's ``BounceLearning``: the table's rebounds the EKF watched (the simulated rig's
    table-bounce calibration)."""
    from core.predict.bounce_learning import BounceLearning

    learning, worker = BounceLearning(), _Worker(cfg)
    for tr in tracks:
        run_track(cfg, tr, Mode.EKF, seed, worker, bounce_learning=learning)
    return learning


def sessions(tracks: Sequence, session_shots: int) -> list[list]:
    """The file's tracks cut into consecutive sessions of ``session_shots`` (the last one
    shorter), in file order."""
    if session_shots < 1:
        raise ValueError(f"session_shots must be >= 1 shot, got {session_shots}")
    tracks = list(tracks)
    return [tracks[i:i + session_shots] for i in range(0, len(tracks), session_shots)]


def _job(args) -> list[tuple[str, int, object]]:
    global _W
    cfg, block, mode, seed = args
    if _W is None or _W.cfg is not cfg:
        _W = _Worker(cfg)
    return _session(cfg, block, mode, seed, _W)


def _init_worker(cfg: RigConfig) -> None:
    global _W, _ONE_CORE
    _ONE_CORE = one_core()  # a pool process: one core for as long as it lives
    _ONE_CORE.__enter__()
    _W = _Worker(cfg)


def _job_pool(args) -> list[tuple[str, int, object]]:
    _cfg, block, mode, seed = args
    return _session(_W.cfg, block, mode, seed, _W)


@dataclass
class EvalReport:
    modes: list[str]
    results: dict[str, list[TrackResult]]
    oracle: list[OracleResult]
    wall_s: float
    jobs: int
    session_shots: int = SESSION_SHOTS


def check_rig(cfg: RigConfig) -> None:
    """Build the chain every track runs on once, up front (and let it go): a configuration
    it cannot run on (a missing classifier file, a bad DBC file, an unknown CAN interface,
    a camera source other than the simulator's) raises its own error here, before the run,
    instead of every track being reported as failed. The worker it builds is this
    process's (``_job`` runs on it with ``jobs`` 1: the renderer is not built twice)."""
    global _W
    if _W is None or _W.cfg is not cfg:
        _W = _Worker(cfg)
    rt = _W.runtime(World(cfg, gap_s=0.0), Mode.EKF, 0)
    rt.start()
    rt.stop()


def evaluate(cfg: RigConfig, tracks: Sequence, modes: Sequence[Mode | str], seed: int = 0,
             jobs: int = 1, progress: Callable[[int, int, str], None] | None = None,
             session_shots: int = SESSION_SHOTS) -> EvalReport:
    """Every track through every mode, plus the oracle; deterministic for a seed (each
    track's randomness comes from (seed, track_id) alone, what it starts from from the
    shots before it in its session; whatever ``jobs`` is)."""
    check_rig(cfg)
    mode_names = [Mode(m).value for m in modes]
    blocks = sessions(tracks, session_shots)
    # the oracle learns nothing: one track per task balances the processes best
    tasks = [(cfg, [tr], "oracle", seed) for tr in tracks]
    tasks += [(cfg, b, m, seed) for m in mode_names for b in blocks]
    n_runs = len(tracks) * (1 + len(mode_names))
    results: dict[str, dict[int, TrackResult]] = {m: {} for m in mode_names}
    oracle: dict[int, OracleResult] = {}
    t0 = time.perf_counter()
    done = 0

    def collect(items) -> None:
        nonlocal done
        for mode, tid, r in items:
            if mode == "oracle":
                oracle[tid] = r
            else:
                results[mode][tid] = r
            done += 1
        if progress is not None and items:
            progress(done, n_runs, items[-1][0])

    if jobs <= 1:
        with one_core():
            for t in tasks:
                collect(_job(t))
    else:
        import multiprocessing as mp

        light = [(None, tr, m, s) for (_c, tr, m, s) in tasks]
        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"),
                                 initializer=_init_worker, initargs=(cfg,)) as ex:
            for items in ex.map(_job_pool, light):
                collect(items)
    order = [int(tr.track_id) for tr in tracks]
    return EvalReport(modes=mode_names,
                      results={m: [results[m][i] for i in order] for m in mode_names},
                      oracle=[oracle[i] for i in order],
                      wall_s=time.perf_counter() - t0, jobs=int(jobs),
                      session_shots=int(session_shots))


# ---------------------------------------------------------------------- summary
def _median(a) -> float | None:
    a = [x for x in a if x is not None]
    return float(np.median(a)) if a else None


def prediction_error_at(res: TrackResult, horizon_s: float = PRED_HORIZON_S,
                        from_capture: bool = False) -> float | None:
    """|(dx, dz)| of the newest prediction made at least ``horizon_s`` before impact: in loop
    time (what the product has then), or with ``from_capture`` counted from the capture of
    the newest image it used (the camera latency excluded: the prediction exists only
    that latency later)."""
    k = 4 if from_capture else 0
    cands = [e for e in res.pred_errors if e[k] >= horizon_s]
    if not cands:
        return None
    e = min(cands, key=lambda e: e[k])
    return float(math.hypot(e[1], e[2]))


def summarize(rep: EvalReport) -> dict:
    """Per-mode figures + the oracle, as a JSON-able dict."""
    reach_ids = {o.track_id for o in rep.oracle if o.reachable}
    n_reach = len(reach_ids)
    n_or = sum(o.reached for o in rep.oracle if o.reachable)
    oracle_rate = n_or / n_reach if n_reach else 0.0
    out = {"tracks": len(rep.oracle), "reachable": n_reach,
           "unreachable": sum(1 for o in rep.oracle if not o.reachable),
           "oracle": {"hits": n_or, "rate": oracle_rate,
                      "ci95": wilson_interval(n_or, n_reach)},
           "oracle_controller": {
               "hits": (n_oc := sum(o.controller_reached for o in rep.oracle if o.reachable)),
               "rate": n_oc / n_reach if n_reach else 0.0,
               "vs_oracle": n_oc / n_or if n_or else None},
           "parked": {"hits": (n_pk := sum(o.parked_hit for o in rep.oracle if o.reachable)),
                      "rate": n_pk / n_reach if n_reach else 0.0},
           "modes": {}, "wall_s": rep.wall_s, "jobs": rep.jobs,
           "session_shots": rep.session_shots}
    sim_total = wall_total = cpu_total = 0.0
    for m in rep.modes:
        rs = rep.results[m]
        rr = [r for r in rs if r.reachable]
        k = sum(r.hit for r in rr)
        rate = k / len(rr) if rr else 0.0
        tim = [r.hit_timing_error_s for r in rr if r.hit_timing_error_s is not None]
        pe = [prediction_error_at(r) for r in rr]
        pe = [p for p in pe if p is not None]
        pc = [prediction_error_at(r, from_capture=True) for r in rr]
        pc = [p for p in pc if p is not None]
        sim = sum(r.sim_s for r in rs)
        wall = sum(r.wall_s for r in rs)
        cpu = sum(r.cpu_s for r in rs)
        sim_total += sim
        wall_total += wall
        cpu_total += cpu
        out["modes"][m] = {
            "hits": k, "reachable": len(rr), "rate": rate,
            "ci95": wilson_interval(k, len(rr)),
            "vs_oracle": rate / oracle_rate if oracle_rate > 0 else None,
            "median_abs_dx_m": _median([abs(r.dx_m) for r in rr if r.dx_m is not None]),
            "median_abs_dz_m": _median([abs(r.dz_m) for r in rr if r.dz_m is not None]),
            "hit_commands": len(tim),
            "median_hit_timing_error_s": _median(tim),
            "p90_abs_hit_timing_error_s": (float(np.percentile(np.abs(tim), 90))
                                           if tim else None),
            "median_pred_error_200ms_m": _median(pe),
            "pred_error_200ms_n": len(pe),
            "median_pred_error_200ms_capture_m": _median(pc),
            "pred_error_200ms_capture_n": len(pc),
            "no_focus": sum(1 for r in rs if r.n_focus == 0),
            "timed_out": sum(1 for r in rs if r.timed_out),
            "faults": sum(r.n_faults for r in rs),
            "sim_s": sim, "wall_s": wall,
            "speed_x": sim / wall if wall > 0 else None,
            "cpu_s": cpu, "speed_cpu_x": sim / cpu if cpu > 0 else None,
            "wall_per_track_s": wall / len(rs) if rs else None,
        }
        learned = _bounce_learned(rs, rep.session_shots)
        if learned is not None:
            out["modes"][m]["bounce_learned"] = learned
    out["speed_x"] = sim_total / wall_total if wall_total > 0 else None
    # the same against the CPU time of the thread that ran the chain (what a busy machine
    # disturbs less than wall time)
    out["speed_cpu_x"] = sim_total / cpu_total if cpu_total > 0 else None
    return out


def _bounce_learned(rs: Sequence[TrackResult], session_shots: int) -> dict | None:
    """What the sessions' last shots started from (the table's bounce learned over the
    shots before them): medians over the sessions, and the prior (the first shot's)."""
    starts = [r.bounce_start for r in rs]
    if not starts or any(b is None for b in starts):
        return None
    last = [b[-1] for b in sessions(starts, session_shots)]
    return {"sessions": len(last), "prior": list(starts[0][:2]),
            "restitution": float(np.median([b[0] for b in last])),
            "friction": float(np.median([b[1] for b in last])),
            "rebounds": float(np.median([b[2] for b in last]))}


def _fmt(v, fmt: str) -> str:
    """``format(v, fmt)``, or "-" for a figure that is missing (None)."""
    return format(v, fmt) if v is not None else "-"


def format_summary(s: dict) -> str:
    """The summary table the command prints."""
    f = _fmt
    lines = []
    o = s["oracle"]
    lines.append(f"tracks: {s['tracks']}  reachable: {s['reachable']}  "
                 f"unreachable (crossing outside the workspace): {s['unreachable']}")
    hdr = (f"{'mode':<10}{'hits':>9}{'rate':>7}  {'95% CI':<13}{'/oracle':>8}"
           f"{'|dx| med':>10}{'|dz| med':>10}{'t_hit-t* med':>14}{'err@200ms':>11}"
           f"{'sim/wall':>10}{'wall/track':>11}")
    lines.append(hdr)
    lines.append("-" * len(hdr))
    lo, hi = o["ci95"]
    lines.append(f"{'oracle':<10}{o['hits']:>4}/{s['reachable']:<4}{o['rate']:>7.3f}  "
                 f"[{lo:.3f},{hi:.3f}]")
    oc = s.get("oracle_controller")
    if oc is not None:
        lines.append(f"{'truth-ctl':<10}{oc['hits']:>4}/{s['reachable']:<4}{oc['rate']:>7.3f}"
                     f"  {'':<13}{f(oc['vs_oracle'], '.3f'):>8}  (the product's controller "
                     "told the true impact)")
    pk = s.get("parked")
    if pk is not None:
        lines.append(f"{'parked':<10}{pk['hits']:>4}/{s['reachable']:<4}{pk['rate']:>7.3f}  "
                     "(robot left at the park position: the do-nothing baseline)")

    for m, d in s["modes"].items():
        lo, hi = d["ci95"]
        lines.append(
            f"{m:<10}{d['hits']:>4}/{d['reachable']:<4}{d['rate']:>7.3f}  "
            f"[{lo:.3f},{hi:.3f}]{f(d['vs_oracle'], '.3f'):>8}"
            f"{f(d['median_abs_dx_m'], '.3f'):>10}{f(d['median_abs_dz_m'], '.3f'):>10}"
            f"{f(d['median_hit_timing_error_s'], '+.3f'):>14}"
            f"{f(d['median_pred_error_200ms_m'], '.3f'):>11}"
            f"{f(d['speed_x'], '.2f'):>9}x{f(d['wall_per_track_s'], '.3f'):>10}s")
    lines.append("err@200ms: median |impact error| of the prediction in force 200 ms before "
                 "impact (loop time, incl. the camera latency); counted from the capture of its "
                 "newest image instead: " + ", ".join(
                     f"{m} {f(d.get('median_pred_error_200ms_capture_m'), '.3f')} m"
                     for m, d in s["modes"].items()))
    for m, d in s["modes"].items():
        b = d.get("bounce_learned")
        if b is not None:
            lines.append(
                f"{m} table bounce learned in sessions of {s.get('session_shots')} shot(s) "
                f"(--session): the sessions' last shots started from e {b['restitution']:.3f}, "
                f"mu {b['friction']:.3f} (priors {b['prior'][0]:.2f}, {b['prior'][1]:.2f}; "
                f"median of {b['sessions']} sessions, {b['rebounds']:.0f} rebounds seen "
                "before it)")
    lines.append(f"wall time {s['wall_s']:.1f} s with {s['jobs']} job(s); "
                 f"simulated-to-wall speed per core {f(s['speed_x'], '.2f')}x "
                 f"(simulated-to-CPU {f(s.get('speed_cpu_x'), '.2f')}x)")
    lines.extend(format_targets(s))
    return "\n".join(lines)


def format_targets(s: dict) -> list[str]:
    """Issue #4's targets against this run's figures (met / not met)."""
    def verdict(ok: bool | None) -> str:
        return "-" if ok is None else ("met" if ok else "NOT met")

    out = []
    ekf = s["modes"].get("ekf")
    if ekf is not None:
        r = ekf["vs_oracle"]
        out.append(
            f"target: ekf >= {TARGET_EKF_VS_ORACLE_SIM:.2f} x oracle on simulated shots, "
            f">= {TARGET_EKF_VS_ORACLE_RECORDED:.2f} x on recorded tracks: {_fmt(r, '.3f')} x "
            f"({verdict(None if r is None else r >= TARGET_EKF_VS_ORACLE_SIM)} / "
            f"{verdict(None if r is None else r >= TARGET_EKF_VS_ORACLE_RECORDED)})")
        e, ec = ekf["median_pred_error_200ms_m"], ekf["median_pred_error_200ms_capture_m"]
        out.append(
            f"target: ekf err@200ms <= {TARGET_PRED_ERROR_200MS_M * 100:.0f} cm: "
            f"{_fmt(None if e is None else e * 100, '.1f')} cm in loop time "
            f"({verdict(None if e is None else e <= TARGET_PRED_ERROR_200MS_M)}), "
            f"{_fmt(None if ec is None else ec * 100, '.1f')} cm from capture "
            f"({verdict(None if ec is None else ec <= TARGET_PRED_ERROR_200MS_M)})")
    sp = s.get("speed_x")
    out.append(f"target: >= {TARGET_SPEED_X:.0f} x real time per core: {_fmt(sp, '.1f')} x "
               f"({verdict(None if sp is None else sp >= TARGET_SPEED_X)})")
    return out


def report_json(rep: EvalReport) -> dict:
    return {"summary": summarize(rep),
            "oracle": [asdict(o) for o in rep.oracle],
            "tracks": {m: [{k: v for k, v in asdict(r).items() if k != "ball_track"}
                           for r in rs] for m, rs in rep.results.items()}}


def progress_bar(stream=None) -> Callable[[int, int, str], None]:
    """A one-line progress bar on stderr."""
    stream = stream or sys.stderr
    t0 = time.perf_counter()
    tty = hasattr(stream, "isatty") and stream.isatty()

    def cb(done: int, total: int, mode: str) -> None:
        if not tty and done not in (total,) and done % max(1, total // 20):
            return
        w = 30
        n = int(w * done / max(total, 1))
        el = time.perf_counter() - t0
        eta = el / done * (total - done) if done else 0.0
        stream.write(f"\r[{'#' * n}{'.' * (w - n)}] {done}/{total} {mode:<8} "
                     f"{el:6.1f}s eta {eta:5.0f}s" + ("" if tty else "\n"))
        if done == total and tty:
            stream.write("\n")
        stream.flush()

    return cb


def cpu_count() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
        os.cpu_count() or 1)
