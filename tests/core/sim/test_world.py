"""The simulated world: ball schedule, SceneSource look-ups, truth scoring."""

from __future__ import annotations

import numpy as np
import pytest

from core.io.tracks import Track
from core.sim.world import Ball, World, first_crossing


def _line_track(tid=0, x=0.1, z=0.2, vy=-5.0, y0=2.0, n=200, rate=200.0):
    t = np.arange(n) / rate
    xyz = np.column_stack([np.full(n, x), y0 + vy * t, np.full(n, z)])
    return Track(tid, t, xyz)


class _FakeRobot:
    """A robot that stands still at a known place (the world only reads its history)."""

    def __init__(self, paddle):
        self.p = np.asarray(paddle, dtype=float)

    def paddle_at(self, t):
        return self.p

    def lens_at(self, t):
        return self.p + np.array([0, 0, 0.12])

    def lens_vel_at(self, t):
        return np.zeros(3)


def test_first_crossing_interpolates():
    t = np.array([0.0, 1.0])
    c = first_crossing(t, np.array([[0, 1.0, 0], [1.0, -1.0, 2.0]]))
    assert c.t_s == pytest.approx(0.5) and c.x_m == pytest.approx(0.5)
    assert first_crossing(t, np.array([[0, 1.0, 0], [0, 2.0, 0]])) is None


def test_schedule_and_scene_source(rig):
    w = World(rig, gap_s=1.0)
    b0 = w.add_track(_line_track(7))
    b1 = w.add_track(_line_track(8, x=-0.3))
    assert b0.t_start_s == pytest.approx(1.0)
    assert b1.t_start_s == pytest.approx(b0.t_end_s + 1.0)
    assert w.ball_at(0.5) is None
    pos, vel = w.ball_at(1.1)
    assert pos == pytest.approx([0.1, 2.0 - 0.5, 0.2])
    assert vel == pytest.approx([0.0, -5.0, 0.0])
    assert w.ball_at(b1.t_start_s + 0.01)[0][0] == pytest.approx(-0.3)
    # without a robot the camera sits at the park position
    assert w.lens_at(0.0) == pytest.approx(np.add(rig.workspace.park_xyz_m, [0, 0, 0.12]))
    assert b0.crossing.t_s == pytest.approx(1.4, abs=1e-6)
    assert b0.source_id == 7


def test_scoring_hit_miss_unreachable(rig):
    w = World(rig, robot=_FakeRobot([0.1, 0.0, 0.25]), gap_s=0.0)
    w.add_track(_line_track(0, x=0.1, z=0.2))  # within 5 cm: hit
    w.add_track(_line_track(1, x=0.3, z=0.2))  # 20 cm off: miss
    w.add_track(_line_track(2, x=0.9, z=0.2))  # outside the workspace
    scores = w.due_scores(100.0)
    assert [s.hit for s in scores] == [True, False, False]
    assert [s.reachable for s in scores] == [True, True, False]
    assert scores[0].dz_m == pytest.approx(0.05)
    assert w.due_scores(200.0) == []  # each ball once


def test_pruning_forgets_the_scored_balls_too(rig):
    """A booth day: the set of scored ball ids is pruned with the balls (it only grew)."""
    w = World(rig, robot=_FakeRobot([0.1, 0.0, 0.25]), gap_s=0.0)
    for i in range(30):
        w.add_track(_line_track(i, x=0.1, z=0.2))
    assert len(w.due_scores(1e4)) == 30 and len(w._scored) == 30
    w.prune(1e4)
    assert w.balls == [] and len(w._scored) == 0
    assert w.due_scores(2e4) == []


def test_a_crossing_older_than_the_robots_history_is_not_scored(rig):
    """A process paused past a crossing (SIGSTOP, a debugger) used to take the loop down
    with the robot model's "older than the kept history" error."""
    from core.sim.robot import RobotModel

    robot = RobotModel(rig, t0_s=0.0)
    w = World(rig, robot=robot, gap_s=0.0)
    w.add_track(_line_track(0))
    robot.advance(30.0)                       # far beyond the crossing at 0.4 s
    with pytest.raises(ValueError, match="older than the kept history"):
        robot.paddle_at(0.4)
    assert w.due_scores(30.0) == [] and w.unscored == [0]
    assert w.due_scores(31.0) == []           # once


def test_the_lens_ahead_of_a_lagging_robot_model_is_its_newest(rig):
    """Real time on a starved host: the camera asks for a capture time the robot node's
    thread has not simulated yet; the frame shows the newest lens, not a camera fault."""
    from core.sim.robot import RobotModel

    robot = RobotModel(rig, t0_s=0.0)
    w = World(rig, robot=robot, gap_s=0.0)
    robot.advance(1.0)
    with pytest.raises(ValueError, match="ahead of the model"):
        robot.lens_at(1.2)
    assert w.lens_at(1.2) == pytest.approx(robot.lens_at(1.0))
    assert w.lens_vel_at(1.2) == pytest.approx(robot.lens_vel_at(1.0))
    assert w.lens_behind == 2 and w.lens_at(0.5) == pytest.approx(robot.lens_at(0.5))


def test_feed_keeps_serving_balls(rig):
    calls = []

    def feed(n):
        calls.append(n)
        return [_line_track(len(calls))]

    w = World(rig, feed=feed, gap_s=0.5, horizon_s=3.0)
    assert w.ball_at(0.0) is None
    assert len(w.balls) >= 3
    later = w.active_ball(20.0)
    assert later is not None or w.balls[-1].t_end_s > 20.0
    w.prune(15.0)
    assert all(b.t_end_s >= 15.0 for b in w.balls)


