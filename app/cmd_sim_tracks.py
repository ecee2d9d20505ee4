"""``pongbot sim-tracks``: generate launcher shots and write them as a SPEC section 9 track
file, then print the spread of what was made (kinds, speeds, spins, bounce points, impact
crossings, the fraction of crossings inside the paddle workspace, wall time)."""

from __future__ import annotations

import argparse
import time
from collections import Counter
from pathlib import Path

import numpy as np

from app.arg_types import seed
from core.config import RigConfig, load_config
from core.io.atomic import check_writable
from core.io.tracks import Track, write_tracks
from core.sim.launcher import KIND_NAMES, Launcher, Shot, shot_track


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--n", type=int, default=100, help="number of tracks (default 100)")
    parser.add_argument("--seed", type=seed, default=None,
                        help="random seed (default: sim.seed from the config)")
    parser.add_argument("--out", required=True, help="output CSV file")


def summarize(cfg: RigConfig, shots: list[Shot], tracks: list[Track]) -> dict:
    """Spread statistics of a set of shots and their tracks."""
    speeds = np.array([s.speed_mps for s in shots])
    spins = np.array([float(np.linalg.norm(s.spin_rps)) for s in shots])
    bxy = np.array([s.trajectory.bounces[0].pos_m[:2] for s in shots
                    if s.trajectory is not None and s.trajectory.bounces]).reshape(-1, 2)
    cross = [tr.crossing() for tr in tracks]
    cxz = np.array([(c.x_m, c.z_m) for c in cross if c is not None]).reshape(-1, 2)
    ws = cfg.workspace
    inside = ((cxz[:, 0] >= ws.x_min_m) & (cxz[:, 0] <= ws.x_max_m)
              & (cxz[:, 1] >= ws.z_min_m) & (cxz[:, 1] <= ws.z_max_m))
    return {
        "count": len(shots),
        "kinds": dict(Counter(s.kind for s in shots)),
        "speed_mps": _mmm(speeds),
        "spin_rps": _mmm(spins),
        "bounce_x_m": _mmm(bxy[:, 0]),
        "bounce_y_m": _mmm(bxy[:, 1]),
        "cross_x_m": _mmm(cxz[:, 0]),
        "cross_z_m": _mmm(cxz[:, 1]),
        "crossings": len(cxz),
        "inside_workspace": float(inside.mean()) if len(cxz) else 0.0,
        "flight_s": _mmm(np.array([c.t_s for c in cross if c is not None])),
    }


def _mmm(a: np.ndarray) -> tuple[float, float, float]:
    if len(a) == 0:
        return (float("nan"),) * 3
    return float(a.min()), float(np.median(a)), float(a.max())


def run(args: argparse.Namespace) -> int:
    if args.n < 1:
        raise ValueError(f"--n must be >= 1, got {args.n}")
    cfg = load_config(args.config)
    seed = cfg.sim.seed if args.seed is None else args.seed
    out = Path(args.out)
    check_writable(out, "--out")
    t0 = time.perf_counter()
    launcher = Launcher(cfg, seed)
    shots = launcher.shots(args.n)
    tracks = [shot_track(i, launcher.trajectory(s)) for i, s in enumerate(shots)]
    write_tracks(out, tracks)
    wall = time.perf_counter() - t0
    s = summarize(cfg, shots, tracks)
    n_samples = sum(len(t) for t in tracks)
    print(f"wrote {len(tracks)} tracks ({n_samples} samples at "
          f"{cfg.sim.launcher.sample_rate_hz:g} Hz) to {out} in {wall:.2f} s wall "
          f"(seed {seed}; {launcher.candidates_tried} candidates drawn)")
    rej = ", ".join(f"{k} {v}" for k, v in sorted(launcher.rejected.items())) or "none"
    print(f"  rejected candidates: {rej}")
    print("  kinds: " + ", ".join(f"{k} {s['kinds'].get(k, 0)}" for k in KIND_NAMES))
    for key, label in (("speed_mps", "launch speed m/s"), ("spin_rps", "spin rev/s"),
                       ("bounce_x_m", "bounce x m"), ("bounce_y_m", "bounce y m"),
                       ("cross_x_m", "crossing x m"), ("cross_z_m", "crossing z m"),
                       ("flight_s", "launch->crossing s")):
        lo, med, hi = s[key]
        print(f"  {label:<20} min {lo:7.3f}  median {med:7.3f}  max {hi:7.3f}")
    # physics speed on one rally (the single-ball float path the live simulator uses)
    # (median of 5 runs: one run takes a few ms and a busy machine makes it noisy)
    walls = []
    for _ in range(5):
        t1 = time.perf_counter()
        rally = launcher.physics.simulate(shots[0].state0, 4.0, launcher.sample_dt_s)
        walls.append(time.perf_counter() - t1)
    sim_speed = rally.duration_s / max(float(np.median(walls)), 1e-9)
    print(f"  physics: {sim_speed:.0f} simulated s per wall s on one rally "
          f"({rally.duration_s:.2f} s flight, RK4 at {launcher.physics.dt_max * 1e3:g} ms, "
          "median of 5)")
    ws = cfg.workspace
    print(f"  crossings inside the workspace X [{ws.x_min_m:g}, {ws.x_max_m:g}], "
          f"Z [{ws.z_min_m:g}, {ws.z_max_m:g}]: {100 * s['inside_workspace']:.1f} % "
          f"of {s['crossings']}")
    return 0

