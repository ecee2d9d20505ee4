"""Visit robot poses on a running rig and measure a still ball at each (the offset and the
optical-axis procedures on real hardware).

For each pose p_i in turn the robot is sent to p_i (once per robot cycle, through the link
and its limiter like every setpoint) until its report is within ``REACHED_M`` of it (or at
rest within ``NEAR_M``: its reports move less than ``STILL_M`` over ``STILL_S``); after
``settle_s`` (the camera rod rings at 7.5 Hz) images are taken until ``frames`` of them
show the whole ball: in each, the still ball's position relative to the lens
(``core.ident.still_ball``), its image area a_k, the robot's report at its capture time
and the ball's centroid pixel. Something in front of the ball (a hand, a sleeve, a person
walking past; the simulated camera's occlusions, 2-5 images each) only ever hides part of
it, and a part-hidden ball reads centimetres too deep (6-22 cm at 1 m in the simulated
rig's occlusions); so an image counts as whole when

    a_k >= (1 - tol) a_(3),   tol = max(HIDDEN_AREA_FRAC, HIDDEN_AREA_SIGMAS sigma_a / a_(3))
                             (at most HIDDEN_AREA_MAX_FRAC)

(a_(3) the pose's third-largest area so far, ``WHOLE_REF_RANK``: the whole ball's area once
three images showed it whole, however many were hidden, and not one image's upward noise;
sigma_a = median |a_k - a_(k-1)| / (0.6745 sqrt 2), the area's jitter from image to image,
which an occlusion's few steps do not move: the whole ball's areas spread by about 1 % at
1 m on the simulated camera, 1-1.6 % at 2.8 m, where a fixed 2 % failed the pose with most
of its images taken for part-hidden; with an occlusion in every image sigma_a is 7-15 %,
which is not noise), and per axis the median over the whole images is taken,

    r_i = median_k r(t_capture,k),   m_i = median_k m_k,   px_i = median_k px_k.

The median of the first ``frames`` images alone was not enough: two occlusions close
together hide the ball in more than half of 15 images. That is the most likely cause of a
CI run's refused offset (33 mm of scatter; by its figures one pose read the ball ~8 cm
deep). With 30 % of the images starting an occlusion the old median gave 2 good surveys
of 8 seeds, this gives 8 of 8 (``tests/core/calib/test_pose_survey.py``). A ball hidden
in most images fails the pose, saying so.

The ball hangs still, so r + m (the ball less the unknown lens offset) is the same at every
pose: from the second pose on, the meter is told where the ball must be in each image,
``m_expected = (r_0 + m_0) - r(t_capture)``, and takes nothing farther from it than
``core.ident.still_ball.expect_gate_m`` (an orange object in the hall, picked up when the
ball's image left the search window in a long move, measured one pose 24 cm deep).
The first pose has no measurement to go by. Where the operator says where the ball hangs
(``ball_xyz_m``: the offset procedure) it is told ``m_expected = (ball - offset_cal) -
r(t_capture)`` with the calibrated lens offset, gated wider (``HINT_GATE_M`` +
``HINT_GATE_REL`` |m_expected|: the offset being measured may be centimetres off, and so
may the operator's survey of the ball): with another orange object in view at the start
(a cup on a table, a sign), whichever the meter found first was taken for the ball, and
that object, still too, gave a consistent and wrong offset.

Then ``core.calib.paddle_offset.paddle_offset(ball, r, m)`` gives the lens offset
(ball = r_i + offset + m_i), and ``core.calib.optical_axis.optical_axis_from_forward_moves`` the
optical-axis pixel from pairs of poses a forward move apart (the still ball is the seed's
fixed marker: its image slides along a line through the focus of expansion).

It fails, saying why, when a pose is not reached within ``POSE_TIMEOUT_S`` (the robot is
held or the pose is out of its reach) or the ball is not seen at a pose; the runtime stops
it on an e-stop, a camera dropout, lost robot feedback or a robot fault, as it does the
identification (``core.live_experiment``; the same interface).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from core.config import RigConfig
from core.control.limits import SetpointLimiter
from core.frames import Frame, RobotState
from core.ident.live import LiveIdentRig
from core.ident.still_ball import expect_gate_m
from core.live_experiment import LiveExperiment

REACHED_M = 0.002
#: ... or it has come to rest this near (a robot with a steady-state error), still within
#: STILL_M over STILL_S
NEAR_M = 0.02
STILL_M = 0.0005
STILL_S = 0.2
POSE_TIMEOUT_S = 5.0
#: after settling, this long without ``frames`` whole-ball images at a pose fails the survey
NO_BALL_S = 2.0
#: an image whose ball area is this much below the pose's WHOLE_REF_RANK-th largest is
#: part-hidden (module docstring)
HIDDEN_AREA_FRAC = 0.02
WHOLE_REF_RANK = 3
#: ... or this many times the whole ball's area jitter, where that is more (a far ball), up
#: to HIDDEN_AREA_MAX_FRAC (an image-to-image jitter beyond it is occlusions, not noise)
HIDDEN_AREA_SIGMAS = 4.0
HIDDEN_AREA_MAX_FRAC = 0.08
#: the first pose's gate about the operator's ball position (module docstring), m
HINT_GATE_M = 0.15
HINT_GATE_REL = 0.10


@dataclass
class SurveyPose:
    """What was measured at one pose (robot frame / camera frame, m)."""

    target_xyz: list[float]
    robot_xyz: list[float]
    measured_xyz_camera: list[float]
    n_frames: int
    #: the ball's centroid (col, row) in the camera's (distorted) image, px
    measured_px: list[float]
    #: images at the pose in which the ball was part-hidden (left out; module docstring)
    n_hidden: int = 0


@dataclass
class SurveyResult:
    poses: list[SurveyPose] = field(default_factory=list)

    def robot(self) -> np.ndarray:
        return np.array([p.robot_xyz for p in self.poses])

    def measured(self) -> np.ndarray:
        return np.array([p.measured_xyz_camera for p in self.poses])

    def to_dict(self) -> dict:
        return {"poses": [vars(p) for p in self.poses]}

    @classmethod
    def from_dict(cls, d: dict) -> SurveyResult:
        try:
            poses = [SurveyPose(**p) for p in d["poses"]]
            for p in poses:
                if len(p.measured_px) != 2:
                    raise ValueError("measured_px is not a (col, row) pixel")
                vals = [*p.target_xyz, *p.robot_xyz, *p.measured_xyz_camera, *p.measured_px]
                if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals):
                    raise ValueError("a position is not a finite number")
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"pose survey result refused: {err}") from None
        return cls(poses=poses)


class LivePoseSurvey(LiveExperiment):
    """One survey on a runtime (module docstring). ``state``: running | done | stopped |
    failed (``error`` says why)."""

    name = "pose_survey"
    label = "pose survey"

    def __init__(self, cfg: RigConfig, poses: list, settle_s: float, frames: int,
                 classifier, robot_state: RobotState | None, now_s: float,
                 ball_xyz_m=None) -> None:
        lim = SetpointLimiter(cfg.workspace)
        self.poses = []
        for i, p in enumerate(poses):
            xyz = lim.validate(p)
            if not lim.inside(xyz):
                raise ValueError(f"pose survey: pose {i} {tuple(float(v) for v in xyz)} is "
                                 "outside the workspace")
            self.poses.append(xyz)
        self.rig = LiveIdentRig(cfg, classifier)
        self.rig.on_state(robot_state)
        if not self.rig.has_feedback():
            raise ValueError("pose survey: no robot position feedback yet (is the robot on "
                             "the bus?)")
        self.cycle_s = cfg.robot.cycle_s
        self.settle_s = float(settle_s)
        self.frames = int(frames)
        self.result = SurveyResult()
        super().__init__()
        self._i = 0
        #: r_0 + m_0 (robot frame, m): where the ball is, less the lens offset
        self._anchor: np.ndarray | None = None
        #: before it: the operator's ball position less the calibrated lens offset, or None
        self._hint: np.ndarray | None = None
        if ball_xyz_m is not None:
            ball = np.asarray(ball_xyz_m, dtype=np.float64)
            if ball.shape != (3,) or not np.isfinite(ball).all():
                raise ValueError(f"pose survey: ball_xyz_m {ball_xyz_m!r} is not a position")
            self._hint = ball - np.asarray(cfg.calibration.lens_offset_m, dtype=np.float64)
        self._begin_pose(now_s)
        self._last_send_s = -math.inf

    def _begin_pose(self, now_s: float) -> None:
        self._t_pose = now_s
        self._reached_s: float | None = None
        self._m: list[np.ndarray] = []
        self._r: list[np.ndarray] = []
        self._px: list[tuple[float, float]] = []
        self._area: list[float] = []

    # the runtime's experiment interface (core.live_experiment) ----------------------------
    @property
    def progress(self) -> float:
        return min(1.0, self._i / len(self.poses))

    @property
    def samples(self) -> int:
        return len(self.result.poses)

    def next_due_s(self) -> float:
        return self._last_send_s + self.cycle_s if self.running else math.inf

    def result_dict(self) -> dict:
        return self.result.to_dict()

    def tick(self, now_s: float, frames: list[Frame], robot_state: RobotState | None
             ) -> list[tuple[float, np.ndarray]]:
        self.rig.on_state(robot_state)
        if not self.running:
            for f in frames:
                self.rig.on_frame(f, now_s)
            return []
        pose = self.poses[self._i]
        rep = self.rig.feedback(now_s)
        if self._reached_s is None:
            off = float(np.max(np.abs(rep - pose)))
            still = (now_s - self._t_pose > STILL_S and float(np.max(np.abs(
                rep - self.rig.feedback(now_s - STILL_S)))) < STILL_M)
            if off <= REACHED_M or (off <= NEAR_M and still):
                self._reached_s = now_s
            elif now_s - self._t_pose > POSE_TIMEOUT_S:
                self.fail(f"pose {self._i} {tuple(round(float(v), 3) for v in pose)} not "
                          f"reached within {POSE_TIMEOUT_S} s (the robot reports "
                          f"{tuple(round(float(v), 3) for v in rep)})")
                return []
        hinted = self._anchor is None and self._hint is not None
        anchor = self._hint if hinted else self._anchor
        for f in frames:
            expect = None if anchor is None else anchor - self.rig.feedback(f.t_capture_s)
            gate = expect_gate_m(expect, HINT_GATE_M, HINT_GATE_REL) if hinted else None
            m = self.rig.on_frame(f, now_s, expect, gate)
            if (m is not None and self._reached_s is not None
                    and f.t_capture_s >= self._reached_s + self.settle_s):
                self._m.append(m)
                self._r.append(self.rig.feedback(f.t_capture_s))
                self._px.append(self.rig.meter.last_px)
                self._area.append(self.rig.meter.last_m00)
        whole = self._whole()
        n_whole = int(whole.sum())
        if n_whole >= self.frames:
            self._finish_pose(now_s, whole)
        elif (self._reached_s is not None
              and now_s - self._reached_s > self.settle_s + NO_BALL_S):
            if self._anchor is not None:
                where = " where the first pose saw it (is it still hanging there?)"
            elif self._hint is not None:
                where = (f" within {HINT_GATE_M * 100:.0f} cm (+{HINT_GATE_REL:.0%} of its "
                         "distance) of where ball_xyz_m and the calibrated lens offset put "
                         "it (is ball_xyz_m right?)")
            else:
                where = ""
            if n_whole < len(self._m):
                self.fail(f"the ball at pose {self._i} was whole in only {n_whole} of "
                          f"{len(self._m)} images (something in front of it?); {self.frames} "
                          "are needed: keep the view of it clear")
            else:
                seen = (f"the ball was seen in only {n_whole} of the {self.frames} images "
                        "needed" if n_whole else "no ball seen")
                self.fail(f"{seen} at pose {self._i}{where}: hang it still in view of the "
                          "camera at every pose")
            return []
        if not self.running or now_s - self._last_send_s < self.cycle_s - 1e-9:
            return []
        self._last_send_s = now_s
        return [(now_s, self.poses[min(self._i, len(self.poses) - 1)].copy())]

    def _whole(self) -> np.ndarray:
        """Which of the pose's images show the whole ball (module docstring)."""
        if not self._area:
            return np.zeros(0, dtype=bool)
        area = np.asarray(self._area)
        ref = float(np.sort(area)[-min(WHOLE_REF_RANK, len(area))])
        tol = HIDDEN_AREA_FRAC
        if len(area) >= 3:
            # the whole ball's area jitter from image to image (an occlusion's start and end
            # are a few of the differences; the median is not moved by them)
            sigma = float(np.median(np.abs(np.diff(area)))) / (0.6745 * math.sqrt(2.0))
            tol = min(max(tol, HIDDEN_AREA_SIGMAS * sigma / ref), HIDDEN_AREA_MAX_FRAC)
        return area >= (1.0 - tol) * ref

    def _finish_pose(self, now_s: float, whole: np.ndarray) -> None:
        """The pose's medians over its ``whole`` images (``_whole``); on to the next."""
        pose = self.poses[self._i]
        r = np.median(np.asarray(self._r)[whole], axis=0)
        m = np.median(np.asarray(self._m)[whole], axis=0)
        px = np.median(np.asarray(self._px)[whole], axis=0)
        self.result.poses.append(SurveyPose(
            target_xyz=[float(v) for v in pose], robot_xyz=[float(v) for v in r],
            measured_xyz_camera=[float(v) for v in m], n_frames=int(whole.sum()),
            measured_px=[float(v) for v in px], n_hidden=int((~whole).sum())))
        if self._anchor is None:
            self._anchor = r + m
        self._i += 1
        if self._i == len(self.poses):
            self.state = "done"
        else:
            self._begin_pose(now_s)
