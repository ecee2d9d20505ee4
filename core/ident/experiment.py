"""The white-noise identification experiment (SPEC section 7, seed appendix C.1).

A ball is fixed in space in front of the camera. Per axis (X and Z, identified together
with independent noise sequences) a P controller keeps it in the middle of the image while
Box-Muller white noise is added to the controller output:

    e = m                   ball position relative to the lens, measured by the camera
    c = -m                  "camera position" relative to the ball (the seed's c)
    w = sigma sqrt(-2 ln U1) cos(2 pi U2)                           (seed eq. 49)
    z = C e + w             controller output with the noise, C = 0.25
    u = r + z               position setpoint: robot feedback + increment (the integrator
                            that gives H_tot its -1 slope)

Recorded once per camera period: w, z, u, r (robot feedback) and c, per axis. Then
(``analyse`` in ``core.ident.report``) S = S_wz/S_ww, H_tot = (1 - S)/(C S),
H_robot = S_wr/S_wu, H_camera = S_wc/S_wu.

The robot's clock. The robot latches setpoints on its own 14 ms cycle and reports its
position every 14 ms; the experiment runs on the 20 ms camera ticks. Sent once per tick and
read as the newest report (the seed's way), both are sampled with a phase that cycles
through 7 values (20 k mod 14 ms): a periodically time-varying delay, not an LTI system.
Its error (the setpoint step times the latch-wait deviation, ~10 % of the excitation's
power) is not explained by w, and at low frequencies the P loop suppresses w in z but not
this error (z ~ S w - e), so it caps every coherence (S: 0.55-0.65 below 0.2 Hz;
H_robot/H_camera ~0.9 everywhere, see tests/core/ident/test_experiment.py). Two
measures put the experiment on a common clock (``ExperimentSettings.robot_clock``):

* setpoints on the robot cycle: each tick's setpoint u_k is sent as a ramp from u_(k-1)
  (a causal first-order hold), one setpoint per robot cycle on a 14 ms grid of the
  experiment's clock. Every send then waits the same time for the robot's latch, so the
  robot's input is the ramp sampled on its own cycle: LTI up to aliasing. The ramp and the
  14 ms hold lag the seed's per-tick hold by T/2 + cycle/2 (``Recording.setpoint_lag_s``);
* the recorded r is the reported position at t - feedback_period, interpolated linearly
  between the two reports around it (``IdentRig.feedback_delayed``), instead of the newest
  report of varying age; it lags the newest report's mean age by feedback_period/2
  (``Recording.feedback_lag_s``).

The analysis removes both known lags (and the ramp's and hold's sinc magnitudes) from
H_robot and H_camera, so their delays compare with the seed's 35 / 170 ms.

The experiment is step driven: ``step()`` advances one camera period, so the same object
runs faster than real time on the simulator (``run()``, simulated time) and in real time
on a robot (the driver calls ``step()`` per delivered frame; ``progress`` for a progress
bar, ``stop()`` to end early with what was recorded). The rig behind it is an ``IdentRig``:
``SimIdentRig`` here renders frames and runs the product's vision + pose chain on them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Protocol

import numpy as np

from core.config import RigConfig

AXES = {"x": 0, "z": 2}


class IdentRig(Protocol):
    """What the experiment needs from a rig (simulated or real)."""

    def measure(self, t_s: float) -> np.ndarray | None:
        """Newest ball measurement (lens-relative xyz, m) delivered by ``t_s``, None if
        no new one arrived since the last call."""

    def feedback(self, t_s: float) -> np.ndarray:
        """Newest robot position report delivered by ``t_s`` (robot frame, m)."""

    def feedback_delayed(self, t_s: float, lag_s: float) -> np.ndarray:
        """The reported position at ``t_s - lag_s`` (lag_s >= the report period), linearly
        interpolated between the two reports around that instant."""

    def command(self, setpoint_xyz: np.ndarray, t_s: float) -> None:
        """Send a position setpoint at ``t_s`` (now or within the next camera period: a
        real-time rig sends it when its clock reaches ``t_s``)."""

    def advance(self, t_s: float) -> None:
        """Let the rig run until ``t_s`` (simulator: integrate; real robot: no-op)."""


@dataclass(frozen=True)
class ExperimentSettings:
    duration_s: float = 240.0
    rate_hz: float = 50.0
    p_gain: float = 0.25
    # the seed's noise is "amplitude 100" in its controller units, which it never relates to
    # metres; 2 cm (1 sigma) on the setpoint increment keeps the ball in view at 1 m and the
    # coherence above 0.9 over the band (tests/core/ident/test_experiment.py)
    noise_sigma_m: float = 0.02
    axes: tuple[str, ...] = ("x", "z")
    seed: int = 0
    settle_s: float = 2.0  # P loop only, not recorded
    gate_m: float = 0.05  # a measurement jumping further than this is an outlier (dropout)
    #: setpoints ramped onto the robot cycle and r aligned to a fixed report age (module
    #: docstring); False = the seed's way (one setpoint per tick, the newest report)
    robot_clock: bool = True

    def __post_init__(self) -> None:
        if not self.duration_s > 0 or not self.rate_hz > 0:
            raise ValueError("duration_s and rate_hz must be positive")
        if not 0 < self.p_gain < 2:
            raise ValueError(f"p_gain {self.p_gain} outside (0, 2)")
        if not self.noise_sigma_m > 0:
            raise ValueError("noise_sigma_m must be positive")
        bad = [a for a in self.axes if a not in AXES]
        if bad or not self.axes:
            raise ValueError(f"axes must be a non-empty subset of {sorted(AXES)}, got "
                             f"{self.axes}")


@dataclass
class Recording:
    """The recorded signals per axis (arrays of equal length, one sample per period)."""

    rate_hz: float
    p_gain: float
    t_s: list[float] = field(default_factory=list)
    signals: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    dropouts: int = 0
    outliers: int = 0
    clamped: int = 0
    #: samples whose setpoint the experiment's own rate / acceleration limiter changed (a
    #: live rig's: what the robot gets is what is recorded as u)
    limited: int = 0
    #: setpoints a live rig's link (its safety limiter) sent otherwise than asked: then u is
    #: not exactly what the robot got (the summary warns)
    link_changed: int = 0
    #: sample indices whose c holds the last good measurement (dropout or outlier)
    held: list[int] = field(default_factory=list)
    #: the experiment's own lags relative to the seed's design (module docstring): the
    #: setpoint ramp + robot-cycle hold (0 when off), the aligned r's extra report age
    setpoint_lag_s: float = 0.0
    feedback_lag_s: float = 0.0
    #: camera period T and robot cycle of the ramp (for the sinc corrections), 0 when off
    ramp_period_s: float = 0.0
    ramp_cycle_s: float = 0.0
    feedback_period_s: float = 0.0

    def arrays(self, axis: str) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.signals[axis].items()}

    def to_dict(self) -> dict:
        """JSON-able (the live identification sends it from the loop process)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Recording:
        """Back from ``to_dict``; ValueError naming what is wrong with a mangled one."""
        try:
            rec = cls(**d)
            n = len(rec.t_s)
            for axis, sig in rec.signals.items():
                if axis not in AXES or set(sig) != set("wzurc"):
                    raise ValueError(f"axis {axis!r} with signals {sorted(sig)}")
                bad = [k for k, v in sig.items() if len(v) != n]
                if bad:
                    raise ValueError(f"axis {axis}: signals {bad} are not {n} samples long")
                if not all(math.isfinite(x) for v in sig.values() for x in v):
                    raise ValueError(f"axis {axis}: a sample is not a finite number")
        except (TypeError, ValueError) as err:
            raise ValueError(f"identification recording refused: {err}") from None
        return rec

    def __len__(self) -> int:
        return len(self.t_s)


