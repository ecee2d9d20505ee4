"""Test helpers for the live experiments on a running simulated rig (simulated time)."""

from __future__ import annotations

import cv2
import numpy as np

from core.runtime import RigRuntime
from core.telemetry import ExperimentRecord


def draw_orange_disc(img: np.ndarray, pose, xyz_camera, radius_m: float) -> None:
    """Draw a ball-coloured disc where a sphere of ``radius_m`` at ``xyz_camera`` (lens-
    relative, camera frame, m) images, by ``pose`` (a ``PoseEstimator``: its pixel and
    image distance; anti-aliased, 4 fractional bits)."""
    from core.sim.camera import BALL_BGR

    xyz = np.asarray(xyz_camera, dtype=np.float64)
    col, row = pose.pixel_of(xyz)
    r_px = pose.image_distance_px * radius_m / float(np.linalg.norm(xyz))
    cv2.circle(img, (round(col * 16), round(row * 16)), round(r_px * 16),
               tuple(int(v) for v in BALL_BGR), -1, cv2.LINE_AA, 4)


def started_rig(cfg, world=None, seed: int = 1) -> RigRuntime:
    """A started ``RigRuntime`` on simulated time, one second in (the robot reporting, the
    camera delivering); ``world`` None: the launcher's shots."""
    rt = RigRuntime(cfg, realtime=False, seed=seed, world=world)
    rt.start()
    rt.advance(1.0)
    return rt


def experiment_end(recs) -> ExperimentRecord:
    """The last end record (not running) of an experiment among ``recs``."""
    ends = [r for r in recs if isinstance(r, ExperimentRecord) and r.state != "running"]
    assert ends, "the experiment did not end"
    return ends[-1]


def swept(cfg, duration_s: float, run_id: int = 1) -> ExperimentRecord:
    """The end record of a marker sweep of ``duration_s`` on a started rig (no balls)."""
    from core.sim.world import World
    from core.telemetry import StartMarkerSweep

    rt = started_rig(cfg, World(cfg, gap_s=0.0))
    rt.handle(StartMarkerSweep(run_id=run_id, duration_s=duration_s))
    try:
        return experiment_end(rt.advance(1.0 + duration_s + 1.0))
    finally:
        rt.stop()
