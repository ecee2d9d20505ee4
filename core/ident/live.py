"""The white-noise identification on a running rig: the loop's own camera and robot link.

``core.ident.experiment.WhiteNoiseExperiment`` is step driven; here its ``IdentRig`` is the
running ``core.runtime.RigRuntime`` (a real camera and a real robot, or the simulated rig
through the same camera and CAN code), on the runtime's clock:

* ``measure(t)``: the still ball (``core.ident.still_ball``) in the newest image delivered
  by t (each image is measured when the runtime takes it, stamped with its delivery time);
* ``feedback(t)`` / ``feedback_delayed(t, lag)``: the robot's position reports as they came
  over CAN (stamped with their publication time on our clock), the newest by t /
  interpolated linearly at t - lag between the two reports around it:
  r = r_0 + (r_1 - r_0) (t - lag - t_0) / (t_1 - t_0);
* ``command(xyz, t)``: queued and sent by the runtime's tick once its clock reaches t,
  stamped t (the robot latches it on its cycle: the link's limiter then sees the 14 ms
  steps of the ramp, not the tick's jitter), through the link and its limiter like every
  setpoint. The experiment's setpoints go
  through the workspace's own limits first (``experiment_limiter``): the safety limiter
  would otherwise reshape most of them (at 2 cm of noise it changed 87 % of the sends by up
  to 15 cm), and the recorded u would not be what the robot got.

Two grids, as in the simulated experiment: the steps run on the camera's capture grid
(t_k = a capture time + k T: a step reads the newest image delivered by then, captured
ceil(latency / T) periods earlier, the quantisation the simulated experiment and the seed's
"7 camera intervals" have), the setpoint ramp's sends on the robot's report grid (the newest
report's stamp + (j + 1/2) cycle: half a cycle after the reports, the phase the analysis
assumes, ``Recording.setpoint_lag_s``). A real robot that latches at another phase of its
report cycle shifts H_robot's and H_camera's delays alike by up to +-cycle/2 (their
difference, the camera-robot delay, not).

``LiveIdentification.tick(now, frames, state)`` runs every experiment step due by ``now``
and returns the setpoints due; the runtime calls it instead of the loop's step while an
identification runs. It fails (and says why) when the ball is not in view; the runtime ends
it on a robot fault (it brakes and holds: the rest of the recording would not be what it
did; a host stall longer than the robot's setpoint watchdog is one way), an e-stop, a
camera dropout or lost robot feedback (``core.live_experiment``).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from core.config import RigConfig
from core.control.limits import SetpointLimiter
from core.frames import Frame, RobotState
from core.ident.experiment import ExperimentSettings, Recording, WhiteNoiseExperiment
from core.ident.still_ball import StillBallMeter
from core.live_experiment import LiveExperiment

#: robot reports kept for ``feedback_delayed`` (a second and a half at 14 ms)
REPORTS_KEPT = 128



class LiveIdentRig:
    """``IdentRig`` over the frames and robot reports a runtime hands it (module docstring)."""

    def __init__(self, cfg: RigConfig, classifier) -> None:
        self.cfg = cfg
        self.meter = StillBallMeter(cfg, classifier)
        self._delivered: deque[tuple[float, np.ndarray | None]] = deque()
        self._reports: deque[tuple[float, np.ndarray]] = deque(maxlen=REPORTS_KEPT)
        self._commands: deque[tuple[float, np.ndarray]] = deque()
        self.frames = 0
        self.measured = 0
        self.last_measurement: np.ndarray | None = None  # lens-relative, camera frame

    # ---------------------------------------------------------------- fed by the runtime
    def on_frame(self, frame: Frame, now_s: float, expect_xyz_camera: np.ndarray | None = None,
                 gate_m: float | None = None) -> np.ndarray | None:
        m = self.meter.measure(frame.image, frame.t_capture_s, expect_xyz_camera, gate_m)
        t_d = frame.t_delivered_s if frame.t_delivered_s is not None else now_s
        self._delivered.append((float(t_d), m))
        self.frames += 1
        if m is not None:
            self.measured += 1
            self.last_measurement = m
        return m

    def on_state(self, state: RobotState | None) -> None:
        if state is None:
            return
        if self._reports and state.t_s <= self._reports[-1][0]:
            return  # the same report again (ticks come faster than reports)
        self._reports.append((float(state.t_s), np.asarray(state.xyz_robot, dtype=np.float64)))

    def has_feedback(self) -> bool:
        return bool(self._reports)

    def newest_report_s(self) -> float:
        return self._reports[-1][0]

    def due_commands(self, now_s: float) -> list[tuple[float, np.ndarray]]:
        """The queued setpoints due by ``now_s``: (the time they are for, xyz), oldest
        first."""
        out = []
        while self._commands and self._commands[0][0] <= now_s + 1e-9:
            out.append(self._commands.popleft())
        return out

    def next_command_s(self) -> float:
        return self._commands[0][0] if self._commands else math.inf

    # ------------------------------------------------------------------- IdentRig
    def measure(self, t_s: float) -> np.ndarray | None:
        newest = None
        while self._delivered and self._delivered[0][0] <= t_s + 1e-9:
            _, m = self._delivered.popleft()
            if m is not None:
                newest = m
        return newest

    def feedback(self, t_s: float) -> np.ndarray:
        if not self._reports:
            raise RuntimeError("no robot position feedback")
        best = self._reports[0][1]
        for t, xyz in self._reports:
            if t > t_s + 1e-9:
                break
            best = xyz
        return best.copy()

    def feedback_delayed(self, t_s: float, lag_s: float) -> np.ndarray:
        if not self._reports:
            raise RuntimeError("no robot position feedback")
        tt = t_s - lag_s
        prev = None
        for t, xyz in self._reports:
            if t >= tt:
                if prev is None or t <= tt + 1e-12:
                    return xyz.copy()
                t0, x0 = prev
                return x0 + (xyz - x0) * ((tt - t0) / (t - t0))
            prev = (t, xyz)
        return self._reports[-1][1].copy()  # no report after t - lag yet: the newest

    def command(self, setpoint_xyz: np.ndarray, t_s: float) -> None:
        self._commands.append((float(t_s), np.asarray(setpoint_xyz, dtype=np.float64).copy()))

    def advance(self, t_s: float) -> None:
        """A real-time rig runs by itself."""


def experiment_limiter(cfg: RigConfig, rate_hz: float) -> SetpointLimiter:
    """The workspace's limits on the camera grid, tight enough that the ramp sent on the
    robot cycle passes the link's limiter unchanged: a ramp's velocity changes only at its
    knots, by at most a T (T the camera period), which the link sees within one robot cycle,
    where it allows a_max cycle; so a_exp = 0.9 a_max min(1, cycle / T)."""
    ws = cfg.workspace
    scale = 0.9 * min(1.0, cfg.robot.cycle_s * rate_hz)
    return SetpointLimiter(ws.model_copy(update={"a_max_mps2": ws.a_max_mps2 * scale}))


class LiveIdentification(LiveExperiment):
    """One identification run on a runtime (module docstring). ``state``: running | done |
    stopped (ended early: the recording so far) | failed (``error`` says why)."""

    name = "identification"
    label = "identification"
    telemetry_mode = "identification"

    def __init__(self, cfg: RigConfig, settings: ExperimentSettings, classifier,
                 robot_state: RobotState | None, now_s: float,
                 last_capture_s: float | None) -> None:
        self.rig = LiveIdentRig(cfg, classifier)
        self.rig.on_state(robot_state)
        if not self.rig.has_feedback():
            raise ValueError("identification: no robot position feedback yet (is the robot "
                             "on the bus?)")
        if last_capture_s is None:
            raise ValueError("identification: no camera image yet")
        period = 1.0 / settings.rate_hz
        t0 = last_capture_s + math.ceil((now_s - last_capture_s) / period - 1e-9) * period
        cyc = cfg.robot.cycle_s
        t_r = self.rig.newest_report_s()
        t0_send = t_r + math.ceil((t0 - t_r) / cyc - 1e-9) * cyc
        self.settings = settings
        self.exp = WhiteNoiseExperiment(self.rig, settings, cfg, t0_s=t0, t0_send_s=t0_send,
                                        limiter=experiment_limiter(cfg, settings.rate_hz))
        super().__init__()

    @property
    def recording(self) -> Recording:
        return self.exp.rec

    @property
    def progress(self) -> float:
        return self.exp.progress

    @property
    def samples(self) -> int:
        return len(self.exp.rec)

    def result_dict(self) -> dict:
        return self.exp.rec.to_dict()

    def note_link_changed(self) -> None:
        """A send the link's limiter changed: u is not exactly what the robot got."""
        self.exp.rec.link_changed += 1

    def next_due_s(self) -> float:
        """When the next experiment step or queued setpoint is due (inf when none)."""
        t_step = (self.exp.t0_s + self.exp.k * self.exp.period_s if not self.exp.done
                  else math.inf)
        return min(t_step, self.rig.next_command_s())

    def tick(self, now_s: float, frames: list[Frame], robot_state: RobotState | None
             ) -> list[tuple[float, np.ndarray]]:
        """Take the frames and the report, run the steps due by ``now_s``; the setpoints
        due now, (the time they are for, xyz), oldest first."""
        for f in frames:
            self.rig.on_frame(f, now_s)
        self.rig.on_state(robot_state)
        if not self.running:
            return []
        try:
            while not self.exp.done and self.exp.t0_s + self.exp.k * self.exp.period_s \
                    <= now_s + 1e-9:
                self.exp.step()
        except RuntimeError as err:
            self.fail(str(err))
            return []
        due = self.rig.due_commands(now_s)
        if self.exp.done:
            self.state = "stopped" if self.exp.stopped else "done"
        return due

    def stop(self) -> None:
        """End early; the recording so far is the result."""
        if self.running:
            self.exp.stop()
        super().stop()

    def fail(self, why: str) -> None:
        if self.running:
            self.exp.stop()
        super().fail(why)

    @property
    def home_xyz(self) -> np.ndarray:
        """Where the robot was when the experiment started (it goes back there)."""
        return self.exp.home.copy()
