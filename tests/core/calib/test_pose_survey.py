"""The pose survey on a running rig (``core.calib.pose_survey``): the simulated rig's
rendered images through the still-ball measurement, its robot over CAN, simulated time."""

from __future__ import annotations

import re

import numpy as np
import pytest
from live_rig import experiment_end, started_rig

from core.calib.paddle_offset import paddle_offset
from core.calib.pose_survey import SurveyResult
from core.config import load_config
from core.sim.world import World
from core.telemetry import EStop, StartPoseSurvey, StopExperiment

BALL = np.array([0.05, 1.1, 0.30])  # a fixture at a surveyed place (robot frame)
POSES = [[0.0, 0.0, 0.2], [0.1, 0.0, 0.15], [-0.1, 0.0, 0.25], [0.05, 0.0, 0.1]]
DECOY = BALL + np.array([-0.13, -0.20, 0.17])  # another still orange object, nearer, higher


@pytest.fixture
def cfg():
    c = load_config()
    c.camera.lens_offset_m = (0.01, -0.02, 0.13)  # the physical camera, off the nominal
    return c


def _rig(cfg, ball=True):
    world = World(cfg, gap_s=0.0)
    if ball:
        world.hang_ball(BALL, 0.0, 120.0)
    return started_rig(cfg, world, seed=2)


def test_the_survey_visits_the_poses_and_finds_the_physical_camera_offset(cfg):
    rt = _rig(cfg)
    rt.handle(StartPoseSurvey(run_id=4, poses=POSES, settle_s=0.5, frames=8))
    end = experiment_end(rt.advance(20.0))
    assert end.experiment == "pose_survey" and end.state == "done", end.error
    res = SurveyResult.from_dict(end.recording)
    assert [p.target_xyz for p in res.poses] == POSES
    assert np.abs(res.robot() - np.array(POSES)).max() < 0.01  # it went there
    assert all(p.n_frames == 8 for p in res.poses)
    off = paddle_offset(BALL, res.robot(), res.measured())
    assert off.accepted
    assert np.abs(np.asarray(off.value) - np.asarray(cfg.camera.lens_offset_m)).max() < 0.01
    assert rt.status().mode.value == "idle"
    rt.stop()


def test_no_ball_a_pose_out_of_reach_or_an_estop_end_it_with_why(cfg):
    rt = _rig(cfg, ball=False)
    rt.handle(StartPoseSurvey(run_id=1, poses=POSES[:2], settle_s=0.2, frames=3))
    end = experiment_end(rt.advance(10.0))
    assert end.state == "failed" and "no ball seen at pose 0" in end.error
    with pytest.raises(ValueError, match="outside the workspace"):
        rt.handle(StartPoseSurvey(run_id=2, poses=[[0.0, 0.0, 5.0]]))
    rt.handle(StartPoseSurvey(run_id=3, poses=POSES, settle_s=0.2, frames=3))
    with pytest.raises(ValueError, match="the pose survey is already running"):
        rt.handle(StartPoseSurvey(run_id=3, poses=POSES))
    rt.advance(10.5)
    rt.handle(EStop())
    end = experiment_end(rt.advance(11.0))
    assert end.state == "failed" and end.error == "emergency stop"
    rt.stop()


def test_a_pose_on_the_edge_of_the_workspace_keeps_the_paddle_inside(cfg):
    """The survey sends its poses itself (the loop's step is off), through the response
    governor too: the under-damped robot's overshoot would take the paddle ~0.1 m past a
    pose on the edge of the box."""
    rt = _rig(cfg, ball=False)
    x_max = cfg.workspace.x_max_m
    t0 = rt.clock.now()
    rt.handle(StartPoseSurvey(run_id=5, poses=[[x_max, 0.0, 0.2]], settle_s=1.5, frames=3))
    rt.advance(t0 + 2.0)
    ts = np.arange(t0, rt.node.model.t_s, 0.002)
    xs = np.array([rt.node.model.paddle_at(t)[0] for t in ts])
    assert xs.max() > x_max - 0.01        # it went there ...
    assert xs.max() <= x_max + 0.004      # ... and not past the edge
    rt.stop()


