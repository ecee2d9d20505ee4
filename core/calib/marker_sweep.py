"""Sweep the robot across the workspace while the fixed reference markers are in view, and
keep what the delay from the markers and their survey need (the delay-markers and
reference-survey procedures on any rig: ``core.calib.delay.delay_from_markers``,
``core.calib.reference_survey``).

The paddle follows, about the park pose, with the amplitudes ramped in over RAMP_S,

    x(t) = x_p + a(t) A_X sin(2 pi F_X t),   z(t) = z_p + a(t) A_Z sin(2 pi F_Z t),
    a(t) = min(1, t / RAMP_S)

(two incommensurate frequencies: the path covers the workspace's middle, at up to
2 pi F A ~ 1.3 m/s, well inside ``workspace.v_max_mps`` / ``a_max_mps2``), one setpoint per
robot cycle. Each image's lens position is measured from the markers in it
(``core.pose.reference``; the robot's reports play no part in it) and kept with the image's
delivery time as the loop forms it (capture + ``camera.latency_s``); so is each marker's
pixel set found in it, by which marker it is (assigned about the newest report's lens with
SIGHTING_SLACK_M of slack: the markers' places need only be known roughly for these, for
the reference survey, ``core.calib.reference_survey``); every robot report is kept too. The
result, for the web process's estimates,

    {"duration_s": T, "fixes": [[t_deliv, x, y, z], ...], "reports": [[t, x, y, z], ...],
     "sightings": [[t_deliv, marker, col, row, m00, w_bb, h_bb], ...]}

(a stopped sweep's result is what it has so far). The runtime ends it on an e-stop, a camera
dropout, lost robot feedback or a robot fault, as the other live experiments that drive the
robot (``core.live_experiment``).
"""

from __future__ import annotations

import math

import numpy as np

from core.config import RigConfig
from core.control.limits import SetpointLimiter
from core.frames import Frame, RobotState
from core.live_experiment import LiveExperiment
from core.pose.reference import ReferenceLocator

#: Sweep amplitudes (m) and frequencies (Hz) about the park pose, and the ramp-in (s).
A_X, F_X = 0.35, 0.6
A_Z, F_Z = 0.2, 0.83
RAMP_S = 1.0
#: The sightings' slack (m): the markers' configured places within ~0.3 m of the truth, plus
#: the lens's travel over the camera path's delay.
SIGHTING_SLACK_M = 0.5


def sweep_xyz(park: np.ndarray, tau_s: float) -> np.ndarray:
    """The sweep's setpoint ``tau_s`` after its start (module docstring)."""
    a = min(1.0, max(tau_s, 0.0) / RAMP_S)
    return np.array([park[0] + a * A_X * math.sin(2 * math.pi * F_X * tau_s), park[1],
                     park[2] + a * A_Z * math.sin(2 * math.pi * F_Z * tau_s)])


class _SweepRig:
    """What the runtime reads of an experiment's rig: no ball is measured here."""

    measured = 0
    last_measurement = None


