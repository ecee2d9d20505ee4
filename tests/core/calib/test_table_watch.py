"""The table watch on a running rig (``core.calib.table_watch``): the simulated launcher's
shots in rendered images through the loop's vision and pose, the robot over CAN parked
low, simulated time; the table height from the bounces it saw."""

from __future__ import annotations

import numpy as np
import pytest
from live_rig import experiment_end, started_rig

from core.calib.table_height import table_height
from core.calib.table_watch import tracks_from_result, watch_pose
from core.config import load_config
from core.telemetry import (
    ApplyConfig,
    EStop,
    Mode,
    ResetFault,
    SetMode,
    StartTableWatch,
    StopExperiment,
    Telemetry,
)


@pytest.fixture
def cfg():
    c = load_config()
    c.table.z_surface_m = -0.12  # the physical table; the calibration believes -0.1503
    return c




def test_a_minute_watched_from_low_gives_the_physical_table(cfg):
    assert cfg.calibration.table_z_m == pytest.approx(-0.15, abs=1e-3)
    rt = started_rig(cfg)
    rt.handle(StartTableWatch(run_id=3, duration_s=60))
    with pytest.raises(ValueError, match="the table watch is running"):
        rt.handle(SetMode(mode=Mode.EKF))
    recs = rt.advance(30.0)
    # a config applied meanwhile rebuilds the loop: it goes on watching from low
    rt.handle(ApplyConfig(config=rt.cfg.model_dump()))
    recs += rt.advance(63.0)
    end = experiment_end(recs)
    assert end.experiment == "table_watch" and end.state == "done", end.error
    low = watch_pose(cfg.workspace)
    during = [r.robot_xyz for r in recs if isinstance(r, Telemetry) and r.robot_xyz
              and 10.0 < r.t_s < 60.0]
    assert np.abs(np.array(during) - low).max() < 0.01  # parked low all along
    after = [r for r in rt.advance(65.0) if isinstance(r, Telemetry) and r.robot_xyz]
    assert rt.status().mode == Mode.IDLE  # and back at the configured park
    assert np.abs(np.array(after[-1].robot_xyz) - cfg.workspace.park_xyz_m).max() < 0.01
    tracks = tracks_from_result(end.recording)
    assert len(tracks) > 15
    res = table_height(tracks, cfg.ball.radius_m)
    assert res.accepted, res.reason
    assert res.details["n_bounces"] >= 4
    assert res.value == pytest.approx(-0.12, abs=0.01)
    rt.stop()


def test_an_estop_or_a_stop_ends_it_and_the_robot_parks_where_configured(cfg):
    rt = started_rig(cfg)
    rt.handle(StartTableWatch(run_id=1, duration_s=30))
    rt.advance(3.0)
    rt.handle(EStop())
    end = experiment_end(rt.advance(3.5))
    assert end.state == "failed" and end.error == "emergency stop" and end.recording is None
    assert np.allclose(rt.loop.controller.park, cfg.workspace.park_xyz_m)
    with pytest.raises(ValueError, match="emergency stop"):
        rt.handle(StartTableWatch(run_id=2, duration_s=30))
    rt.handle(ResetFault())
    rt.handle(StartTableWatch(run_id=2, duration_s=30))
    rt.advance(5.0)
    rt.handle(StopExperiment())
    end = experiment_end(rt.advance(5.5))
    assert end.state == "stopped"
    assert np.allclose(rt.loop.controller.park, cfg.workspace.park_xyz_m)
    rt.stop()


@pytest.mark.parametrize("bad, why", [
    ({}, "tracks"),
    ({"tracks": [{"t_s": [0.0, 0.1], "xyz_robot": [[0, 1, 0]]}]}, "do not match"),
    ({"tracks": [{"t_s": [0.0], "xyz_robot": [[0, float("nan"), 0]]}]}, "not finite"),
])
def test_a_malformed_watch_result_is_refused_naming_the_problem(bad, why):
    with pytest.raises(ValueError, match=why):
        tracks_from_result(bad)


def test_a_camera_dropout_ends_it_saying_so_and_parks_where_configured(cfg):
    rt = started_rig(cfg)
    rt.handle(StartTableWatch(run_id=4, duration_s=30))
    rt.advance(3.0)
    rt.camera.inject_dropout(rt.clock.now(), rt.clock.now() + 5.0)
    end = experiment_end(rt.advance(5.0))
    assert end.state == "failed" and "camera dropout" in end.error
    assert end.recording is None
    assert np.allclose(rt.loop.controller.park, cfg.workspace.park_xyz_m)
    assert any("table watch failed: camera dropout" in f for f in rt.status().faults)
    rt.stop()


def test_it_needs_robot_feedback_and_a_config_applied_with_it_keeps_it_watching(cfg):
    from core.runtime import RigRuntime

    rt = RigRuntime(cfg, realtime=False, seed=1)
    rt.start()  # no robot report yet
    with pytest.raises(ValueError, match="no robot position feedback yet"):
        rt.handle(StartTableWatch(run_id=1, duration_s=30))
    rt.advance(1.0)
    rt.handle(SetMode(mode=Mode.EKF))
    rt.advance(2.0)
    # the watch and a config apply between the same two frames: the watch's idle (queued)
    # must not be lost to the rebuilt loop
    rt.handle(StartTableWatch(run_id=2, duration_s=30))
    rt.handle(ApplyConfig(config=rt.cfg.model_dump()))
    recs = rt.advance(6.0)
    assert rt.loop.mode == Mode.IDLE
    low = watch_pose(cfg.workspace)
    late = [r.robot_xyz for r in recs if isinstance(r, Telemetry) and r.robot_xyz
            and r.t_s > 4.0]
    assert np.abs(np.array(late) - low).max() < 0.01
    rt.stop()
