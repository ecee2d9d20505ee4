"""Watch the table from low down for a while and keep the balls' measured tracks (the
table-height procedure on real hardware).

The camera rides on the paddle and sees 10.6 deg below its axis (the seed's camera): from
the park height (lens ~0.5 m above the table) the table's surface enters the image only
~2.6 m away, so hardly a bounce is in view (about one shot in fifty). Lowered to the
workspace's floor (``WATCH_ABOVE_FLOOR_M`` above ``z_min_m``, the lens ~0.2 m above the
table) it sees the table from ~1 m on, where most shots bounce (8-9 bounces a minute of
the simulated launcher's shots).

While the watch runs the loop works as in idle mode (vision, pose, the track log of
``core.track_log``), its park pose moved down to the watch pose; at the end the park pose
is the configured one again and the result is the tracks logged since the watch began,

    {"watch_xyz_m": [x, y, z], "duration_s": T, "tracks": [{"ball", "t_s", "xyz_robot"}]}

for ``core.calib.table_height.table_height`` (a stopped watch's result is its tracks so far).
The runtime ends it on an e-stop, a camera dropout or lost robot feedback, as the other
live experiments (``core.ident.live``, ``core.calib.pose_survey``), and refuses to start it
without robot feedback (the tracks need the lens position).
"""

from __future__ import annotations

import math

import numpy as np

from core.config import WorkspaceConfig
from core.control.limits import SetpointLimiter
from core.live_experiment import LiveExperiment
from core.track_log import TrackLog

#: the watch pose's height above the workspace floor (m)
WATCH_ABOVE_FLOOR_M = 0.02


def watch_pose(ws: WorkspaceConfig) -> np.ndarray:
    """The park pose lowered to ``WATCH_ABOVE_FLOOR_M`` above the workspace floor."""
    x, y, _ = ws.park_xyz_m
    return np.array([x, y, ws.z_min_m + WATCH_ABOVE_FLOOR_M], dtype=np.float64)


class LiveTableWatch(LiveExperiment):
    """One watch on a runtime (module docstring). ``state``: running | done | stopped |
    failed (``error`` says why). ``uses_loop``: the runtime keeps running its loop (idle,
    parked at ``watch_xyz``) instead of handing this the frames."""

    name = "table_watch"
    label = "table watch"
    uses_loop = True

    def __init__(self, ws: WorkspaceConfig, duration_s: float, track_log: TrackLog,
                 now_s: float, watch_xyz=None) -> None:
        lim = SetpointLimiter(ws)
        xyz = watch_pose(ws) if watch_xyz is None else lim.validate(watch_xyz)
        if not lim.inside(xyz):
            raise ValueError(f"table watch: pose {tuple(float(v) for v in xyz)} is outside "
                             "the workspace")
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"table watch: duration {duration_s!r} s is not positive")
        self.watch_xyz = xyz
        self.duration_s = float(duration_s)
        self.log = track_log
        self.t_start_s = float(now_s)
        self._now_s = float(now_s)
        super().__init__()

    @property
    def progress(self) -> float:
        return min(1.0, (self._now_s - self.t_start_s) / self.duration_s)

    @property
    def samples(self) -> int:
        """Balls seen since the watch began."""
        return self.log.count(self.t_start_s)

    def tick(self, now_s: float) -> None:
        self._now_s = float(now_s)
        if self.running and now_s - self.t_start_s >= self.duration_s:
            self.state = "done"

    def result_dict(self) -> dict:
        return {"watch_xyz_m": [float(v) for v in self.watch_xyz],
                "duration_s": self._now_s - self.t_start_s,
                "tracks": [{"ball": t.ball, "t_s": t.t_s, "xyz_robot": t.xyz_robot}
                           for t in self.log.tracks(self.t_start_s)]}


def tracks_from_result(d: dict) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(t_s, z_m), ...] from a watch's ``result_dict`` (ValueError naming the problem)."""
    try:
        out = []
        for i, t in enumerate(d["tracks"]):
            ts = np.asarray(t["t_s"], dtype=np.float64)
            xyz = np.asarray(t["xyz_robot"], dtype=np.float64).reshape(-1, 3)
            if ts.shape != (len(xyz),) or not (np.isfinite(ts).all()
                                               and np.isfinite(xyz).all()):
                raise ValueError(f"track {i}: times and positions do not match or are not "
                                 "finite")
            out.append((ts, xyz[:, 2]))
        return out
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"table watch result refused: {err}") from None