def box_muller(rng: np.random.Generator, sigma: float) -> float:
    """w = sigma sqrt(-2 ln U1) cos(2 pi U2), U1 in (0, 1], U2 in [0, 1)  (seed eq. 49)."""
    u1 = 1.0 - rng.random()
    u2 = rng.random()
    return sigma * math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


class WhiteNoiseExperiment:
    """Step-driven white-noise experiment (see module docstring)."""

    def __init__(self, rig: IdentRig, settings: ExperimentSettings, cfg: RigConfig,
                 t0_s: float = 0.0, limiter=None, t0_send_s: float | None = None) -> None:
        """``t0_s``: the first step (the camera's capture grid: a step reads the newest
        image delivered by then); ``t0_send_s``: the origin of the robot-cycle grid the
        setpoint ramp is sent on (default ``t0_s``). ``limiter``: a
        ``core.control.limits.SetpointLimiter`` the setpoints u go through on the camera
        grid before they are sent and recorded (a live rig: the link's own limiter then
        leaves them alone, and u is what the robot got); None: unlimited (the simulated rig
        drives its robot model directly)."""
        self.rig = rig
        self.st = settings
        self.cfg = cfg
        self.period_s = 1.0 / settings.rate_hz
        self.n_settle = round(settings.settle_s * settings.rate_hz)
        self.n_total = self.n_settle + round(settings.duration_s * settings.rate_hz)
        self.k = 0
        self.t0_s = t0_s
        self.t0_send_s = t0_s if t0_send_s is None else float(t0_send_s)
        self.stopped = False
        self._rngs = {a: np.random.default_rng([settings.seed, i])
                      for i, a in enumerate(settings.axes)}
        self._last_m: np.ndarray | None = None
        self._n_gated = 0
        self.home = np.asarray(rig.feedback(t0_s), dtype=np.float64).copy()
        ws = cfg.workspace
        self._lo = np.array([ws.x_min_m, ws.y_min_m, ws.z_min_m])
        self._hi = np.array([ws.x_max_m, ws.y_max_m, ws.z_max_m])
        self._limiter = limiter
        if limiter is not None:
            limiter.reset(self.home, t0_s)
        self.rec = Recording(rate_hz=settings.rate_hz, p_gain=settings.p_gain,
                             signals={a: {s: [] for s in "wzurc"} for a in settings.axes})
        self.cycle_s = cfg.robot.cycle_s
        self.feedback_period_s = cfg.robot.feedback_period_s
        self._u_prev: np.ndarray | None = None
        self._j_send = 0
        if settings.robot_clock:
            self.rec.setpoint_lag_s = self.period_s / 2 + self.cycle_s / 2
            self.rec.feedback_lag_s = self.feedback_period_s / 2
            self.rec.ramp_period_s = self.period_s
            self.rec.ramp_cycle_s = self.cycle_s
            self.rec.feedback_period_s = self.feedback_period_s

    @property
    def progress(self) -> float:
        """Fraction done, 0..1."""
        return min(1.0, self.k / self.n_total)

    @property
    def done(self) -> bool:
        return self.stopped or self.k >= self.n_total

    def stop(self) -> None:
        """End early; ``rec`` keeps what was recorded."""
        self.stopped = True

    def step(self) -> bool:
        """One camera period. Returns False once the experiment is done."""
        if self.done:
            return False
        t = self.t0_s + self.k * self.period_s
        self.rig.advance(t)
        m = self.rig.measure(t)
        recording = self.k >= self.n_settle
        gated = False
        if (m is not None and self._last_m is not None and self._n_gated < 5
                and float(np.max(np.abs(np.asarray(m) - self._last_m))) > self.st.gate_m):
            m = None  # outlier (a distractor, a partly hidden ball): hold the last value
            gated = True
            self._n_gated += 1
            if recording:
                self.rec.outliers += 1
                self.rec.held.append(len(self.rec))
        elif m is not None:
            self._n_gated = 0  # five in a row agree with each other, not the old value
        if m is None:
            if self._last_m is None:
                if recording:
                    raise RuntimeError("the ball is not in view: place it in front of the "
                                       "camera before starting the identification")
                m = np.zeros(3)  # nothing delivered yet (latency): hold position
            else:
                # no information this period: no correction (holding the stale error
                # would make the u = r + z integrator run away)
                m = np.zeros(3)
                if recording and not gated:  # (an outlier is counted as one, above)
                    self.rec.dropouts += 1
                    if not self.rec.held or self.rec.held[-1] != len(self.rec):
                        self.rec.held.append(len(self.rec))
        else:
            self._last_m = np.asarray(m, dtype=np.float64)
        m = np.asarray(m, dtype=np.float64)
        # the recorded camera signal holds the last good measurement over a dropout
        held = self._last_m if self._last_m is not None else np.zeros(3)
        r = np.asarray(self.rig.feedback(t), dtype=np.float64)
        u = self.home.copy()
        vals = {}
        for a in self.st.axes:
            i = AXES[a]
            w = box_muller(self._rngs[a], self.st.noise_sigma_m) if recording else 0.0
            e = float(m[i])
            z = self.st.p_gain * e + w
            u[i] = r[i] + z
            vals[a] = (w, z, r[i], -float(held[i]))
        uc = np.clip(u, self._lo, self._hi)
        if recording and not np.array_equal(uc, u):
            self.rec.clamped += 1
        if self._limiter is not None:
            ul = self._limiter.apply(uc, t)
            if recording and float(np.max(np.abs(ul - uc))) > 1e-6:
                self.rec.limited += 1
            uc = ul
        if self.st.robot_clock:
            self._send_ramp(uc, t)
            r_rec = np.asarray(self.rig.feedback_delayed(t, self.feedback_period_s),
                               dtype=np.float64)
            vals = {a: (w, z, float(r_rec[AXES[a]]), c) for a, (w, z, _, c) in vals.items()}
        else:
            self.rig.command(uc, t)
        if recording:
            self.rec.t_s.append(t)
            for a, (w, z, ri, c) in vals.items():
                s = self.rec.signals[a]
                s["w"].append(w)
                s["z"].append(z)
                s["u"].append(float(uc[AXES[a]]))
                s["r"].append(float(ri))
                s["c"].append(c)
        self.k += 1
        return not self.done

    def _send_ramp(self, u: np.ndarray, t: float) -> None:
        """Send the causal first-order hold from the previous setpoint to ``u`` over the
        coming camera period, one setpoint per robot cycle at s_j = t0 + (j + 1/2) cycle:

            v(s_j) = u_prev + (u - u_prev) (s_j - t) / T,     t <= s_j < t + T
        """
        prev = self._u_prev if self._u_prev is not None else u
        while True:
            s_j = self.t0_send_s + (self._j_send + 0.5) * self.cycle_s
            if s_j >= t + self.period_s - 1e-9:
                break
            if s_j >= t - 1e-9:
                self.rig.command(prev + (u - prev) * ((s_j - t) / self.period_s), s_j)
            self._j_send += 1
        self._u_prev = u.copy()

    def run(self) -> Recording:
        """Run to the end as fast as the rig allows (simulator: on simulated time)."""
        while self.step():
            pass
        return self.rec


