"""Test helpers for the live experiments on a running simulated rig (simulated time)."""

from __future__ import annotations

from core.runtime import RigRuntime
from core.telemetry import ExperimentRecord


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
