"""The loop's track log (``core.track_log``): per ball, the measured centres in time order,
bounded in balls and points; and the loop keeps one across balls, mode switches and config
applies."""

from __future__ import annotations

import numpy as np

from core.track_log import TrackLog


def test_balls_are_split_where_the_loop_says_and_kept_in_time_order():
    log = TrackLog()
    log.add(0.00, [0.0, 2.0, 0.1])
    log.add(0.02, [0.0, 1.9, 0.1])
    log.add(0.02, [0.0, 1.8, 0.1])  # not after the previous: not a new point
    log.new_ball()
    log.add(1.00, [0.1, 2.0, 0.2])
    log.add(1.02, [np.nan, 1.9, 0.2])  # not a measurement
    tr = log.tracks()
    assert [t.ball for t in tr] == [1, 2]
    assert tr[0].t_s == [0.0, 0.02] and tr[0].xyz_robot[1] == (0.0, 1.9, 0.1)
    assert tr[1].t_s == [1.0]
    tr[0].t_s.append(9.0)  # a copy: the log is not changed through it
    assert log.tracks()[0].t_s == [0.0, 0.02]
    assert [t.ball for t in log.tracks(since_s=0.5)] == [2] and log.count(0.5) == 1
    assert log.count() == 2


def test_the_newest_balls_and_the_first_points_of_each_are_kept():
    log = TrackLog(max_balls=3, max_points=4)
    for b in range(5):
        log.new_ball()
        for k in range(10):
            log.add(b + 0.02 * k, [0.0, 2.0 - 0.1 * k, 0.1])
    tr = log.tracks()
    assert len(log) == 3 and [t.ball for t in tr] == [3, 4, 5]
    assert all(len(t.t_s) == 4 for t in tr)


def test_the_loop_logs_what_it_feeds_its_predictor(rig):
    from core.config import RigConfig
    from core.runtime import RigRuntime
    from core.sim.launcher import Launcher
    from core.sim.world import World
    from core.telemetry import ApplyConfig, Mode, SetMode

    shot = Launcher(rig, 11).tracks(1)[0]
    world = World(rig, gap_s=0.0)
    world.add_track(shot, t_start_s=0.3)
    rt = RigRuntime(rig, realtime=False, seed=1, world=world, mode=Mode.EKF)
    with rt:
        rt.advance(0.6)
        rt.handle(SetMode(mode=Mode.POLY))
        cfg = RigConfig.model_validate(rig.model_dump())
        cfg.tracer.max_chi2 = rig.tracer.max_chi2 * 1.01
        rt.handle(ApplyConfig(config=cfg.model_dump()))
        rt.advance(world.balls[0].crossing.t_s + 0.1)
        tr = rt.loop.track_log.tracks()
    # one ball, through a config apply; the mode switch starts a new ball (the predictor
    # starts afresh), and images measured late (a trace's backlog) land in that one
    assert [t.ball for t in tr] == [1, 2]
    t = np.array([*tr[0].t_s, *tr[1].t_s])
    xyz = np.array([*tr[0].xyz_robot, *tr[1].xyz_robot])
    assert len(t) > 10 and np.all(np.diff(t) > 0)
    # the measured ball (robot frame) follows the true one
    true = np.array([world.balls[0].state_at(ti)[0] for ti in t])
    assert np.median(np.abs(xyz[:, 2] - true[:, 2])) < 0.02
    assert np.median(np.abs(xyz[:, 1] - true[:, 1])) < 0.1
