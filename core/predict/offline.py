"""Predictor-only evaluation on ball tracks, independent of the vision chain.

The true ball centre of a track is sampled at the camera rate (random phase per track), the
monocular measurement error is applied in the camera frame, and the observations go straight
into a predictor. The camera is eye-in-hand with the paddle parked at the origin, so the lens
sits at ``calibration.lens_offset_m`` and the camera-frame position is c = p - lens.

Noise model (``NoiseModel``): the pose is c = (u, lambda_p, -v) sqrt(pi) r / sqrt(m00), so
an error in the area m00 scales the whole camera-frame vector (sigma_Y / Y = 1/2 sigma_m00 /
m00 = rel_y, 1-2 %), and the centroid error (centroid_px) adds lateral noise
centroid_px * Y / lambda_p:

    c_meas = c (1 + eps),  eps ~ N(0, rel_y^2);  c_meas[x, z] += N(0, (centroid_px Y / lambda_p)^2)

with an occasional occlusion outlier (probability outlier_rate): part of the ball hidden ->
m00 too small -> c scaled by a factor in outlier_scale (> 1, the ball looks farther away).
Only samples inside the camera's field of view and at least min_range_m in front of the
lens are observed.

For every observation the prediction in force is scored against the track's true crossing:
time-to-impact tau = t* - (t_capture + latency_s), errors (x, z, t) of the predicted impact.
``error_at(records, tau)`` picks the latest prediction made at least tau before impact (the
setpoint the robot is driving to at that moment).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from core.config import RigConfig
from core.io.tracks import Track
from core.predict.base import Predictor, make_predictor
from core.predict.measurements import RayObservation, sigma_along_axis_m


@dataclass(frozen=True)
class NoiseModel:
    """Monocular measurement noise (see the module docstring)."""

    rel_y: float = 0.015
    centroid_px: float = 0.3
    floor_m: float = 0.003
    outlier_rate: float = 0.02
    outlier_scale: tuple[float, float] = (1.15, 1.6)

    def sigma_y(self, y_cam_m: float) -> float:
        return max(self.floor_m, self.rel_y * abs(y_cam_m))

    def apply(self, c: np.ndarray, rng: np.random.Generator,
              image_distance_px: float) -> tuple[np.ndarray, bool]:
        """Noisy camera-frame measurement of c, and whether it is an injected outlier."""
        y = max(abs(c[1]), 1e-6)
        out = c * (1.0 + rng.normal(0.0, self.sigma_y(y) / y))
        lat = self.centroid_px * y / image_distance_px
        out[0] += rng.normal(0.0, lat)
        out[2] += rng.normal(0.0, lat)
        bad = bool(rng.random() < self.outlier_rate)
        if bad:
            out = out * rng.uniform(*self.outlier_scale)
        return out, bad


NOISELESS = NoiseModel(rel_y=0.0, centroid_px=0.0, floor_m=0.0, outlier_rate=0.0)


@dataclass(frozen=True)
class PredictionRecord:
    """One scored prediction (s, m)."""

    time_to_impact_s: float
    error_x_m: float
    error_z_m: float
    error_t_s: float

    @property
    def error_xz_m(self) -> float:
        return math.hypot(self.error_x_m, self.error_z_m)


@dataclass
class TrackResult:
    track_id: int
    records: list[PredictionRecord]
    n_obs: int
    n_outliers_injected: int
    rejected: int
    update_s: list[float] = field(default_factory=list)  # CPU time per update()
    outliers_caught: int = 0  # injected outliers the predictor rejected
    good_rejected: int = 0  # clean observations it rejected


def _in_view(c: np.ndarray, cfg: RigConfig, min_range_m: float) -> bool:
    if c[1] < min_range_m:
        return False
    half_w = cfg.camera.width_px / 2 / cfg.calibration.image_distance_px
    half_h = cfg.camera.height_px / 2 / cfg.calibration.image_distance_px
    return abs(c[0] / c[1]) <= half_w and abs(c[2] / c[1]) <= half_h


def evaluate_on_track(track: Track, predictor: Predictor, cfg: RigConfig,
                      rate_hz: float | None = None, noise: NoiseModel = NoiseModel(),
                      seed: int = 0, latency_s: float = 0.0, min_range_m: float = 0.15,
                      field_of_view: bool = True,
                      obs_hook: Callable[[int, float, np.ndarray], np.ndarray] | None = None,
                      ) -> TrackResult:
    """Feed one track through ``predictor`` (reset first) and score every prediction.

    rate_hz: camera rate (default cfg.camera.rate_hz). field_of_view: only observe the ball
    inside the parked camera's view (False: everywhere in front of the lens; the real camera
    moves with the paddle, so the parked view is pessimistic for high balls).
    obs_hook(k, t_capture_s, xyz_robot) may alter the k-th observation (tests inject outliers
    with it). Tracks without a crossing give no records.
    """
    rate = float(rate_hz or cfg.camera.rate_hz)
    rng = np.random.default_rng([int(seed), int(track.track_id)])
    cross = track.crossing()
    predictor.reset()
    res = TrackResult(track.track_id, [], 0, 0, 0)
    if cross is None:
        return res
    lens = np.asarray(cfg.calibration.lens_offset_m, dtype=np.float64)
    t = float(track.t_s[0]) + rng.uniform(0.0, 1.0 / rate)
    k = 0
    while t <= track.t_s[-1]:
        p = track.position_at(t)
        c = p - lens
        if (_in_view(c, cfg, min_range_m) if field_of_view else c[1] >= min_range_m):
            c_meas, bad = noise.apply(c.copy(), rng, cfg.calibration.image_distance_px)
            xyz = c_meas + lens
            if obs_hook is not None:
                xyz = obs_hook(k, t, xyz)
            obs = RayObservation(t_capture_s=t, xyz_robot=xyz,
                                 sigma_m=sigma_along_axis_m(xyz[1] - lens[1], cfg),
                                 lens_xyz_robot=lens)
            rej0 = predictor.rejected
            t0 = time.process_time()  # CPU time: robust to other processes on the cores
            imp = predictor.update(obs)
            res.update_s.append(time.process_time() - t0)
            if predictor.rejected > rej0:
                res.outliers_caught += int(bad)
                res.good_rejected += int(not bad)
            res.n_obs += 1
            res.n_outliers_injected += int(bad)
            k += 1
            tau = cross.t_s - (t + latency_s)
            if imp is not None and tau > 0:
                res.records.append(PredictionRecord(tau, imp.x_m - cross.x_m,
                                                    imp.z_m - cross.z_m, imp.t_s - cross.t_s))
        t += 1.0 / rate
    res.rejected = predictor.rejected
    return res


def error_at(records: Sequence[PredictionRecord], tau_s: float) -> PredictionRecord | None:
    """The latest prediction made at least tau_s before impact (None if there is none)."""
    best = None
    for r in records:
        if r.time_to_impact_s >= tau_s and (best is None or
                                            r.time_to_impact_s < best.time_to_impact_s):
            best = r
    return best


@dataclass
class ModeSummary:
    mode: str
    n_tracks: int
    n_scored: int
    median_err_xz_m: float
    median_err_x_m: float
    median_err_z_m: float
    median_err_t_s: float
    p90_err_xz_m: float
    mean_update_us: float
    rejected: int
    outliers_injected: int
    outliers_caught: int = 0
    good_rejected: int = 0

    def line(self) -> str:
        return (f"{self.mode:7s} n={self.n_scored:3d}/{self.n_tracks:<3d} "
                f"median |e_xz| {100 * self.median_err_xz_m:6.2f} cm  "
                f"(x {100 * self.median_err_x_m:5.2f}, z {100 * self.median_err_z_m:5.2f} cm, "
                f"t {1000 * self.median_err_t_s:5.1f} ms)  p90 {100 * self.p90_err_xz_m:6.2f} cm"
                f"  update {self.mean_update_us:5.0f} us  outliers caught {self.outliers_caught}"
                f"/{self.outliers_injected}, clean rejected {self.good_rejected}")


def reachable(track: Track, cfg: RigConfig) -> bool:
    """The true crossing lies inside the workspace (X, Z), as ``pongbot eval`` counts it."""
    c = track.crossing()
    ws = cfg.workspace
    return c is not None and ws.x_min_m <= c.x_m <= ws.x_max_m and ws.z_min_m <= c.z_m <= ws.z_max_m


def compare(tracks: Sequence[Track], cfg: RigConfig, modes: Sequence[str] = ("kalman", "poly",
            "ekf"), tau_s: float = 0.2, noise: NoiseModel = NoiseModel(), seed: int = 0,
            rate_hz: float | None = None, latency_s: float = 0.0,
            reachable_only: bool = False, field_of_view: bool = True) -> dict[str, ModeSummary]:
    """Median impact-prediction error tau_s before impact, per predictor, same noise draws
    (reachable_only: only tracks whose true crossing lies inside the workspace)."""
    if reachable_only:
        tracks = [t for t in tracks if reachable(t, cfg)]
    out = {}
    for mode in modes:
        pred = make_predictor(mode, cfg)
        errs, ups, rej, inj, caught, good = [], [], 0, 0, 0, 0
        for tr in tracks:
            r = evaluate_on_track(tr, pred, cfg, rate_hz, noise, seed, latency_s,
                                  field_of_view=field_of_view)
            ups.extend(r.update_s)
            rej += r.rejected
            inj += r.n_outliers_injected
            caught += r.outliers_caught
            good += r.good_rejected
            e = error_at(r.records, tau_s)
            if e is not None:
                errs.append(e)
        xz = np.array([e.error_xz_m for e in errs]) if errs else np.array([np.nan])
        out[mode] = ModeSummary(
            mode, len(tracks), len(errs), float(np.median(xz)),
            float(np.median([abs(e.error_x_m) for e in errs])) if errs else math.nan,
            float(np.median([abs(e.error_z_m) for e in errs])) if errs else math.nan,
            float(np.median([abs(e.error_t_s) for e in errs])) if errs else math.nan,
            float(np.percentile(xz, 90)), 1e6 * float(np.mean(ups)) if ups else math.nan,
            rej, inj, caught, good)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """python -m core.predict.offline [TRACKS.csv | --sim N] [--config rig.toml] ..."""
    import argparse

    from core.config import load_config
    from core.io.tracks import read_tracks

    ap = argparse.ArgumentParser(prog="python -m core.predict.offline",
                                 description="Predictor-only impact-prediction errors.")
    ap.add_argument("tracks", nargs="?", help="track CSV (SPEC section 9)")
    ap.add_argument("--sim", type=int, default=0, help="use N launcher tracks instead")
    ap.add_argument("--config", default=None)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--tau", type=float, default=0.2)
    ap.add_argument("--outlier-rate", type=float, default=0.02)
    ap.add_argument("--rel-y", type=float, default=0.015)
    ap.add_argument("--centroid-px", type=float, default=0.3)
    ap.add_argument("--no-fov", action="store_true",
                    help="observe the ball everywhere in front of the lens (no parked view)")
    ap.add_argument("--all", action="store_true",
                    help="score every track, not only those crossing inside the workspace")
    ap.add_argument("--latency", type=float, default=0.0,
                    help="count time-to-impact from delivery: capture + this (s); the "
                         "seed-faithful camera delivers 0.135 s after capture")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    if args.sim:
        from core.sim.launcher import Launcher
        tracks = Launcher(cfg, args.seed).tracks(args.sim)
        src = f"{args.sim} launcher tracks (seed {args.seed})"
    elif args.tracks:
        tracks = read_tracks(args.tracks)
        src = args.tracks
    else:
        ap.error("give a track file or --sim N")
    noise = NoiseModel(rel_y=args.rel_y, centroid_px=args.centroid_px,
                       outlier_rate=args.outlier_rate)
    print(f"{src}: {cfg.name}, camera {cfg.camera.rate_hz:g} Hz, noise rel_y {noise.rel_y}, "
          f"outliers {noise.outlier_rate}; prediction in force {args.tau * 1000:.0f} ms before "
          f"impact (delivery latency {args.latency * 1000:.0f} ms)")
    n_reach = sum(reachable(t, cfg) for t in tracks)
    print(f"{len(tracks)} tracks, {n_reach} crossing inside the workspace"
          + ("" if args.all else " (scored)"))
    for s in compare(tracks, cfg, tau_s=args.tau, noise=noise, seed=args.seed,
                     latency_s=args.latency, reachable_only=not args.all,
                     field_of_view=not args.no_fov).values():
        print("  " + s.line())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
