"""``pongbot bench predict [--quick]``: predictor cost per update and predictor-only accuracy.

Cost: every observation of ``n`` launcher tracks (seed 1; 300, --quick: 40) goes through each
predictor (``core.predict.offline``, the monocular noise model with occlusion outliers); the
CPU time of ``update()`` is collected (median, p99). Baseline, measured in the same run on
the same observations: three bare filterpy 2-state KalmanFilter predict + update calls (one
per axis), i.e. the cheapest filter that could stand in for a predictor. Printed: the
ratios predictor / baseline and predictor / camera frame period (the budget).

Accuracy: median |impact error| (x, z) of the prediction in force 200 ms before impact, per
predictor, over the tracks whose true crossing lies inside the workspace, on those launcher
tracks and on ``../shared/data/launcher_tracks.csv`` when
present (SPEC section 8 target for the drag/spin-aware estimator: <= 3 cm); and once more with
the time to impact counted from the image's delivery (camera.latency_s after capture), which is
how ``pongbot eval`` counts it.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from filterpy.kalman import KalmanFilter

from core.config import REPO_ROOT, RigConfig
from core.io.tracks import read_tracks
from core.predict.base import make_predictor
from core.predict.offline import NoiseModel, compare, evaluate_on_track
from core.sim.launcher import Launcher

RECORDED = REPO_ROOT.parent / "shared" / "data" / "launcher_tracks.csv"
MODES = ("kalman", "poly", "ekf")


def _baseline_us(n_obs: int, rate_hz: float) -> np.ndarray:
    """CPU time (us) of 3 x (predict + update) of a bare 2-state filterpy KalmanFilter."""
    dt = 1.0 / rate_hz
    kfs = []
    for _ in range(3):
        kf = KalmanFilter(dim_x=2, dim_z=1)
        kf.F = np.array([[1.0, dt], [0.0, 1.0]])
        kf.H = np.array([[1.0, 0.0]])
        kf.R *= 2.5e-3
        kf.Q = np.diag([2.5e-3, 0.25])
        kfs.append(kf)
    rng = np.random.default_rng(0)
    z = rng.normal(size=(n_obs, 3))
    out = np.empty(n_obs)
    for i in range(n_obs):
        t0 = time.process_time()
        for ax, kf in enumerate(kfs):
            kf.predict()
            kf.update(z[i, ax])
        out[i] = (time.process_time() - t0) * 1e6
    return out


def run(cfg: RigConfig, quick: bool) -> dict:
    n = 40 if quick else 300
    tracks = Launcher(cfg, 1).tracks(n)
    noise = NoiseModel()
    period_us = 1e6 / cfg.camera.rate_hz
    res: dict = {"n_tracks": n, "camera_period_us": period_us, "modes": {}}
    n_obs = 0
    costs = {}
    for mode in MODES:
        pred = make_predictor(mode, cfg)
        ups = []
        for tr in tracks:
            ups.extend(evaluate_on_track(tr, pred, cfg, noise=noise, seed=1).update_s)
        costs[mode] = np.array(ups) * 1e6
        n_obs = len(ups)
    base = _baseline_us(n_obs, cfg.camera.rate_hz)
    b_med = float(np.median(base))
    print(f"cost per update (CPU), {n} launcher tracks, {n_obs} observations; baseline "
          f"3 x filterpy KalmanFilter(2) predict+update: median {b_med:.0f} us")
    for mode, c in costs.items():
        med, p99 = float(np.median(c)), float(np.percentile(c, 99))
        res["modes"][mode] = {"median_us": med, "p99_us": p99, "ratio_baseline": med / b_med,
                              "ratio_period": med / period_us}
        print(f"  {mode:7s} median {med:6.0f} us  p99 {p99:6.0f} us  = {med / b_med:5.1f} x "
              f"baseline, {100 * med / period_us:5.2f} % of the {period_us / 1e3:.1f} ms "
              "frame period")
    print("impact error of the prediction in force 200 ms before impact (tracks crossing inside "
          "the workspace, as pongbot eval scores them):")
    for label, trs in [("launcher", tracks)] + (
            [("recorded", read_tracks(RECORDED))] if Path(RECORDED).is_file() else []):
        acc = compare(trs, cfg, MODES, tau_s=0.2, noise=noise, seed=1, reachable_only=True)
        res[label] = {m: {"median_err_xz_m": s.median_err_xz_m, "median_err_t_s":
                          s.median_err_t_s, "p90_err_xz_m": s.p90_err_xz_m, "n": s.n_scored}
                      for m, s in acc.items()}
        for s in acc.values():
            print(f"  {label:8s} {s.line()}")
    lat = cfg.camera.latency_s
    acc = compare(tracks, cfg, MODES, tau_s=0.2, noise=noise, seed=1, latency_s=lat,
                  reachable_only=True)
    res["launcher_delivered"] = {m: {"median_err_xz_m": s.median_err_xz_m, "n": s.n_scored}
                                 for m, s in acc.items()}
    print(f"the same, 200 ms before impact counted from delivery ({lat * 1000:.0f} ms after "
          "capture, as pongbot eval counts it):")
    for s in acc.values():
        print(f"  launcher {s.line()}")
    ekf = res["launcher"]["ekf"]["median_err_xz_m"]
    print(f"target: ekf median <= 3 cm on launcher tracks: {100 * ekf:.2f} cm "
          f"({'met' if ekf <= 0.03 else 'NOT met'})")
    return res
