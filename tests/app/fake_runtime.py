"""A test double of ``core.runtime.RigRuntime`` (tests only): the same contract, a ball on a
parabola instead of the real vision/predictor/robot chain. It exercises the process
plumbing (spawn, channels, shared-memory preview, restarts) without depending on the
real loop; the browser and soak tests use the real runtime."""

from __future__ import annotations

import os
import time

import numpy as np

from core.config import RigConfig, TracerConfig
from core.telemetry import (
    ApplyConfig,
    EStop,
    HitEvent,
    ImpactRec,
    LoopStatus,
    Mode,
    ResetFault,
    SetMode,
    SetTracer,
    Telemetry,
)


class FakeRuntime:
    def __init__(self, cfg: RigConfig, *, realtime: bool = True, seed: int = 0, clock=None):
        self.cfg = cfg
        self.realtime = realtime
        self.mode = Mode.IDLE
        self.estopped = False
        self.seq = 0
        self.balls = 0
        self.hits = 0
        self.t0 = time.monotonic()
        self.frame = np.zeros((cfg.camera.height_px, cfg.camera.width_px, 3), np.uint8)
        self.running = False

    def start(self) -> None:
        self.running = True
        if os.environ.get("FAKE_RUNTIME_CRASH_ON_START"):
            raise RuntimeError("configured to crash")
        down = os.environ.get("FAKE_RUNTIME_CRASH_WHILE_FILE")
        if down and os.path.exists(down):  # hardware that is not up, whatever the config
            raise OSError(19, "No such device", "can0")
        crash_wn = os.environ.get("FAKE_RUNTIME_CRASH_IF_WN_HZ")
        if crash_wn and self.cfg.robot.plant_wn_hz == float(crash_wn):
            raise RuntimeError(f"robot.plant_wn_hz = {crash_wn} refused by the test double")

    def stop(self) -> None:
        self.running = False
        self.mode = Mode.IDLE

    def handle(self, cmd) -> None:
        if isinstance(cmd, EStop):
            self.estopped = True
            self.mode = Mode.IDLE
        elif isinstance(cmd, ResetFault):
            time.sleep(float(os.environ.get("FAKE_RUNTIME_RESET_S", "0")))  # a slow robot
            self.estopped = False
        elif isinstance(cmd, SetMode):
            if self.estopped:
                raise ValueError("e-stop active: reset the fault first")
            self.mode = cmd.mode
        elif isinstance(cmd, SetTracer):
            self.cfg = self.cfg.model_copy(update={"tracer": TracerConfig(**cmd.tracer)})
        elif isinstance(cmd, ApplyConfig):
            new = RigConfig.model_validate(cmd.config)
            refuse_wn = os.environ.get("FAKE_RUNTIME_REFUSE_MODEL_WN_HZ")
            if refuse_wn and new.robot_model.plant_wn_hz == float(refuse_wn):
                raise ValueError(f"robot_model.plant_wn_hz = {refuse_wn} refused by the test "
                                 "double")
            self.cfg = new
        else:
            raise ValueError(f"unknown command {cmd!r}")

    def tick(self):
        self.seq += 1
        t = time.monotonic() - self.t0
        phase = (t % 1.0)
        y = 2.5 * (1 - phase)
        xyz = (0.2 * np.sin(t), y, 0.3 - 2.0 * (phase - 0.5) ** 2)
        recs = [Telemetry(seq=self.seq, t_s=t, mode=self.mode, focus=True, trace_id=int(t),
                          ball_px=(320.0, 240.0), ball_xyz_robot=xyz,
                          impact=ImpactRec(x_m=0.1, z_m=0.2, t_s=t + 0.3),
                          predicted_path=[xyz, (0.1, 0.0, 0.2)], robot_xyz=(0.0, 0.0, 0.2),
                          setpoint_xyz=(0.1, 0.0, 0.2), timings_ms={"vision": 1.0},
                          faults=["estop"] if self.estopped else [])]
        if self.seq % 25 == 0:
            self.balls += 1
            hit = self.balls % 3 != 0
            self.hits += hit
            recs.append(HitEvent(ball_id=self.balls, t_cross_s=t, hit=hit, dx_m=0.02,
                                 dz_m=0.01 if hit else 0.2, mode=self.mode))
        return recs

    def status(self) -> LoopStatus:
        return LoopStatus(t_s=time.monotonic() - self.t0, mode=self.mode, fps=50.0,
                          frames=self.seq, camera_state="ok", can_state="ok",
                          robot_status="estop" if self.estopped else "ok",
                          faults=["estop"] if self.estopped else [], balls=self.balls,
                          hits=self.hits)

    def preview(self):
        img = self.frame.copy()
        img[:, :, 1] = (self.seq * 5) % 255
        return img

    def raw_frame(self):
        return self.frame

    def run(self, stop, on_record, on_preview=None, preview_period_s: float = 0.1) -> None:
        """Like the real runtime: absolute deadlines, ``stop.is_set()``/``stop.wait()``."""
        period = self.cfg.camera.frame_period_s
        due = time.monotonic()
        last_preview = -1e9
        while not stop.is_set():
            for r in self.tick():
                on_record(r)
            if on_preview is not None and time.monotonic() - last_preview >= preview_period_s:
                last_preview = time.monotonic()
                on_preview(self.preview())
            due += period
            delay = due - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            if self.seq % 50 == 0:
                on_record(self.status())
