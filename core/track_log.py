"""The measured tracks of the last balls the loop followed: per ball, the observations it
fed its predictor (the camera's measurement plus the lens position at capture: robot
frame, m) with their capture times, oldest first.

It is what a calibration from play reads on a rig with real hardware: the table height
from the bounces the camera saw during a table watch (``core.calib.table_watch``; the
simulator's shots are ground truth, a real rig has only these). The loop keeps it across
mode switches and config applies (``core.loop.ControlLoop.track_log``); the newest
``max_balls`` balls, each cut at ``max_points`` observations (a ball is in view for well
under a second; a still ball hanging in front of the camera would otherwise grow one track
without end).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

MAX_BALLS = 400  # a 10-minute table watch at a shot every 1.5 s
MAX_POINTS = 250  # 5 s at 50 Hz


@dataclass
class LoggedTrack:
    """One ball: capture times (s, loop clock) and measured centres (robot frame, m)."""

    ball: int
    t_s: list[float] = field(default_factory=list)
    xyz_robot: list[tuple[float, float, float]] = field(default_factory=list)


class TrackLog:
    def __init__(self, max_balls: int = MAX_BALLS, max_points: int = MAX_POINTS) -> None:
        self.max_points = int(max_points)
        self._tracks: deque[LoggedTrack] = deque(maxlen=int(max_balls))
        self._balls = 0
        self._open = False

    def new_ball(self) -> None:
        """The next observation starts a new ball's track."""
        self._open = False

    def add(self, t_capture_s: float, xyz_robot) -> None:
        xyz = np.asarray(xyz_robot, dtype=np.float64)
        if xyz.shape != (3,) or not (np.isfinite(xyz).all() and np.isfinite(t_capture_s)):
            return  # (the loop feeds only finite measurements; nothing else is a track)
        if not self._open:
            self._balls += 1
            self._tracks.append(LoggedTrack(self._balls))
            self._open = True
        tr = self._tracks[-1]
        if len(tr.t_s) >= self.max_points:
            return
        if tr.t_s and t_capture_s <= tr.t_s[-1]:
            return  # time order within a track
        tr.t_s.append(float(t_capture_s))
        tr.xyz_robot.append((float(xyz[0]), float(xyz[1]), float(xyz[2])))

    def tracks(self, since_s: float = -float("inf")) -> list[LoggedTrack]:
        """The kept tracks that began at ``since_s`` or later, oldest first (copies)."""
        return [LoggedTrack(t.ball, list(t.t_s), list(t.xyz_robot)) for t in self._tracks
                if t.t_s and t.t_s[0] >= since_s]

    def count(self, since_s: float = -float("inf")) -> int:
        """How many kept tracks began at ``since_s`` or later."""
        return sum(1 for t in self._tracks if t.t_s and t.t_s[0] >= since_s)

    def __len__(self) -> int:
        return len(self._tracks)