class SimIdentRig:
    """The simulated rig for identification: ``RobotModel`` + ``CameraRenderer`` + the
    product's vision and pose chain on every rendered frame (``core.ident.still_ball``).

    A frame is captured at each camera period k T (lens position at that instant) and
    delivered ``camera.latency_s`` later; the robot feedback is the newest periodic report
    (``robot.feedback_period_s``), as it arrives over CAN; ``measure(t)`` returns the
    newest measurement delivered by t.
    """

    def __init__(self, cfg: RigConfig, ball_xyz_robot: np.ndarray | None = None,
                 seed: int = 0) -> None:
        from core.ident.still_ball import StillBallMeter
        from core.sim.camera import CameraRenderer
        from core.sim.robot import RobotModel
        from core.vision.classify import HsvThreshold

        self.cfg = cfg
        self.robot = RobotModel(cfg)
        self.renderer = CameraRenderer(cfg, seed)
        self.meter = StillBallMeter(cfg, HsvThreshold(tuple(cfg.vision.hsv_lo),
                                                      tuple(cfg.vision.hsv_hi)))
        lens0 = self.robot.lens_xyz
        self.ball = (np.asarray(ball_xyz_robot, dtype=np.float64) if ball_xyz_robot is not None
                     else lens0 + np.array([0.0, 1.0, 0.0]))
        self.period_s = cfg.camera.frame_period_s
        self.latency_s = cfg.camera.latency_s
        self._next_capture_k = 0
        self._pending: list[tuple[float, np.ndarray | None]] = []  # (t_delivery, m)
        self.frames = 0

    def advance(self, t_s: float) -> None:
        # capture (render + process) every frame whose exposure time has been reached
        while self._next_capture_k * self.period_s <= t_s + 1e-9:
            tc = self._next_capture_k * self.period_s
            self.robot.advance(tc)
            img, _ = self.renderer.render(self.ball, self.robot.lens_at(tc), tc)
            self._pending.append((tc + self.latency_s, self.meter.measure(img, tc)))
            self.frames += 1
            self._next_capture_k += 1
        self.robot.advance(t_s)

    def measure(self, t_s: float) -> np.ndarray | None:
        newest = None
        while self._pending and self._pending[0][0] <= t_s + 1e-9:
            _, m = self._pending.pop(0)
            if m is not None:
                newest = m
        return newest

    def feedback(self, t_s: float) -> np.ndarray:
        # the newest report the robot has sent by t_s (one every feedback_period_s, as the
        # CAN feedback frames arrive), not the continuous internal value
        fp = self.cfg.robot.feedback_period_s
        return self.robot.feedback_at(math.floor(t_s / fp + 1e-9) * fp)

    def feedback_delayed(self, t_s: float, lag_s: float) -> np.ndarray:
        return _interpolated_report(self.robot, self.cfg.robot.feedback_period_s, t_s, lag_s)

    def command(self, setpoint_xyz: np.ndarray, t_s: float) -> None:
        self.robot.command(setpoint_xyz, t_s)