def test_an_orange_object_in_the_hall_is_not_taken_for_the_ball_after_a_long_move():
    """Started 2.3 s into seed 1's hall (the default rig, the ball 1 m in front of the lens
    at park), the long move to the fourth pose takes the ball's image out of the meter's
    window while an orange object is in view; searched afresh, that object was taken for
    the ball (one pose 24 cm deep, the offset refused at 95 mm rms). The ball's position
    expected from the robot's move keeps the ball."""
    from core.calib.paddle_offset import SURVEY_POSES_M

    cfg = load_config()
    ball = (np.asarray(cfg.workspace.park_xyz_m) + np.asarray(cfg.calibration.lens_offset_m)
            + [0.0, 1.0, 0.0])
    world = World(cfg, gap_s=0.0)
    world.hang_ball(ball, 0.0, 120.0)
    rt = started_rig(cfg, world, seed=1)
    rt.advance(2.3)
    rt.handle(StartPoseSurvey(run_id=1, poses=[list(p) for p in SURVEY_POSES_M],
                              settle_s=1.0, frames=15))
    try:
        end = experiment_end(rt.advance(40.0))
    finally:
        rt.stop()
    assert end.state == "done", end.error
    res = SurveyResult.from_dict(end.recording)
    off = paddle_offset(ball, res.robot(), res.measured())
    assert off.accepted, off.reason
    assert np.abs(np.asarray(off.value) - np.asarray(cfg.camera.lens_offset_m)).max() < 0.01


def _survey_end(cfg, seed: int, ball=BALL, hang_s: float = 120.0, frames: int = 15,
                until_s: float = 30.0, **start):
    """The end record of a survey of POSES on a started rig (``seed``) with the ball hung
    at ``ball`` for ``hang_s`` (``start``: more StartPoseSurvey fields)."""
    world = World(cfg, gap_s=0.0)
    world.hang_ball(np.asarray(ball, dtype=np.float64), 0.0, hang_s)
    rt = started_rig(cfg, world, seed=seed)
    rt.handle(StartPoseSurvey(run_id=1, poses=POSES, settle_s=0.5, frames=frames, **start))
    try:
        return experiment_end(rt.advance(until_s))
    finally:
        rt.stop()


def test_a_ball_gone_after_the_first_pose_fails_the_survey_saying_so(cfg):
    end = _survey_end(cfg, 2, hang_s=3.0, frames=8, until_s=20.0)
    assert end.state == "failed"
    assert "where the first pose saw it" in end.error and "pose 0" not in end.error


def _occluded_survey(cfg, occlusion_rate: float, seed: int):
    """The survey's end record with foreground objects starting to hide part of the ball
    in ``occlusion_rate`` of the images (2-5 images each), 15 whole images per pose."""
    cfg.sim.camera.occlusion_rate = occlusion_rate
    return _survey_end(cfg, seed)


def test_images_with_the_ball_part_hidden_are_left_out_of_the_poses(cfg):
    """Occlusions in 30 % of the images (15x the rig's): a part-hidden ball reads 6-22 cm
    deep, and at seed 4 they hid the ball in more than half of some pose's first 15 images,
    so the median of those (the survey before) was refused (35 mm of scatter, Y 13 mm
    off). Its images are told by their smaller ball area and left out."""
    end = _occluded_survey(cfg, 0.3, seed=4)
    assert end.state == "done", end.error
    res = SurveyResult.from_dict(end.recording)
    assert all(p.n_frames == 15 for p in res.poses)
    assert sum(p.n_hidden for p in res.poses) >= 15
    off = paddle_offset(BALL, res.robot(), res.measured())
    assert off.accepted and off.quality < 0.006
    assert np.abs(np.asarray(off.value) - np.asarray(cfg.camera.lens_offset_m)).max() < 0.01


