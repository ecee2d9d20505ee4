"""``pongbot bench loop``: per-stage timings of the visual-control loop and the software
share of frame -> CAN setpoint, against the 20 ms frame period and a baseline.

Ours: launcher shots rendered beforehand (rendering is not part of the loop: a real camera
delivers the image), then each frame goes through ``ControlLoop.step`` (vision, pose,
robot frame, predictor, controller) in EKF mode and its setpoint through
``RobotLink.send_setpoint`` (limiter, cantools encoding, virtual CAN bus) — the whole
software path from a delivered frame to the setpoint frame on the bus. Baseline, measured in
the same run on the same frames: the cheapest conceivable "find the orange ball" step,
``cv2.inRange`` on the full frame + ``cv2.moments`` (no tracer, no pose, no predictor, no
CAN). Printed: median / p95 / worst per stage, ours / baseline, and the share of the frame
period (frame -> CAN p95 / frame period).
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from core.config import RigConfig
from core.frames import Frame, RobotState
from core.loop import STAGES, ControlLoop
from core.sim.camera import CameraRenderer
from core.sim.launcher import Launcher
from core.sim.world import World
from core.telemetry import Mode


def _frames(cfg: RigConfig, n_shots: int) -> list[Frame]:
    world = World(cfg, gap_s=0.3)
    for tr in Launcher(cfg, 7).tracks(n_shots):
        world.add_track(tr)
    ren = CameraRenderer(cfg, seed=2)
    period, lat = cfg.camera.frame_period_s, cfg.camera.latency_s
    out = []
    k = 0
    while k * period < world.balls[-1].t_end_s:
        tc = k * period
        st = world.ball_at(tc)
        img, _ = ren.render(None if st is None else st[0], world.lens_at(tc), tc,
                            None if st is None else st[1], np.zeros(3))
        out.append(Frame(img, tc, k, tc + lat))
        k += 1
    return out


def _pct(a: list[float]) -> dict:
    x = np.asarray(a, dtype=np.float64)
    return {"median_ms": float(np.median(x)), "p95_ms": float(np.percentile(x, 95)),
            "worst_ms": float(x.max())}


def run(cfg: RigConfig, quick: bool = False) -> dict:
    import can

    from core.io.can_link import RobotLink

    frames = _frames(cfg, 2 if quick else 8)
    park = np.asarray(cfg.workspace.park_xyz_m)
    bus_tx = can.Bus(interface="virtual", channel="bench-loop", receive_own_messages=False)
    bus_rx = can.Bus(interface="virtual", channel="bench-loop")
    link = RobotLink(cfg, bus=bus_tx, threaded=False).connect()
    loop = ControlLoop(cfg, mode=Mode.EKF)
    stages: dict[str, list[float]] = {s: [] for s in (*STAGES, "send", "frame_to_can")}
    focus = 0
    try:
        for f in frames:
            td = f.t_delivered_s
            t0 = time.perf_counter()
            out = loop.step(f, RobotState(t_s=td, xyz_robot=park), td)
            t1 = time.perf_counter()
            link.send_setpoint(out.setpoint)
            t2 = time.perf_counter()
            for s in STAGES:
                stages[s].append(out.telemetry.timings_ms[s])
            stages["send"].append((t2 - t1) * 1e3)
            stages["frame_to_can"].append((t2 - t0) * 1e3)
            focus += out.telemetry.focus
            while bus_rx.recv(timeout=0.0) is not None:
                pass
        base = []
        lo, hi = np.array([0, 60, 150], np.uint8), np.array([90, 200, 255], np.uint8)
        for f in frames:
            t0 = time.perf_counter()
            m = cv2.inRange(f.image, lo, hi)
            cv2.moments(m, binaryImage=True)
            base.append((time.perf_counter() - t0) * 1e3)
    finally:
        link.disconnect()
        bus_tx.shutdown()
        bus_rx.shutdown()
    period_ms = cfg.camera.frame_period_s * 1e3
    res = {s: _pct(v) for s, v in stages.items()}
    res["baseline_inrange_moments"] = _pct(base)
    f2c = res["frame_to_can"]
    b = res["baseline_inrange_moments"]
    res["frames"] = len(frames)
    res["focused_frames"] = focus
    res["frame_period_ms"] = period_ms
    res["ratio_ours_vs_baseline_median"] = f2c["median_ms"] / b["median_ms"]
    res["share_of_frame_period_p95"] = f2c["p95_ms"] / period_ms
    res["share_of_frame_period_median"] = f2c["median_ms"] / period_ms
    print(f"{len(frames)} frames ({focus} with the ball in focus), EKF mode, frame period "
          f"{period_ms:.1f} ms")
    print(f"{'stage':<26}{'median':>9}{'p95':>9}{'worst':>9}  ms")
    for k in (*STAGES, "send", "frame_to_can", "baseline_inrange_moments"):
        d = res[k]
        print(f"{k:<26}{d['median_ms']:>9.3f}{d['p95_ms']:>9.3f}{d['worst_ms']:>9.3f}")
    print(f"frame -> CAN: median {f2c['median_ms']:.2f} ms = "
          f"{res['ratio_ours_vs_baseline_median']:.1f}x the inRange+moments baseline; "
          f"p95 {f2c['p95_ms']:.2f} ms = {100 * res['share_of_frame_period_p95']:.1f} % of the "
          f"{period_ms:.0f} ms frame period")
    return res
