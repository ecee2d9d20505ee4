"""``pongbot bench render``: cost of rendering one camera frame, against a baseline.

Ours: ``CameraRenderer.render`` of a full 640x480 frame with every effect on (room, table,
people, an orange distractor, flicker, sensor noise, motion blur of a 10 m/s ball
approaching along a shot, the lens moving: the background is drawn afresh every frame);
and the same shot with the lens parked (the background's display list repeats, so the
cached image is reused and only ball, flicker and noise are rendered). Baseline, measured
in the same run: the cheapest conceivable frame — fill a 640x480 image, draw the ball with
``cv2.circle`` and add a precomputed noise tile. Printed: median / p99 wall-clock ms of all
three (and the mean thread CPU time, which a busy machine disturbs less), ours/baseline and
ours/frame-period (the renderer must stay well under the camera's frame period).
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from core.config import RigConfig
from core.sim.camera import CameraRenderer


def _stats(ts: list[float]) -> tuple[float, float]:
    a = np.asarray(ts) * 1e3
    return float(np.median(a)), float(np.percentile(a, 99))


def run(cfg: RigConfig, quick: bool = False) -> dict:
    # one OpenCV thread while measuring: thread CPU time then holds the whole cost, and a
    # busy 2-core machine does not make the frame wait for a worker thread
    prev_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return _run(cfg, quick)
    finally:
        cv2.setNumThreads(prev_threads)


def _run(cfg: RigConfig, quick: bool) -> dict:
    cfg = cfg.model_copy(deep=True)
    fx = cfg.sim.camera
    fx.distractor_rate = 1.0
    fx.motion_blur = True
    fx.noise_sigma = max(fx.noise_sigma, 3.0)
    fx.flicker_amplitude = max(fx.flicker_amplitude, 0.05)
    fx.render_background = True
    n = 60 if quick else 600
    ren = CameraRenderer(cfg, seed=1)
    h, w = cfg.camera.height_px, cfg.camera.width_px
    # a shot from the far end toward the paddle, the lens swaying a little
    ts = np.arange(n) * cfg.camera.frame_period_s
    frac = (ts % 0.35) / 0.35
    balls = np.stack([0.2 - 0.3 * frac, 3.2 - 2.9 * frac, 0.05 + 0.25 * np.sin(np.pi * frac)], 1)
    vel = np.array([-0.9, -10.0, 0.5])
    lens = np.stack([0.05 * np.sin(2 * np.pi * 7.5 * ts), np.zeros(n),
                     0.12 + 0.02 * np.cos(2 * np.pi * 1.5 * ts)], 1)
    lens_vel = np.zeros(3)
    for i in range(5):  # warm-up
        ren.render(balls[i], lens[i], ts[i], vel, lens_vel)
    ours, visible = [], 0
    c0 = time.thread_time()
    for i in range(n):
        t0 = time.perf_counter()
        _, truth = ren.render(balls[i], lens[i], ts[i], vel, lens_vel)
        ours.append(time.perf_counter() - t0)
        visible += truth.visible
    cmed = (time.thread_time() - c0) / n * 1e3
    parked = []
    for i in range(n):
        t0 = time.perf_counter()
        ren.render(balls[i], lens[0], ts[i], vel, lens_vel)
        parked.append(time.perf_counter() - t0)
    noise = np.random.default_rng(0).integers(0, 6, size=(h + 16, w + 16, 3), dtype=np.uint8)
    base = []
    c0 = time.thread_time()
    for i in range(n):
        t0 = time.perf_counter()
        img = np.empty((h, w, 3), np.uint8)
        img[:] = (160, 170, 175)
        cv2.circle(img, (320 + i % 50, 240), 12, (20, 110, 240), -1, cv2.LINE_AA)
        o = i % 16
        cv2.add(img, noise[o:o + h, o:o + w], dst=img)
        base.append(time.perf_counter() - t0)
    bcmed = (time.thread_time() - c0) / n * 1e3
    med, p99 = _stats(ours)
    pmed, pp99 = _stats(parked)
    bmed, bp99 = _stats(base)
    period_ms = cfg.camera.frame_period_s * 1e3
    res = {
        "frames": n,
        "ball_visible_frames": int(visible),
        "render_median_ms": med,
        "render_p99_ms": p99,
        "baseline_median_ms": bmed,
        "baseline_p99_ms": bp99,
        "ratio_median_vs_baseline": med / bmed if bmed > 0 else float("inf"),
        "ratio_median_vs_frame_period": med / period_ms,
        "ratio_p99_vs_frame_period": p99 / period_ms,
        "frame_period_ms": period_ms,
        "render_cpu_mean_ms": cmed,
        "render_parked_median_ms": pmed,
        "render_parked_p99_ms": pp99,
        "ratio_parked_median_vs_baseline": pmed / bmed if bmed > 0 else float("inf"),
        "baseline_cpu_mean_ms": bcmed,
    }
    print(f"render: {n} frames ({visible} with the ball in view), all effects on, "
          "1 OpenCV thread")
    print(f"  ours      median {med:6.2f} ms   p99 {p99:6.2f} ms")
    print(f"  parked    median {pmed:6.2f} ms   p99 {pp99:6.2f} ms   (lens still: background "
          "reused)")
    print(f"  baseline  median {bmed:6.2f} ms   p99 {bp99:6.2f} ms   (fill + circle + noise)")
    print(f"  mean thread CPU time per frame (less sensitive to a busy machine): "
          f"ours {cmed:.2f} ms, baseline {bcmed:.2f} ms")
    print(f"  ours/baseline {res['ratio_median_vs_baseline']:.1f}x (parked "
          f"{res['ratio_parked_median_vs_baseline']:.1f}x)   ours/frame period "
          f"({period_ms:.1f} ms): median {res['ratio_median_vs_frame_period']:.3f}, "
          f"p99 {res['ratio_p99_vs_frame_period']:.3f}")
    return res
