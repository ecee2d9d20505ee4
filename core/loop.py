"""The visual-control loop as a pure step function over (frame, robot state, clock).

One ``ControlLoop.step(frame, robot, now_s)`` per delivered camera frame (or with
``frame=None`` when only the robot state moved on):

    frame --vision--> focus features --pose--> ball rel. lens (camera frame)
          --robot frame--> ball in the robot frame (lens position at capture time:
                           from the robot's reports, or, with ``[reference]``, from the
                           fixed markers in the same image, ``core.pose.reference``)
          --predict--> impact (x, z, t) --control--> setpoint (+ hit command)

The same code runs in real time for the booth and on simulated time for tests and the
evaluation: nothing here reads a clock, sleeps, or touches a device. Each stage is timed
(``timings_ms`` in the telemetry: vision, pose, predict, control, total). Garbage in (a
frame of the wrong shape or type, a stale frame, an exception in a stage) never raises:
the step reports a fault string in the telemetry and keeps the previous good state.

Mode switches and tracer updates are queued and take effect at the start of the next step
(that is, on the next frame). A new ball is declared (predictor reset, hit re-armed) when
the ball was not observed for ``new_ball_gap_s``, when the previous predicted impact is
more than ``return_after_s`` in the past, or when the ball jumps back up the table by more
than ``new_ball_jump_m`` (the next launcher shot) in ``JUMP_CONFIRM`` observations in a row
(one such observation is an outlier as often: an occluded ball measured too far).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from core.config import RigConfig, TracerConfig
from core.control.controller import ControlInput, Controller
from core.frames import (
    BallObservation,
    Frame,
    HitCommand,
    Impact,
    RobotState,
    Setpoint,
)
from core.predict.bounce_learning import BounceLearning
from core.predict.measurements import lens_at, lens_report_time, to_robot_frame, visible_share
from core.telemetry import PREDICTION_MODES, ImpactRec, Mode, ReferenceState, Telemetry
from core.track_log import TrackLog

STAGES = ("vision", "pose", "predict", "control")
#: images the status's share of reference-placed lenses is taken over (5 s at 50 Hz)
REFERENCE_WINDOW = 250
#: observations in a row that must lie more than new_ball_jump_m up the table from the
#: ball's last before they are a new ball (``ControlLoop._feed_for``): the predictors'
#: own gate re-initialises after predictor.max_consecutive_rejections (3 in the rig files)
JUMP_CONFIRM = 3


@dataclass(frozen=True, slots=True)
class StepOutput:
    setpoint: Setpoint | None
    hit: HitCommand | None
    telemetry: Telemetry
    observation: BallObservation | None = None
    impact: Impact | None = None


def _vec(a) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclass
class _BallState:
    last_obs: BallObservation | None = None
    last_obs_s: float | None = None
    impact: Impact | None = None
    n_obs: int = 0
    #: observations since the last one taken that lie more than new_ball_jump_m further up
    #: the table than it (the next shot, or an occluded ball measured too far): held back
    #: until JUMP_CONFIRM of them in a row make a new ball; dropped when the ball goes on
    jumped: list[BallObservation] = field(default_factory=list)


def _default_limiter(cfg: RigConfig):
    try:
        from core.control.limits import SetpointLimiter
    except ImportError:  # pragma: no cover - limits.py is part of the package
        return None
    return SetpointLimiter(cfg.workspace)


class ControlLoop:
    """vision -> pose -> robot frame -> predictor -> controller, one step per frame."""

    def __init__(self, cfg: RigConfig, mode: Mode = Mode.IDLE, *, limiter=None,
                 perf_counter: Callable[[], float] = time.perf_counter,
                 new_ball_gap_s: float = 0.25, new_ball_jump_m: float = 0.5,
                 return_after_s: float = 0.25, path_samples: int = 30,
                 vision=None, bounce_learning: BounceLearning | None = None,
                 track_log: TrackLog | None = None) -> None:
        """``path_samples``: points of the predicted path in the telemetry (the scene draws
        them; 0 = none, for runs nobody watches). ``vision``: a VisionPipeline in its
        initial state to use instead of building one (the evaluation reuses one per
        process, reset between tracks; building one loads the colour tables).
        ``bounce_learning``: the table's rebounds seen so far (a rebuilt loop keeps its
        predecessor's; the evaluation carries one through a session of shots); every EKF
        this loop builds learns into it and starts from its estimate. ``track_log``: the
        measured tracks of the balls followed so far (``core.track_log``; kept like
        ``bounce_learning``)."""
        self.cfg = cfg
        self.bounce_learning = (bounce_learning if bounce_learning is not None
                                else BounceLearning())
        self.track_log = track_log if track_log is not None else TrackLog()
        self._pc = perf_counter
        self.new_ball_gap_s = float(new_ball_gap_s)
        self.new_ball_jump_m = float(new_ball_jump_m)
        self.return_after_s = float(return_after_s)
        self.path_samples = int(path_samples)
        self._build(cfg, limiter, vision)
        self._mode = Mode.IDLE
        self._pending_mode: Mode | None = Mode(mode)
        self._pending_tracer: TracerConfig | None = None
        self._ball = _BallState()
        self._seq = -1
        self._t_capture_last: float | None = None  # the newest frame taken (capture time)
        self._last_setpoint: Setpoint | None = None
        self._overlay_wanted = False
        self.apply_pending()

    def _build(self, cfg: RigConfig, limiter, vision=None) -> None:
        from core.pose.monocular import PoseEstimator
        from core.pose.reference import ReferenceLocator
        from core.predict.measurements import RobotHistory
        from core.vision.pipeline import VisionPipeline

        self.vision = vision if vision is not None else VisionPipeline(cfg)
        self.pose = PoseEstimator(cfg)
        self.history = RobotHistory()
        # the fixed reference markers (SPEC 8), when the rig has them: the lens at each
        # capture from the image itself; (capture time, lens) of the newest such images, for
        # the backlog images of a new focus trace
        self.reference = ReferenceLocator(cfg) if cfg.reference.enabled else None
        self._reference_lens: deque[tuple[float, np.ndarray]] = deque(maxlen=64)
        self._reference_placed: deque[bool] = deque(maxlen=REFERENCE_WINDOW)
        self._reference_reject: str | None = None
        # no limiter by default: the robot link applies ``core.control.limits`` to every
        # setpoint it sends (safety lives in one place); the controller clamps its target
        self.controller = Controller(cfg, limiter=limiter, return_after_s=self.return_after_s)
        self.predictor = None

    # ------------------------------------------------------------------ commands
    @property
    def mode(self) -> Mode:
        return self._mode

    @property
    def next_mode(self) -> Mode:
        """The mode of the next step: a queued switch, else the current mode."""
        return self._pending_mode if self._pending_mode is not None else self._mode

    def set_mode(self, mode: Mode) -> None:
        """Queue a mode switch; it takes effect at the start of the next step."""
        self._pending_mode = Mode(mode)

    def note_sent(self, setpoint: Setpoint) -> None:
        """The setpoint the robot link actually sent (after its limiter) for this step's
        output: the controller's robot-state estimate follows what the robot was told."""
        self.controller.note_sent(setpoint.t_s, setpoint.as_array())

    def request_overlay(self) -> None:
        """Draw the vision overlay on the next frame (``vision.last_overlay()``)."""
        self._overlay_wanted = True

    def set_tracer(self, tracer: TracerConfig) -> None:
        """Queue new tracer thresholds; they take effect on the next frame."""
        if not isinstance(tracer, TracerConfig):
            tracer = TracerConfig.model_validate(tracer)
        self._pending_tracer = tracer

    def apply_pending(self) -> None:
        """Apply queued mode/tracer changes now (``step`` does this first)."""
        if self._pending_tracer is not None:
            self.vision.set_tracer(self._pending_tracer)
            self.cfg = self.cfg.model_copy(update={"tracer": self._pending_tracer})
            self._pending_tracer = None
        if self._pending_mode is not None:
            mode, self._pending_mode = self._pending_mode, None
            self._mode = mode
            self.controller.set_mode(mode)
            self.predictor = self._make_predictor(mode)
            self._ball = _BallState()

    def _make_predictor(self, mode: Mode):
        if mode not in PREDICTION_MODES:
            return None
        from core.predict.base import make_predictor

        return make_predictor(mode.value, self.cfg, bounce_learning=self.bounce_learning)

    # ---------------------------------------------------------------------- step
    def step(self, frame: Frame | None, robot: RobotState | None, now_s: float) -> StepOutput:
        """Process one frame (or none) with the newest robot state at loop time ``now_s``."""
        self.apply_pending()
        pc = self._pc
        t_start = pc()
        faults: list[str] = []
        timings = dict.fromkeys(STAGES, 0.0)
        robot_xyz = None
        if robot is not None:
            robot_xyz, why = self._check_robot(robot, now_s)
            if why:
                faults.append(why)
            else:
                self.history.add(float(robot.t_s), robot_xyz)

        tel = dict(t_s=float(now_s), mode=self._mode, seq=self._seq)
        obs = None
        cam_err = None
        backlog: list[BallObservation] = []
        t_capture = None
        ball_seen = False
        if frame is not None:
            ok, why = self._check_frame(frame, now_s)
            if not ok:
                faults.append(why)
            else:
                self._seq = int(frame.seq)
                tel["seq"] = self._seq
                t_capture = float(frame.t_capture_s)
                self._t_capture_last = t_capture
                tel["t_capture_s"] = t_capture
                obs, cam_err, backlog = self._perceive(frame, now_s, tel, timings, faults)
                ball_seen = obs is not None or cam_err is not None

        # ----------------------------------------------------------- predict
        t0 = pc()
        new_ball = False
        impact = self._ball.impact
        if obs is not None:
            feed, new_ball = self._feed_for(backlog, obs, now_s)
            if new_ball:
                self._ball = _BallState()
                self.track_log.new_ball()
                if self.predictor is not None:
                    self.predictor.reset()
            b = self._ball
            for o in feed:
                b.last_obs, b.last_obs_s = o, now_s
                b.n_obs += 1
                self.track_log.add(o.t_capture_s, o.xyz_robot)
                if self.predictor is not None:
                    try:
                        imp = self.predictor.update(o)
                    except Exception as err:  # a predictor must never take the loop down
                        faults.append(f"predict: {type(err).__name__}: {err}")
                        imp = None
                    if imp is not None and np.isfinite([imp.x_m, imp.z_m, imp.t_s]).all():
                        b.impact = imp
            impact = b.impact
        timings["predict"] = (pc() - t0) * 1e3

        # ----------------------------------------------------------- control
        t0 = pc()
        try:
            out = self.controller.step(ControlInput(
                now_s=float(now_s), robot_xyz=robot_xyz,
                impact=impact if obs is not None else None, camera_err_xz_m=cam_err,
                t_capture_s=t_capture, new_ball=new_ball, ball_seen=ball_seen))
            sp, hit = out.setpoint_xyz, out.hit
        except Exception as err:  # a controller must never take the loop down: hold still
            faults.append(f"control: {type(err).__name__}: {err}; holding the last setpoint")
            last = self._last_setpoint
            sp = last.as_array() if last is not None else self.controller.park.copy()
            hit = None
        setpoint = Setpoint(float(sp[0]), float(sp[1]), float(sp[2]), t_s=float(now_s))
        self._last_setpoint = setpoint
        timings["control"] = (pc() - t0) * 1e3
        timings["total"] = (pc() - t_start) * 1e3

        if impact is not None:
            cov = impact.covariance
            sx = sz = None
            if cov is not None:
                c = np.asarray(cov, dtype=np.float64)
                if c.shape == (2, 2) and np.all(np.isfinite(c)):
                    sx, sz = float(np.sqrt(max(c[0, 0], 0))), float(np.sqrt(max(c[1, 1], 0)))
            tel["impact"] = ImpactRec(x_m=float(impact.x_m), z_m=float(impact.z_m),
                                      t_s=float(impact.t_s), sigma_x_m=sx, sigma_z_m=sz)
            tel["bounces"] = [(float(b[1]), float(b[2]), float(b[3])) for b in impact.bounces]
            if obs is not None and self.predictor is not None and self.path_samples > 0:
                tel["predicted_path"] = self._path()
        if robot_xyz is not None:
            tel["robot_xyz"] = _vec(robot_xyz)
            lo = self.cfg.calibration.lens_offset_m
            tel["lens_xyz"] = _vec(robot_xyz + np.asarray(lo))
        tel["setpoint_xyz"] = _vec(sp)
        tel["timings_ms"] = timings
        tel["faults"] = faults
        telemetry = Telemetry(**tel)
        return StepOutput(setpoint=setpoint, hit=hit, telemetry=telemetry,
                          observation=obs, impact=impact)

    # ----------------------------------------------------------------- helpers
    def _check_robot(self, robot: RobotState, now_s: float) -> tuple[np.ndarray | None, str]:
        """(position, "") for a robot state the loop can use (a repeat of the newest one
        included), else (None, why).

        Refused: a position that is not three finite numbers, a time that is not finite or
        lies more than ``robot.watchdog_s`` ahead of the loop's clock (it would close the
        position history to every true report after it), and a state older than the newest
        already taken (out of order: the newest stays the robot's position)."""
        try:
            xyz = np.asarray(robot.xyz_robot, dtype=np.float64)
            t = float(robot.t_s)
        except (TypeError, ValueError):
            return None, (f"robot: position feedback {robot.xyz_robot!r} at {robot.t_s!r} "
                          f"is not numeric: ignored")
        if xyz.shape != (3,):
            return None, f"robot: position feedback has shape {xyz.shape}, not (3,): ignored"
        if not (np.all(np.isfinite(xyz)) and math.isfinite(t)):
            return None, "robot: non-finite position feedback ignored"
        ahead = t - float(now_s)
        if ahead > self.cfg.robot.watchdog_s:
            return None, (f"robot: feedback time {t:.3f} s is {ahead:.3f} s ahead of the loop "
                          f"clock: ignored")
        span = self.history.span
        if span is not None and t < span[1]:
            return None, (f"robot: feedback at {t:.3f} s is older than the newest "
                          f"({span[1]:.3f} s): ignored")
        return xyz, ""

    def _check_frame(self, frame: Frame, now_s: float) -> tuple[bool, str]:
        img = getattr(frame, "image", None)
        if not isinstance(img, np.ndarray):
            return False, f"frame: image is {type(img).__name__}, not an array"
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            return False, f"frame: image must be HxWx3 uint8, got {img.shape} {img.dtype}"
        cam = self.cfg.camera
        if img.shape[0] != cam.height_px or img.shape[1] != cam.width_px:
            return False, (f"frame: image is {img.shape[1]}x{img.shape[0]}, "
                           f"configured {cam.width_px}x{cam.height_px}")
        t = frame.t_capture_s
        if isinstance(t, bool) or not isinstance(t, (int, float, np.integer, np.floating)) \
                or not np.isfinite(t):
            return False, f"frame: capture time {t!r} is not a finite number"
        seq = frame.seq
        if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)):
            return False, f"frame: seq {seq!r} is not an integer"
        if now_s - t > cam.max_frame_age_s:
            return False, f"frame: stale ({(now_s - t) * 1e3:.0f} ms old)"
        if t > now_s + 1e-6:
            return False, "frame: captured in the future"
        last = self._t_capture_last
        if last is not None and t <= last:
            return False, (f"frame: capture time {float(t):.4f} s is not after the previous "
                           f"frame's ({last:.4f} s): refused")
        return True, ""

    def _perceive(self, frame: Frame, now_s: float, tel: dict, timings: dict,
                  faults: list[str]):
        pc = self._pc
        t0 = pc()
        # the delivery the camera path's delay is measured from: capture + camera latency
        # (a real camera's capture time is de-jittered, core.io.cameras.CaptureClock, its
        # raw arrival is not; on the simulator the two are the same)
        t_deliv = float(frame.t_capture_s) + self.cfg.camera.latency_s
        lens = None
        try:
            debug, self._overlay_wanted = self._overlay_wanted, False
            # where the lens was at this capture (None before the robot's reports cover it):
            # the tracer takes the camera's own motion out of the ball's image motion with
            # it, and the pose below is placed in the robot frame from it
            lens = self._lens_for(t_deliv)
            tel["lens_source"] = "feedback" if lens is not None else None
            if self.reference is not None:
                lens = self._reference_fix(frame, lens, tel, faults)
            focus = self.vision.process(frame, debug=debug, lens_xyz_robot=lens)
        except Exception as err:  # garbage frame: report, keep the previous state
            faults.append(f"vision: {type(err).__name__}: {err}")
            focus = None
        timings["vision"] = (pc() - t0) * 1e3
        if focus is None:
            return None, None, []
        feats = focus.features
        tel["focus"] = True
        tel["trace_id"] = getattr(focus, "trace_id", None)
        tel["ball_px"] = (float(feats.col_c), float(feats.row_c))
        t0 = pc()
        obs = cam_err = None
        backlog: list[BallObservation] = []
        try:
            xyz_cam, obs = self._observe(focus, t_deliv, lens)
            lo = np.asarray(self.cfg.calibration.lens_offset_m)
            cam_err = np.array([xyz_cam[0] + lo[0], xyz_cam[2] + lo[2]])
            if obs is not None:
                tel["ball_xyz_robot"] = _vec(obs.xyz_robot)
        except Exception as err:
            faults.append(f"pose: {type(err).__name__}: {err}")
        # the images that built a new focus trace, each placed with the lens where it was at
        # its own capture (the same camera latency as this frame's); one that fails is
        # dropped on its own
        for b in getattr(focus, "backlog", ()) if obs is not None else ():
            try:
                t_b = t_deliv - (float(frame.t_capture_s) - b.t_capture_s)
                lens_b = self._reference_lens_at(b.t_capture_s)
                if lens_b is None:
                    lens_b = self._lens_for(t_b)
                ob = self._observe(b, t_b, lens_b)[1] if lens_b is not None else None
            except Exception as err:
                faults.append(f"pose: backlog image: {type(err).__name__}: {err}")
                ob = None
            if ob is not None:
                backlog.append(ob)
        timings["pose"] = (pc() - t0) * 1e3
        if backlog:
            tel["backlog_xyz_robot"] = [_vec(o.xyz_robot) for o in backlog]
        return obs, cam_err, backlog

    def _reference_fix(self, frame: Frame, lens_fb: np.ndarray | None, tel: dict,
                       faults: list[str]) -> np.ndarray | None:
        """The lens at this capture from the reference markers in the image, else
        ``lens_fb`` (the robot's reports'; also the markers' search guess)."""
        t = float(frame.t_capture_s)
        try:
            fix = self.reference.locate(frame.image, t, lens_fb)
        except Exception as err:  # never worse than without the markers
            faults.append(f"reference: {type(err).__name__}: {err}")
            fix = None
            self.reference.last_reject = f"{type(err).__name__}: {err}"
        self._reference_placed.append(fix is not None)
        if fix is None:
            tel["reference_reject"] = self._reference_reject = self.reference.last_reject
            return lens_fb
        self._reference_lens.append((t, fix.lens_xyz_robot))
        tel["lens_source"] = "reference"
        return fix.lens_xyz_robot

    def reference_state(self) -> ReferenceState | None:
        """The share of the newest images whose lens the markers placed, their number and
        the newest refusal's reason, with ``reference.enabled``; else None."""
        if self.reference is None:
            return None
        n = len(self._reference_placed)
        return ReferenceState(share=sum(self._reference_placed) / n if n else 0.0, images=n,
                              last_reject=self._reference_reject)

    def _reference_lens_at(self, t_capture_s: float) -> np.ndarray | None:
        """The markers' lens position of an earlier image (by its capture time), if any."""
        for t, lens in reversed(self._reference_lens):
            if abs(t - t_capture_s) < 1e-6:
                return lens
            if t < t_capture_s:
                break
        return None

    def _lens_for(self, t_deliv: float) -> np.ndarray | None:
        """Where the lens was at the capture of an image delivered at ``t_deliv`` (the
        report published camera_robot_delay_s before the delivery, ``lens_report_time``),
        None before the robot's reports cover it."""
        return lens_at(lens_report_time(t_deliv, self.cfg), self.history, self.cfg)

    def _observe(self, focus, t_deliv: float, lens: np.ndarray | None
                 ) -> tuple[np.ndarray, BallObservation | None]:
        """(ball rel. lens in the camera frame, the robot-frame observation or None) of one
        focus measurement delivered at ``t_deliv`` with the lens at ``lens``."""
        feats = focus.features
        meas = self.pose.estimate(feats, focus.t_capture_s)
        p = self.cfg.predictor
        if getattr(focus, "truncated", False):  # the circle through its visible outline
            meas = replace(meas, quality=visible_share(focus.raw_features, feats),
                           sigma_scale=p.meas_sigma_scale_circle)
        else:  # the coverage area is far more precise than the set's own (deblurred) area
            meas = replace(meas, sigma_scale=p.meas_sigma_scale_coverage
                           if getattr(focus, "coverage", False) else p.meas_sigma_scale_set)
        xyz_cam = np.asarray(meas.xyz_camera, dtype=np.float64)
        if not np.all(np.isfinite(xyz_cam)):
            raise ValueError("non-finite pose")
        return xyz_cam, to_robot_frame(meas, self.history, self.cfg, t_deliv,
                                       lens_xyz_robot=lens)

    def _feed_for(self, backlog: list[BallObservation], obs: BallObservation, now_s: float
                  ) -> tuple[list[BallObservation], bool]:
        """The observations to feed this step (oldest first) and whether they start a new
        ball (module docstring). Never behind what the predictor already took (a focus
        switched back hands over older images, which are not compared either). A jump up
        the table is a new ball only once JUMP_CONFIRM observations in a row made it; the
        held-back ones are then fed first. Before, one jumped observation made it: an
        occluded ball, measured too small hence too far, reset the predictor mid-flight,
        steered the robot towards park and re-armed the stroke."""
        b = self._ball
        last = b.last_obs
        fresh = [o for o in (*backlog, obs)
                 if last is None or o.t_capture_s > last.t_capture_s]
        if not fresh:
            return [], False
        if (last is None or b.last_obs_s is None or now_s - b.last_obs_s > self.new_ball_gap_s
                or (b.impact is not None and now_s > b.impact.t_s + self.return_after_s)):
            # the held-back ones of a gap ago are not the new ball's first images
            held = [o for o in b.jumped
                    if fresh[0].t_capture_s - o.t_capture_s <= self.new_ball_gap_s]
            return [*held, *fresh], True
        feed = []
        for i, o in enumerate(fresh):
            if float(o.xyz_robot[1] - last.xyz_robot[1]) > self.new_ball_jump_m:
                b.jumped.append(o)
                if len(b.jumped) >= JUMP_CONFIRM:
                    return [*b.jumped, *fresh[i + 1:]], True
            else:
                b.jumped.clear()  # the ball went on: those were outliers
                feed.append(o)
                last = o
        return feed, False

    def _path(self) -> list[tuple[float, float, float]]:
        try:
            pts = self.predictor.predicted_path(self.path_samples)
        except Exception:
            return []
        out = []
        for p in pts or []:
            a = np.asarray(p, dtype=np.float64).ravel()
            if a.size >= 3 and np.all(np.isfinite(a[-3:])):
                out.append(_vec(a[-3:]))
        return out