def test_bad_samples_refused():
    with pytest.raises(ValueError, match="increasing"):
        Ball(0, np.array([0.0, 0.0]), np.zeros((2, 3)), 0.0)


# --------------------------------------------------------------------------- the hit criterion
# SPEC section 2: at t*, when the TRUE ball centre crosses Y = 0, the ACTUAL paddle centre
# is within max(|dx|, |dz|) <= 0.10 m (half the 0.20 m paddle) of it.
PADDLE = (0.1, 0.0, 0.25)


@pytest.mark.parametrize("dx, dz, hit", [
    (0.099, 0.0, True), (-0.099, 0.0, True), (0.101, 0.0, False), (-0.101, 0.0, False),
    (0.0, 0.099, True), (0.0, -0.099, True), (0.0, 0.101, False), (0.0, -0.101, False),
    # the max-norm: 0.09 on both axes is a hit although the Euclidean distance is 0.127
    (0.09, 0.09, True), (-0.09, 0.09, True), (0.09, -0.09, True),
    (0.101, 0.05, False), (0.05, -0.101, False),
])
def test_hit_is_the_max_norm_within_half_the_020_m_paddle(rig, dx, dz, hit):
    assert rig.paddle.half_size_m == pytest.approx(0.10)
    w = World(rig, robot=_FakeRobot(PADDLE), gap_s=0.0)
    # the ball crosses Y = 0 at (paddle - (dx, dz)): the paddle is (dx, dz) off it
    w.add_track(_line_track(0, x=PADDLE[0] - dx, z=PADDLE[2] - dz))
    (s,) = w.due_scores(100.0)
    assert s.dx_m == pytest.approx(dx, abs=1e-9) and s.dz_m == pytest.approx(dz, abs=1e-9)
    assert s.hit is hit


class _MovingRobot:
    """A robot sweeping along X at 4 m/s (0.20 m in 50 ms) whose actual paddle is at
    ``x_at_t_star`` at ``t_star``; its setpoint and reported position are somewhere else
    (the score must read neither)."""

    def __init__(self, t_star, x_at_t_star, z):
        self.t_star, self.x0, self.z = t_star, x_at_t_star, z

    def paddle_at(self, t):
        return np.array([self.x0 + 4.0 * (t - self.t_star), 0.0, self.z])

    def lens_at(self, t):
        return self.paddle_at(t) + np.array([0, 0, 0.12])

    def lens_vel_at(self, t):
        return np.array([4.0, 0.0, 0.0])

    # the setpoint and the (delayed) feedback: 0.5 m away from the actual paddle
    setpoint_xyz = np.array([0.6, 0.0, 0.25])
    feedback_xyz = np.array([-0.4, 0.0, 0.25])

    def feedback_at(self, t):
        return self.feedback_xyz


def test_hit_reads_the_actual_paddle_at_the_true_crossing_time(rig):
    # on the ball exactly at t*, 0.20 m off it 50 ms before and after: a hit
    w = World(rig, gap_s=0.0)
    b = w.add_track(_line_track(0, x=0.1, z=0.2))
    t_star = b.crossing.t_s
    w.attach_robot(_MovingRobot(t_star, 0.1, 0.2))
    (s,) = w.due_scores(100.0)
    assert s.crossing.t_s == pytest.approx(0.4, abs=1e-9)
    assert s.paddle_xyz == pytest.approx([0.1, 0.0, 0.2], abs=1e-9)
    assert s.hit and s.dx_m == pytest.approx(0.0, abs=1e-9)
    # on the ball 50 ms before t* (and gone 0.20 m past it by t*): a miss
    w = World(rig, gap_s=0.0)
    b = w.add_track(_line_track(0, x=0.1, z=0.2))
    w.attach_robot(_MovingRobot(b.crossing.t_s, 0.1 + 0.2, 0.2))
    (s,) = w.due_scores(100.0)
    assert not s.hit and s.dx_m == pytest.approx(0.2, abs=1e-9)


def test_a_bounce_inside_a_sample_interval_is_not_a_chord():
    """The chord across the sample interval holding a bounce floated the ball up to 11 mm
    above the table (one frame of about a quarter of the shots) and gave the blur a
    vertical velocity off by up to 9 m/s; now it meets the table at the contact."""
    from core.config import RigConfig
    from core.sim.launcher import Launcher, shot_track

    launcher = Launcher(RigConfig(), 3)
    z_err, vz_err = [], []
    for i, shot in enumerate(launcher.shots(40)):
        traj = launcher.trajectory(shot)
        track = shot_track(i, traj)
        ball = Ball(i, track.t_s, track.xyz_m, 0.0)
        tb = traj.bounces[0].t_s
        for t in np.linspace(tb - 0.01, tb + 0.01, 201):
            if track.t_s[0] <= t <= track.t_s[-1]:
                p, v = ball.state_at(t)
                st = traj.state_at(t)
                z_err.append(abs(p[2] - st.pos_m[2]))
                vz_err.append(abs(v[2] - st.vel_mps[2]))
    assert max(z_err) < 0.0015
    assert np.percentile(vz_err, 95) < 0.2  # all but the instants about the contact