def test_a_far_ball_whose_area_jitters_more_is_not_taken_for_hidden(cfg):
    """At 2.8 m the whole ball's area jitters by 1-1.6 % from image to image; a fixed 2 %
    tolerance (under 2 sigma from the third-largest) took most images for part-hidden and
    failed pose 3 ("whole in only 14 of 90 images"). The tolerance follows the jitter."""
    end = _survey_end(cfg, 1, ball=BALL + np.array([0.0, 1.7, 0.0]))
    assert end.state == "done", end.error
    assert sum(p.n_hidden for p in SurveyResult.from_dict(end.recording).poses) <= 2


def test_a_ball_hidden_in_most_images_fails_the_pose_saying_so(cfg):
    end = _occluded_survey(cfg, 1.0, seed=1)
    assert end.state == "failed"
    assert re.search(r"the ball at pose \d was whole in only \d+ of \d+ images", end.error)
    assert "something in front of it" in end.error


def test_a_robot_fault_ends_it_at_once_naming_the_fault(cfg):
    """The robot brakes and holds on a fault: the survey ends then, naming it, instead of
    waiting out the pose's timeout and blaming the pose."""
    from core.io.can_protocol import FaultCode

    rt = _rig(cfg)
    rt.handle(StartPoseSurvey(run_id=6, poses=POSES, settle_s=0.5, frames=8))
    rt.advance(2.0)
    rt.node._set_fault(FaultCode.LIMIT_VIOLATION, 2.0)
    try:
        end = experiment_end(rt.advance(2.5))
    finally:
        rt.stop()
    assert end.state == "failed" and end.recording is None
    assert "LIMIT_VIOLATION" in end.error and "run the pose survey again" in end.error


def test_a_stop_ends_it_without_a_result_to_use(cfg):
    rt = _rig(cfg)
    rt.handle(StartPoseSurvey(run_id=5, poses=POSES, settle_s=0.5, frames=8))
    rt.advance(2.0)
    rt.handle(StopExperiment())
    end = experiment_end(rt.advance(2.2))
    assert end.state == "stopped"
    assert len(SurveyResult.from_dict(end.recording).poses) < len(POSES)
    rt.stop()


def test_a_mangled_result_is_refused():
    with pytest.raises(ValueError, match="pose survey result refused"):
        SurveyResult.from_dict({"poses": [{"target_xyz": [0, 0, "x"], "robot_xyz": [0, 0, 0],
                                           "measured_xyz_camera": [0, 1, 0], "n_frames": 3}]})
    with pytest.raises(ValueError, match="pose survey result refused"):
        SurveyResult.from_dict({})


def test_forward_moves_of_the_still_ball_find_the_physical_optical_axis():
    """The live optical-axis procedure's survey (FORWARD_MOVE_POSES_M) on the simulated rig:
    rendered images through the still-ball measurement, the robot over CAN; the physical
    camera's CCD is rotated otherwise than the calibration believes."""
    from core.calib.optical_axis import FORWARD_MOVE_POSES_M, optical_axis_from_forward_moves
    from core.sim.camera import image_centre, optical_axis_pixel

    c = load_config()
    c.camera.ccd_rot_z_deg, c.camera.ccd_rot_x_deg = 1.0, 6.0
    truth = np.array(optical_axis_pixel(c.camera)) - np.array(image_centre(c.camera))
    assert np.linalg.norm(truth - np.array(c.calibration.optical_axis_px)) > 20
    world = World(c, gap_s=0.0)
    lens = np.asarray(c.workspace.park_xyz_m) + np.asarray(c.camera.lens_offset_m)
    world.hang_ball(lens + np.array([0.0, 1.0, 0.0]), 0.0, 120.0)
    rt = started_rig(c, world, seed=2)
    rt.handle(StartPoseSurvey(run_id=7, poses=[list(p) for p in FORWARD_MOVE_POSES_M],
                              settle_s=1.0, frames=15))
    end = experiment_end(rt.advance(30.0))
    rt.stop()
    assert end.state == "done", end.error
    res = SurveyResult.from_dict(end.recording)
    px = np.array([p.measured_px for p in res.poses])
    cam, cal = c.camera, c.calibration
    out = optical_axis_from_forward_moves(res.robot(), px, res.measured()[:, 1], cam.width_px,
                                          cam.height_px, cal.image_distance_px, cal.kappa)
    assert out.accepted, out.reason
    assert np.linalg.norm(np.array(out.value) - truth) < 1.5