def _interpolated_report(robot, period_s: float, t_s: float, lag_s: float) -> np.ndarray:
    """The robot's periodic reports (one every ``period_s``, values ``robot.feedback_at``)
    linearly interpolated at t - lag: r = r_0 + (r_1 - r_0) (t - lag - t_0) / period."""
    if lag_s < period_s - 1e-12:
        raise ValueError(f"lag {lag_s} s is shorter than the report period {period_s} s")
    tt = max(t_s - lag_s, robot.t0_s)
    t0 = math.floor((tt - robot.t0_s) / period_s + 1e-9) * period_s + robot.t0_s
    a = (tt - t0) / period_s
    r0 = robot.feedback_at(t0)
    return r0 if a <= 1e-12 else r0 + (robot.feedback_at(t0 + period_s) - r0) * a


def run_simulated(cfg: RigConfig, settings: ExperimentSettings,
                  ball_distance_m: float = 1.0) -> tuple[Recording, SimIdentRig]:
    """The whole experiment on the simulator (faster than real time): the ball hangs
    ``ball_distance_m`` in front of the lens at the robot's start position."""
    rig = SimIdentRig(cfg, seed=settings.seed)
    rig.ball = rig.robot.lens_xyz + np.array([0.0, ball_distance_m, 0.0])
    exp = WhiteNoiseExperiment(rig, settings, cfg)
    return exp.run(), rig
