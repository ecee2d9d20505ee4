"""The mode-dependent controller: what setpoint (and hit command) to send this frame.

Modes (SPEC section 5):
    idle            setpoint = the park position.
    tracking        PD on the camera error (``core.control.tracking``), a setpoint per
                    camera frame with a ball in focus; hold the last one otherwise, park when
                    the ball has been gone for ``lost_park_s``. No hit command (no prediction).
    kalman/poly/ekf target = the predicted impact (x, z) on the plane Y = 0, clamped to the
                    workspace and refreshed whenever the estimate improves. By default it is
                    the setpoint itself (SPEC 4: the robot's own planner/position loop moves
                    there); with ``control.impact_through_pid`` the vision-side robot
                    position PID (``core.control.robot_pid``, seed P = 1, D = 0.75 Hz, the
                    seed's I = 0.45 Hz only with ``control.pid_integral``, at the camera
                    rate on the fed-back position) turns the
                    target into the setpoint (idle's park target goes the same way). Measured
                    with the same robot model and limiter, 60 random targets with 0.2-0.7 s
                    to go: 77 % reached within the paddle square directly, 42 % through the
                    PID (it winds up against the limiter's acceleration bound).
                    In ekf mode, with ``control.impact_prior_sigma_*``, the predicted
                    (x, z) is first combined with a prior N(park, S0) over where balls
                    cross, using the prediction's covariance C: target = park + S0 (S0 +
                    C)^-1 (impact - park) -- an uncertain early estimate moves the paddle
                    part of the way (the seed predictors' covariances are not calibrated
                    for this and go straight through).
                    With ``control.arrival_shaping`` (in ``control.arrival_modes``: ekf by
                    default) the setpoint leads the target so that the robot, as
                    ``robot_model`` believes it moves, is on it at the predicted impact time
                    (``core.control.arrival``): more when little time is left, less where the
                    under-damped robot would overshoot.
                    The hit command is timed from the predicted impact time and the stroke
                    latency (``core.control.hit``).
                    After the predicted impact has passed the paddle returns to park.
    identification  park: the white-noise experiment of SPEC section 7 drives the robot
                    itself (``core.ident.live`` in the runtime, bypassing this controller),
                    and the mode only names it while it runs.

Every setpoint passes the ``SetpointLimiter`` of ``core.control.limits`` when one is given
(workspace clamp, velocity and acceleration limits: the one place for safety); the target
itself is clamped to the workspace here so the telemetry shows what is commanded. Before the
limiter, with ``control.keep_response_inside``, the ``ResponseGovernor`` of
``core.control.envelope`` holds a setpoint back where the under-damped robot's predicted
overshoot would carry the paddle out of the workspace.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.config import RigConfig, WorkspaceConfig
from core.control.arrival import ArrivalPlanner
from core.control.envelope import ResponseGovernor
from core.control.hit import HitTimer
from core.control.limits import SetpointLimiter, clamp_to_workspace
from core.control.robot_pid import RobotPID
from core.control.tracking import TrackingPD
from core.frames import HitCommand, Impact
from core.telemetry import PREDICTION_MODES, Mode


def in_workspace_xz(x_m: float, z_m: float, ws: WorkspaceConfig) -> bool:
    """Whether an impact point (x, z) lies inside the workspace."""
    return ws.x_min_m <= x_m <= ws.x_max_m and ws.z_min_m <= z_m <= ws.z_max_m


@dataclass(frozen=True, slots=True)
class ControlInput:
    """What the controller sees on one step.

    camera_err_xz_m: ball minus paddle centre in X and Z from this frame's measurement
    (tracking), or None. impact: the predictor's current estimate, or None. new_ball: the
    loop decided this observation starts a new ball (re-arms the hit command).
    """

    now_s: float
    robot_xyz: np.ndarray | None = None
    impact: Impact | None = None
    camera_err_xz_m: np.ndarray | None = None
    t_capture_s: float | None = None
    new_ball: bool = False
    ball_seen: bool = False


@dataclass(frozen=True, slots=True)
class ControlOutput:
    target_xyz: np.ndarray  # what the mode asks for, clamped to the workspace
    setpoint_xyz: np.ndarray  # after the limiter: what goes on the bus
    hit: HitCommand | None = None


class Controller:
    """Mode switch + tracking PD + impact setpoint + hit timing."""

    def __init__(self, cfg: RigConfig, limiter=None, lost_park_s: float = 0.5,
                 return_after_s: float = 0.25) -> None:
        self.cfg = cfg
        self.ws = cfg.workspace
        self.park = clamp_to_workspace(np.array(cfg.workspace.park_xyz_m), self.ws)
        self.limiter = limiter
        self.lost_park_s = float(lost_park_s)
        self.return_after_s = float(return_after_s)
        self.pd = TrackingPD(cfg.control, y_hold_m=float(self.park[1]))
        self.hit_timer = HitTimer(cfg.robot.stroke_latency_s, cfg.camera.frame_period_s)
        self.pid = RobotPID(cfg.control, cfg.camera.frame_period_s, ws=cfg.workspace,
                            integral=cfg.control.pid_integral)
        self._pid_fresh = True
        self._mode = Mode.IDLE
        self._target = self.park.copy()
        self._last_seen_s: float | None = None
        self._last_impact: Impact | None = None
        c = cfg.control
        # the planner steps the same limiter arithmetic as the robot link (its own instance:
        # a model of what the link will do with the setpoints, not the link's state)
        self.arrival = ArrivalPlanner(cfg.robot_model, max_gain=c.arrival_max_gain,
                                      feedback_gain=c.arrival_feedback_gain,
                                      limiter=SetpointLimiter(cfg.workspace),
                                      frame_period_s=cfg.camera.frame_period_s,
                                      window_s=c.arrival_window_s)
        self.governor = (ResponseGovernor(self.arrival, cfg.workspace)
                         if c.keep_response_inside else None)

    # ------------------------------------------------------------------ mode handling
    @property
    def mode(self) -> Mode:
        return self._mode

    def set_park(self, xyz=None) -> None:
        """Park (idle, and where every mode returns) at ``xyz`` instead of the configured
        ``workspace.park_xyz_m`` (None: that again); clamped to the workspace."""
        xyz = self.cfg.workspace.park_xyz_m if xyz is None else xyz
        self.park = clamp_to_workspace(np.asarray(xyz, dtype=np.float64), self.ws)

    def set_mode(self, mode: Mode) -> None:
        """Switch mode; every mode starts from a clean state (no stale impact or D term)."""
        self._mode = Mode(mode)
        self._pid_fresh = True
        self.pd.reset()
        self.hit_timer.reset()
        self._last_impact = None
        self._last_seen_s = None

    @property
    def target_xyz(self) -> np.ndarray:
        return self._target.copy()

    # ------------------------------------------------------------------------- step
    def step(self, inp: ControlInput) -> ControlOutput:
        hit = None
        if inp.new_ball:
            self.hit_timer.reset()
            self.pd.reset()
            self._last_impact = None
        if inp.ball_seen:
            self._last_seen_s = inp.now_s
        self.arrival.update(inp.now_s, inp.robot_xyz)
        mode = self._mode
        if mode == Mode.IDLE:
            target = self.park
        elif mode == Mode.TRACKING:
            target = self._tracking(inp)
        elif mode in PREDICTION_MODES:
            target, hit = self._prediction(inp)
        else:  # identification: the experiment drives the robot, not this controller
            target = self.park
        target = clamp_to_workspace(target, self.ws)
        self._target = target
        setpoint = target
        c = self.cfg.control
        if (mode == Mode.IDLE or mode in PREDICTION_MODES) and c.impact_through_pid:
            setpoint = self._pid(target, inp.robot_xyz)
        elif mode in PREDICTION_MODES and c.arrival_shaping and mode.value in c.arrival_modes \
                and self._last_impact is not None:
            setpoint = self.arrival.setpoint(target, self._last_impact.t_s, inp.now_s)
        setpoint = self.govern(clamp_to_workspace(setpoint, self.ws), inp.now_s)
        if self.limiter is not None:
            if self.limiter.position is None and inp.robot_xyz is not None:
                self.limiter.reset(inp.robot_xyz, inp.now_s)  # bumpless first setpoint
            setpoint = self._limit(setpoint, inp.now_s)
        self.arrival.note_sent(inp.now_s, setpoint)
        return ControlOutput(target_xyz=target, setpoint_xyz=setpoint, hit=hit)

    def govern(self, setpoint_xyz: np.ndarray, now_s: float) -> np.ndarray:
        """The setpoint held back where the robot's overshoot would leave the workspace
        (``core.control.envelope``; as it is with ``control.keep_response_inside`` off)."""
        if self.governor is None:
            return np.asarray(setpoint_xyz, dtype=np.float64)
        return self.governor.apply(setpoint_xyz, now_s)

    def follow_robot(self, now_s: float, robot_xyz: np.ndarray | None) -> None:
        """Advance the robot-state estimate ``govern`` needs to now, for a live experiment
        that sends its own setpoints (``step`` does this itself; without the governor
        nothing needs it)."""
        if self.governor is not None:
            self.arrival.update(now_s, robot_xyz)

    def note_sent(self, t_s: float, setpoint_xyz: np.ndarray) -> None:
        """The setpoint that actually went to the robot at t_s (after the link's limiter),
        for the arrival planner's robot-state estimate."""
        self.arrival.note_sent(t_s, setpoint_xyz)

    def _pid(self, target: np.ndarray, robot_xyz: np.ndarray | None) -> np.ndarray:
        """Robot position PID on the fed-back position (bumpless after a mode switch)."""
        if robot_xyz is None:
            return target  # no feedback yet: nothing to close the loop on
        if self._pid_fresh:
            self.pid.reset(robot_xyz)
            self._pid_fresh = False
        return self.pid.step(target, robot_xyz)

    def _limit(self, target: np.ndarray, now_s: float) -> np.ndarray:
        out = self.limiter.apply(target, now_s)
        return np.asarray(out, dtype=np.float64)

    def _lost_for(self, now_s: float) -> float:
        return np.inf if self._last_seen_s is None else now_s - self._last_seen_s

    def _tracking(self, inp: ControlInput) -> np.ndarray:
        if inp.camera_err_xz_m is not None and inp.robot_xyz is not None:
            t = inp.t_capture_s if inp.t_capture_s is not None else inp.now_s
            return self.pd.step(inp.camera_err_xz_m, inp.robot_xyz, t)
        if self._lost_for(inp.now_s) > self.lost_park_s:
            self.pd.reset()
            return self.park
        return self._target  # hold

    def _prediction(self, inp: ControlInput) -> tuple[np.ndarray, HitCommand | None]:
        imp = inp.impact
        if imp is not None and np.isfinite([imp.x_m, imp.z_m, imp.t_s]).all():
            self._last_impact = imp
        last = self._last_impact
        if last is None:
            return self.park, None
        if inp.now_s > last.t_s + self.return_after_s:
            # the ball has passed: back to the ready position, re-arm for the next one
            self._last_impact = None
            self.hit_timer.reset()
            return self.park, None
        # setpoint = predicted impact (x, z) on the impact plane (y = park depth, ~0)
        # the shrinkage needs a calibrated covariance: the EKF's (the seed predictors' are
        # not -- on the 300 sim tracks it cost kalman 6 and poly 13 hits)
        x_m, z_m = self._shrunk(last) if self._mode == Mode.EKF else (last.x_m, last.z_m)
        target = np.array([x_m, self.park[1], z_m])
        hit = self.hit_timer.update(last, inp.now_s)
        return target, hit

    def _shrunk(self, imp: Impact) -> tuple[float, float]:
        """Posterior mean of the impact point given a prior N(park, S0) over where balls
        cross, S0 = diag(sigma_x^2, sigma_z^2) (``control.impact_prior_sigma_*``), and the
        prediction N(impact, C):  m = park + S0 (S0 + C)^-1 (impact - park).
        Without C, or with the prior off, the prediction itself."""
        c = self.cfg.control
        cov = imp.covariance
        if cov is None or c.impact_prior_sigma_x_m <= 0 or c.impact_prior_sigma_z_m <= 0:
            return imp.x_m, imp.z_m
        cov = np.asarray(cov, dtype=np.float64)
        if cov.shape != (2, 2) or not np.all(np.isfinite(cov)):
            return imp.x_m, imp.z_m
        s0 = np.diag([c.impact_prior_sigma_x_m ** 2, c.impact_prior_sigma_z_m ** 2])
        d = np.array([imp.x_m - self.park[0], imp.z_m - self.park[2]])
        # m = park + S0 (S0 + C)^-1 d
        m = s0 @ np.linalg.solve(s0 + cov, d)
        return float(self.park[0] + m[0]), float(self.park[2] + m[1])
