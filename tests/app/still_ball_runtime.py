"""The real ``core.runtime.RigRuntime`` on the simulated rig with the identification's
set-up (tests only): a ball hanging still 1 m in front of the lens at the park position
instead of the launcher's shots. Named by ``Supervisor(runtime_path=...)`` so the loop
process builds it."""

from __future__ import annotations

import numpy as np

from core.runtime import RigRuntime
from core.sim.world import World


class StillBallRuntime(RigRuntime):
    def __init__(self, cfg, **kw) -> None:
        super().__init__(cfg, **kw)
        lens = np.asarray(cfg.workspace.park_xyz_m) + np.asarray(cfg.calibration.lens_offset_m)
        self.world = World(cfg, gap_s=0.0)
        self.world.hang_ball(lens + np.array([0.0, 1.0, 0.0]), self.clock.now(), 3600.0)