def _survey_beside_a_still_decoy(cfg, ball_xyz_m):
    """Run a survey on drawn images: the still ball at BALL and, nearer and higher in the
    image (the meter's first find), another still orange object; the robot is where it was
    sent at once. The survey's (robot, measured) and its end."""
    from live_rig import draw_orange_disc

    from core.calib.pose_survey import LivePoseSurvey
    from core.frames import Frame, RobotState
    from core.pose.monocular import PoseEstimator
    from core.vision.classify import HsvThreshold

    lens = np.asarray(cfg.camera.lens_offset_m)  # the physical camera's
    pose = PoseEstimator(cfg)
    classifier = HsvThreshold(tuple(cfg.vision.hsv_lo), tuple(cfg.vision.hsv_hi))
    r = np.asarray(cfg.workspace.park_xyz_m, dtype=np.float64)
    sv = LivePoseSurvey(cfg, POSES, 0.2, 5, classifier, RobotState(0.0, r.copy()), 0.0,
                        ball_xyz_m=ball_xyz_m)
    t, dt = 0.0, 0.02
    while sv.running and t < 30.0:
        t += dt
        img = np.full((cfg.camera.height_px, cfg.camera.width_px, 3), 70, np.uint8)
        for xyz in (BALL, DECOY):
            draw_orange_disc(img, pose, xyz - lens - r, cfg.ball.radius_m)
        out = sv.tick(t, [Frame(img, t, round(t / dt))], RobotState(t, r.copy()))
        if out:
            r = np.asarray(out[-1][1], dtype=np.float64)
    return sv


def test_the_operators_ball_position_tells_the_first_pose_which_orange_object_is_the_ball(
        cfg):
    """Without it, the first pose takes whichever orange set the meter finds first; the
    other object hangs still too, so every pose follows it (the offset comes out wrong by
    the two objects' distance, with no scatter to refuse it). With ``ball_xyz_m`` (and the
    nominal offset, 2 cm off the physical one) every pose measures the ball. (Compared
    across the image, r + m = the object less the lens offset: the drawn discs image a
    sphere's size only roughly, so depth is left out.)"""
    lens = np.asarray(cfg.camera.lens_offset_m)
    lateral = [0, 2]
    blind = _survey_beside_a_still_decoy(cfg, None)
    assert blind.state == "done", blind.error
    rm = blind.result.robot() + blind.result.measured()
    assert np.abs(rm - (DECOY - lens))[:, lateral].max() < 0.01  # the other object

    told = _survey_beside_a_still_decoy(cfg, BALL)
    assert told.state == "done", told.error
    rm = told.result.robot() + told.result.measured()
    assert np.abs(rm - (BALL - lens))[:, lateral].max() < 0.01  # the ball, at every pose


def test_a_ball_position_far_from_the_ball_fails_the_first_pose_naming_it(cfg):
    sv = _survey_beside_a_still_decoy(cfg, BALL + np.array([0.4, 0.0, 0.0]))
    assert sv.state == "failed"
    assert "no ball seen at pose 0 within 15 cm" in sv.error and "ball_xyz_m" in sv.error


def test_a_ball_position_off_within_its_gate_finds_the_ball(cfg):
    """The first pose's gate about the operator's ball position is 15 cm + 10 %: the
    meter's window holds every ball it lets in. It was a fixed 160 px, 10 cm at 1.1 m,
    and a ball position 10 cm off sideways failed the first pose ("no ball seen")."""
    offsets = []
    for d in ([0.0, 0.0, 0.0], [0.10, 0.0, 0.0], [0.0, 0.0, 0.18]):
        end = _survey_end(cfg, 2, frames=8, until_s=20.0, ball_xyz_m=list(BALL + d))
        assert end.state == "done", (d, end.error)
        res = SurveyResult.from_dict(end.recording)
        offsets.append(paddle_offset(BALL, res.robot(), res.measured()).value)
    # the same measurement whatever the hint (it only picks the ball)
    np.testing.assert_allclose(offsets[1:], [offsets[0]] * 2, atol=0.001)