class LiveMarkerSweep(LiveExperiment):
    """One sweep on a runtime (module docstring). ``state``: running | done | stopped |
    failed (``error`` says why)."""

    name = "marker_sweep"
    label = "marker sweep"

    def __init__(self, cfg: RigConfig, duration_s: float, robot_state: RobotState | None,
                 now_s: float) -> None:
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"marker sweep: duration {duration_s!r} s is not positive")
        if robot_state is None:
            raise ValueError("marker sweep: no robot position feedback yet (is the robot on "
                             "the bus?)")
        lim = SetpointLimiter(cfg.workspace)
        self.park = np.asarray(cfg.workspace.park_xyz_m, dtype=np.float64)
        for lo_hi in ((A_X, A_Z), (-A_X, -A_Z)):
            corner = self.park + np.array([lo_hi[0], 0.0, lo_hi[1]])
            if not lim.inside(corner):
                raise ValueError(f"marker sweep: the sweep reaches {tuple(corner)}, outside "
                                 "the workspace")
        self.cfg = cfg
        self.locator = ReferenceLocator(cfg)
        self.rig = _SweepRig()
        self.duration_s = float(duration_s)
        self.cycle_s = cfg.robot.cycle_s
        self.t_start_s = float(now_s)
        self._now_s = float(now_s)
        self._last_send_s = -math.inf
        self.fixes: list[list[float]] = []
        self.reports: list[list[float]] = []
        self.sightings: list[list[float]] = []
        self._lens_offset = np.asarray(cfg.calibration.lens_offset_m, dtype=np.float64)
        self.frames = 0
        self.both_seen = 0  # images with every marker sighted
        super().__init__()
        self._report(robot_state)

    @property
    def progress(self) -> float:
        return min(1.0, (self._now_s - self.t_start_s) / self.duration_s)

    @property
    def samples(self) -> int:
        """Images with every marker sighted."""
        return self.both_seen

    def next_due_s(self) -> float:
        return self._last_send_s + self.cycle_s if self.running else math.inf

    def result_dict(self) -> dict:
        return {"duration_s": self._now_s - self.t_start_s, "fixes": self.fixes,
                "reports": self.reports, "sightings": self.sightings}

    def _report(self, state: RobotState | None) -> None:
        if state is None:
            return
        t = float(state.t_s)
        if self.reports and t <= self.reports[-1][0]:
            return  # the same report again (ticks come faster than reports)
        self.reports.append([t, *(float(v) for v in state.xyz_robot)])

    def tick(self, now_s: float, frames: list[Frame], robot_state: RobotState | None
             ) -> list[tuple[float, np.ndarray]]:
        self._now_s = float(now_s)
        self._report(robot_state)
        for f in frames:
            self.frames += 1
            t_deliv = float(f.t_capture_s) + self.cfg.camera.latency_s
            fix = self.locator.locate(f.image, float(f.t_capture_s))
            if fix is not None:
                self.fixes.append([t_deliv, *(float(v) for v in fix.lens_xyz_robot)])
            guess = np.asarray(self.reports[-1][1:]) + self._lens_offset
            choice, _ = self.locator.sightings(f.image, guess, SIGHTING_SLACK_M)
            if choice is not None and all(b is not None for b in choice):
                self.both_seen += 1
            for m, b in enumerate(choice or ()):
                if b is not None:
                    self.sightings.append([t_deliv, m, b.col_c, b.row_c, b.m00, b.w_bb_px,
                                           b.h_bb_px])
        if not self.running:
            return []
        if now_s - self.t_start_s >= self.duration_s:
            self.state = "done"
            return [(now_s, self.park.copy())]  # back to park
        if now_s - self._last_send_s < self.cycle_s - 1e-9:
            return []
        self._last_send_s = now_s
        return [(now_s, sweep_xyz(self.park, now_s - self.t_start_s))]


def sweep_from_result(d: dict, with_sightings: bool = False):
    """(fixes (n, 4), reports (m, 4)[, sightings (k, 7)]) from a sweep's ``result_dict``
    (ValueError naming the problem)."""
    try:
        fixes = np.asarray(d["fixes"], dtype=np.float64).reshape(-1, 4)
        reports = np.asarray(d["reports"], dtype=np.float64).reshape(-1, 4)
        sights = (np.asarray(d["sightings"], dtype=np.float64).reshape(-1, 7)
                  if with_sightings else np.zeros((0, 7)))
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"marker sweep result refused: {err}") from None
    if not (np.isfinite(fixes).all() and np.isfinite(reports).all()
            and np.isfinite(sights).all()):
        raise ValueError("marker sweep result refused: values are not finite")
    if len(reports) > 1 and (np.diff(reports[:, 0]) <= 0).any():
        raise ValueError("marker sweep result refused: the reports are not in time order")
    if with_sightings:
        return fixes, reports, sights
    return fixes, reports
