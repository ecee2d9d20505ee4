"""The loop as a pure step function: stages, garbage frames, mode/tracer switches, a ball."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from core.config import TracerConfig
from core.frames import Frame, RobotState
from core.loop import STAGES, ControlLoop
from core.predict.bounce_learning import table_priors
from core.sim.camera import CameraRenderer
from core.sim.launcher import Launcher
from core.sim.world import World
from core.telemetry import Mode


def _park_state(rig, t):
    return RobotState(t_s=t, xyz_robot=np.array(rig.workspace.park_xyz_m))


def _rendered_frames(rig, world, ball, ren):
    """(Frame, delivery time) of every image the camera delivers before the ball crosses."""
    period, lat = rig.camera.frame_period_s, rig.camera.latency_s
    k = 0
    while k * period + lat < ball.crossing.t_s:
        tc, td = k * period, k * period + lat
        st = world.ball_at(tc)
        img, _ = ren.render(None if st is None else st[0], world.lens_at(tc), tc,
                            None if st is None else st[1], world.lens_vel_at(tc))
        yield Frame(img, tc, k, td), td
        k += 1


def _blank(rig, t, seq=0):
    img = np.zeros((rig.camera.height_px, rig.camera.width_px, 3), np.uint8)
    return Frame(image=img, t_capture_s=t, seq=seq, t_delivered_s=t)


@pytest.mark.parametrize("bad, why", [
    (lambda rig: Frame(np.zeros((10, 10, 3), np.uint8), 0.9, 1), "image is 10x10"),
    (lambda rig: Frame(np.zeros((480, 640, 3), np.float32), 0.9, 1), "uint8"),
    (lambda rig: Frame(None, 0.9, 1), "not an array"),
    (lambda rig: Frame(np.zeros((480, 640, 3), np.uint8), float("nan"), 1), "finite"),
    (lambda rig: Frame(np.zeros((480, 640, 3), np.uint8), 0.0, 1), "stale"),
    (lambda rig: Frame(np.zeros((480, 640, 3), np.uint8), 0.9, None), "seq None"),
])
def test_garbage_frames_give_a_fault_not_an_exception(rig, bad, why):
    loop = ControlLoop(rig, mode=Mode.KALMAN)
    out = loop.step(bad(rig), _park_state(rig, 1.0), 1.0)
    assert any(why in f for f in out.telemetry.faults), out.telemetry.faults
    assert out.setpoint is not None  # the loop keeps commanding the (parked) robot
    assert not out.telemetry.focus


def test_a_failing_controller_gives_a_fault_and_the_last_setpoint(rig, monkeypatch):
    loop = ControlLoop(rig, mode=Mode.TRACKING)
    first = loop.step(_blank(rig, 0.98), _park_state(rig, 1.0), 1.0).setpoint
    monkeypatch.setattr(loop.controller, "_tracking",
                        lambda inp: np.array([np.inf, 1.0, 0.0]))  # gains that overflowed
    for k in range(3):
        t = 1.02 + 0.02 * k
        out = loop.step(_blank(rig, t - 0.02, seq=k + 1), _park_state(rig, t), t)
        assert any(f.startswith("control: ValueError: setpoint x is infinite")
                   and "holding the last setpoint" in f for f in out.telemetry.faults)
        assert out.setpoint.as_array() == pytest.approx(first.as_array())
        assert out.hit is None


def test_nan_robot_feedback_is_ignored(rig):
    loop = ControlLoop(rig)
    out = loop.step(None, RobotState(t_s=0.1, xyz_robot=np.array([np.nan, 0, 0])), 0.1)
    assert any("robot" in f for f in out.telemetry.faults)


@pytest.mark.parametrize("state, why", [
    (RobotState(t_s=0.2, xyz_robot=["a", "b", "c"]), "not numeric"),
    (RobotState(t_s=0.2, xyz_robot=np.array([0.1, 0.2])), "shape (2,)"),
    (RobotState(t_s=float("nan"), xyz_robot=np.zeros(3)), "non-finite"),
    (RobotState(t_s=100.0, xyz_robot=np.zeros(3)), "ahead of the loop clock"),
    (RobotState(t_s=0.05, xyz_robot=np.array([0.5, 0.0, 0.5])), "older than the newest"),
])
def test_unusable_robot_feedback_is_refused_and_the_newest_kept(rig, state, why):
    loop = ControlLoop(rig)
    loop.step(None, RobotState(t_s=0.1, xyz_robot=np.array([0.1, 0.0, 0.2])), 0.1)
    out = loop.step(None, state, 0.2)
    assert any(why in f for f in out.telemetry.faults), out.telemetry.faults
    assert out.telemetry.robot_xyz is None                   # not used as the position
    assert loop.history.span == (0.1, 0.1)                   # and not in the history
    # a good report later is taken as before (a future stamp did not close the history)
    out = loop.step(None, RobotState(t_s=0.22, xyz_robot=np.array([0.1, 0.0, 0.25])), 0.22)
    assert not out.telemetry.faults and loop.history.span == (0.1, 0.22)


def test_a_frame_captured_before_the_last_one_is_refused(rig):
    loop = ControlLoop(rig, mode=Mode.KALMAN)
    st = _park_state(rig, 1.0)
    assert not loop.step(_blank(rig, 0.98, seq=4), st, 1.0).telemetry.faults
    for t, seq in ((0.96, 5), (0.98, 6)):                    # older, and the same again
        out = loop.step(_blank(rig, t, seq=seq), st, 1.01)
        assert any("not after the previous frame" in f for f in out.telemetry.faults)
        assert out.telemetry.seq == 4
    out = loop.step(_blank(rig, np.float32(1.0), seq=7), st, 1.02)   # numpy scalars are fine
    assert not out.telemetry.faults and out.telemetry.seq == 7


def test_mode_and_tracer_take_effect_on_the_next_step(rig):
    loop = ControlLoop(rig)
    loop.set_mode(Mode.TRACKING)
    assert loop.mode == Mode.IDLE
    new = TracerConfig(max_chi2=1.0)
    loop.set_tracer(new)
    assert loop.vision.tracer_config.max_chi2 == rig.tracer.max_chi2
    out = loop.step(_blank(rig, 0.02, 1), _park_state(rig, 0.02), 0.02)
    assert out.telemetry.mode == Mode.TRACKING
    assert loop.vision.tracer_config.max_chi2 == 1.0


def test_the_table_bounce_learned_survives_a_mode_switch(rig):
    """What the EKF learned about the table is the loop's: kalman and back to ekf (a booth
    operator's switch) builds a new filter that starts from it."""
    loop = ControlLoop(rig, mode=Mode.EKF)
    loop.apply_pending()
    learned = loop.bounce_learning
    learned.add(0.84, 0.27)
    loop.set_mode(Mode.KALMAN)
    loop.apply_pending()
    loop.set_mode(Mode.EKF)
    loop.apply_pending()
    assert loop.bounce_learning is learned
    assert loop.predictor.bounce_parameters() == (*learned.estimate(table_priors(rig)), 1)


def test_stage_timings_reported(rig):
    loop = ControlLoop(rig, mode=Mode.EKF)
    out = loop.step(_blank(rig, 0.02, 1), _park_state(rig, 0.02), 0.02)
    assert set(STAGES) <= set(out.telemetry.timings_ms)
    assert out.telemetry.timings_ms["total"] >= out.telemetry.timings_ms["vision"]


def test_a_rendered_ball_is_focused_and_its_impact_predicted(rig):
    """Parked robot, one launcher shot rendered frame by frame, delivered 135 ms late."""
    track = Launcher(rig, 3).tracks(1)[0]
    world = World(rig)
    ball = world.add_track(track, t_start_s=0.2)
    ren = CameraRenderer(rig, seed=5)
    loop = ControlLoop(rig, mode=Mode.EKF)
    focus = 0
    last = None
    for frame, td in _rendered_frames(rig, world, ball, ren):
        out = loop.step(frame, _park_state(rig, td), td)
        focus += out.telemetry.focus
        if out.impact is not None and out.observation is not None:
            last = out
    assert focus >= 4
    assert last is not None
    c = ball.crossing
    err = max(abs(last.impact.x_m - c.x_m), abs(last.impact.z_m - c.z_m))
    assert err < 0.15
    assert abs(last.impact.t_s - c.t_s) < 0.08
    tel = last.telemetry
    assert tel.ball_xyz_robot is not None and tel.impact is not None
    assert tel.setpoint_xyz is not None


@pytest.mark.parametrize("backlog", [True, False])
def test_the_images_that_built_the_focus_reach_the_predictor(rig, backlog):
    """With vision.focus_backlog the first focused frame brings the trace's three earlier
    images as measurements too (placed with the lens at their own captures): the EKF
    predicts on that very frame from four points. Without it (the seed) it has one point
    and predicts a frame later."""
    cfg = rig.model_copy(deep=True)
    cfg.vision.focus_backlog = backlog
    track = Launcher(cfg, 3).tracks(1)[0]
    world = World(cfg)
    ball = world.add_track(track, t_start_s=0.2)
    ren = CameraRenderer(cfg, seed=5)
    loop = ControlLoop(cfg, mode=Mode.EKF)
    first = None
    for frame, td in _rendered_frames(cfg, world, ball, ren):
        out = loop.step(frame, _park_state(cfg, td), td)
        if out.telemetry.focus and out.observation is not None:
            first = out
            break
    assert first is not None
    tel = first.telemetry
    if not backlog:
        assert tel.backlog_xyz_robot == [] and first.impact is None
        return
    assert len(tel.backlog_xyz_robot) == cfg.tracer.min_trace_length - 1
    ys = [p[1] for p in tel.backlog_xyz_robot] + [tel.ball_xyz_robot[1]]
    assert all(a > b for a, b in itertools.pairwise(ys))  # oldest first, approaching
    assert first.impact is not None
    # a first guess from four points (its covariance: ~0.6 m rms): the time to within 150 ms
    assert abs(first.impact.t_s - ball.crossing.t_s) < 0.15


def test_no_path_and_an_injected_pipeline_change_nothing_else(rig):
    """path_samples=0 (runs nobody watches) leaves the predicted path out of the telemetry
    and nothing else; an injected fresh VisionPipeline is used instead of a new one."""
    from core.vision.pipeline import VisionPipeline

    track = Launcher(rig, 3).tracks(1)[0]
    world = World(rig)
    ball = world.add_track(track, t_start_s=0.2)
    ren = CameraRenderer(rig, seed=5)
    vision = VisionPipeline(rig)
    full = ControlLoop(rig, mode=Mode.EKF)
    lean = ControlLoop(rig, mode=Mode.EKF, path_samples=0, vision=vision)
    assert lean.vision is vision
    paths = 0
    for frame, td in _rendered_frames(rig, world, ball, ren):
        a = full.step(frame, _park_state(rig, td), td).telemetry
        b = lean.step(frame, _park_state(rig, td), td).telemetry
        paths += bool(a.predicted_path)
        assert b.predicted_path == []
        keep = {"predicted_path", "timings_ms"}
        assert a.model_dump(exclude=keep) == b.model_dump(exclude=keep)
    assert paths > 0


class _BorderCutVision:
    """A vision stand-in that always reports a focus cut by the image border: its disc
    (the circle fit) has 4x the area of the pixels in view."""

    def __init__(self):
        self.lenses = []

    def process(self, frame, debug=False, lens_xyz_robot=None):
        from core.frames import BallFeatures

        self.lenses.append(lens_xyz_robot)
        from core.vision.pipeline import FocusResult

        disc = BallFeatures(m00=400.0, col_c=630.0, row_c=240.0, w_bb_px=22.6, h_bb_px=22.6)
        seen = BallFeatures(m00=100.0, col_c=636.0, row_c=240.0, w_bb_px=4.0, h_bb_px=20.0)
        return FocusResult(features=disc, trace_id=1, chi2=0.1, n_images=5, roi_used=False,
                           t_capture_s=frame.t_capture_s, raw_features=seen, truncated=True,
                           seq=frame.seq)


class _WholeBallVision(_BorderCutVision):
    """A focus in full view, measured by its coverage area or by its set's own."""

    def __init__(self, coverage: bool):
        super().__init__()
        self.coverage = coverage

    def process(self, frame, debug=False, lens_xyz_robot=None):
        from dataclasses import replace

        out = super().process(frame, debug, lens_xyz_robot)
        return replace(out, raw_features=out.features, truncated=False,
                       coverage=self.coverage)


@pytest.mark.parametrize("coverage", [True, False])
def test_a_whole_focus_is_trusted_by_its_measurement_path(rig, monkeypatch, coverage):
    import core.loop as loop_mod

    seen = []
    real = loop_mod.to_robot_frame
    monkeypatch.setattr(loop_mod, "to_robot_frame",
                        lambda meas, *a, **k: seen.append(meas) or real(meas, *a, **k))
    rig.predictor.meas_sigma_scale_coverage = 0.3
    rig.predictor.meas_sigma_scale_set = 1.7
    loop = ControlLoop(rig, mode=Mode.EKF, path_samples=0, vision=_WholeBallVision(coverage))
    for k in range(6):
        t = 1.0 + k * rig.camera.frame_period_s
        loop.step(_blank(rig, t, k), _park_state(rig, t), t)
    want = 0.3 if coverage else 1.7
    assert seen and all(m.sigma_scale == want and m.quality == 1.0 for m in seen)


def test_a_border_cut_focus_is_measured_by_its_visible_share_and_the_circle_scale(rig,
                                                                                  monkeypatch):
    import core.loop as loop_mod

    seen = []
    real = loop_mod.to_robot_frame
    monkeypatch.setattr(loop_mod, "to_robot_frame",
                        lambda meas, *a, **k: seen.append(meas) or real(meas, *a, **k))
    rig.predictor.meas_sigma_scale_circle = 3.3
    vision = _BorderCutVision()
    loop = ControlLoop(rig, mode=Mode.EKF, path_samples=0, vision=vision)
    for k in range(12):
        t = 1.0 + k * rig.camera.frame_period_s
        loop.step(_blank(rig, t, k), _park_state(rig, t), t)
    assert seen and all(m.quality == pytest.approx(0.25) and m.sigma_scale == 3.3
                        for m in seen)
    # the vision is told where the lens was at each capture once the robot's reports
    # cover it (the robot's time of it = capture + camera latency - camera_robot_delay_s)
    lens = np.add(rig.workspace.park_xyz_m, rig.calibration.lens_offset_m)
    lag = rig.camera.latency_s - rig.predictor.camera_robot_delay_s
    covered = [t + lag >= 1.0 for t in
               (1.0 + k * rig.camera.frame_period_s for k in range(12))]
    assert any(covered) and not all(covered)
    for got, ok in zip(vision.lenses, covered, strict=True):
        assert (got is None) != ok and (got is None or np.allclose(got, lens))


class _BacklogVision:
    """A vision stand-in whose focus brings a backlog of three earlier images, the middle
    one unmeasurable (a NaN centroid)."""

    def process(self, frame, debug=False, lens_xyz_robot=None):
        from core.frames import BallFeatures
        from core.vision.pipeline import FocusResult

        def fr(t, col):
            f = BallFeatures(m00=120.0, col_c=col, row_c=250.0, w_bb_px=12.4, h_bb_px=12.4)
            return FocusResult(features=f, trace_id=1, chi2=0.1, n_images=4, roi_used=False,
                               t_capture_s=t)

        dt = 0.02
        t = frame.t_capture_s
        out = fr(t, 330.0)
        out.backlog = (fr(t - 3 * dt, 300.0), fr(t - 2 * dt, float("nan")), fr(t - dt, 320.0))
        return out


def test_an_unmeasurable_backlog_image_is_dropped_alone(rig):
    loop = ControlLoop(rig, mode=Mode.EKF, path_samples=0, vision=_BacklogVision())
    t0 = 1.0
    for k in range(12):  # robot reports cover the captures from here on
        t = t0 + k * rig.camera.frame_period_s
        loop.step(None, _park_state(rig, t), t)
    t = t0 + 12 * rig.camera.frame_period_s
    out = loop.step(Frame(_blank(rig, t).image, t - 0.02, 50, t), _park_state(rig, t), t)
    tel = out.telemetry
    assert tel.ball_xyz_robot is not None and out.observation is not None
    assert len(tel.backlog_xyz_robot) == 2
    assert any("backlog image" in f for f in tel.faults), tel.faults


def _ball_errors(cfg, offset_m, seed=3):
    """(ball position errors of every observation, lens sources, reference rejects) of one
    shot with the robot reporting its position ``offset_m`` off (a misplaced encoder zero)."""
    track = Launcher(cfg, seed).tracks(1)[0]
    world = World(cfg)
    ball = world.add_track(track, t_start_s=0.2)
    ren = CameraRenderer(cfg, seed=5)
    loop = ControlLoop(cfg, mode=Mode.EKF)
    park = np.asarray(cfg.workspace.park_xyz_m)
    errs, sources, rejects = [], set(), set()
    for frame, td in _rendered_frames(cfg, world, ball, ren):
        out = loop.step(frame, RobotState(t_s=td, xyz_robot=park + offset_m), td)
        sources.add(out.telemetry.lens_source)
        rejects.add(out.telemetry.reference_reject)
        if out.observation is not None:
            truth = world.ball_at(frame.t_capture_s)[0]
            errs.append(np.asarray(out.observation.xyz_robot) - truth)
    return np.array(errs), sources, rejects


def test_the_reference_markers_place_the_ball_whatever_the_robot_reports(marker_rig):
    """The robot reports its position 5 cm off in X and Z: placed by the reports, every ball
    observation is off by that much; placed by the markers in the same images (SPEC 8), the
    ball lands where it is (sideways within the vision's own ~1 cm)."""
    off = np.array([0.05, 0.0, -0.05])
    errs, sources, rejects = _ball_errors(marker_rig, off)
    assert len(errs) >= 8 and sources == {"reference"} and rejects == {None}
    med = np.median(errs, axis=0)
    assert abs(med[0]) < 0.01 and abs(med[2]) < 0.01
    cfg = marker_rig.model_copy(deep=True)
    cfg.reference.enabled = False
    errs_fb, sources_fb, _ = _ball_errors(cfg, off)
    assert sources_fb == {"feedback", None}  # None: before the reports cover a capture
    med_fb = np.median(errs_fb, axis=0)
    assert abs(med_fb[0] - 0.05) < 0.01 and abs(med_fb[2] + 0.05) < 0.01


def test_without_markers_in_view_the_robots_reports_place_the_lens(rig):
    cfg = rig.model_copy(deep=True)
    cfg.reference.enabled = True  # the product looks for markers the hall does not have
    errs, sources, rejects = _ball_errors(cfg, np.zeros(3))
    assert sources == {"feedback", None} and rejects == {"no marker in view"}
    assert len(errs) >= 8 and (np.abs(np.median(errs, axis=0)) < 0.02).all()


# ------------------------------------------------------------------ new ball or outlier
_G = np.array([0.0, 0.0, -9.81])


def _flight(t, p0=(0.1, 2.8, 0.3), v0=(0.0, -6.0, 1.0)):
    """A drag-free ball at time t after its launch (robot frame)."""
    return np.asarray(p0) + np.asarray(v0) * t + 0.5 * _G * t * t


def _fly(rig, balls, mode=Mode.KALMAN, backlog_at=None):
    """Step a loop whose perception is the ball(s) as given: ``balls`` maps a frame index
    to the observed position (robot frame; none: no ball). ``backlog_at``: at that frame,
    the last six observations already fed come again as a backlog (a focus switched
    back). Returns the loop and the hit commands."""
    from core.frames import BallObservation

    loop = ControlLoop(rig, mode=mode, path_samples=0)
    fed: list = []
    hits = []
    for k in range(max(balls) + 1):
        t = 1.0 + 0.02 * k
        xyz = balls.get(k)
        obs = None if xyz is None else BallObservation(t, np.asarray(xyz, float), 0.01)
        back = fed[-6:] if k == backlog_at else []
        loop._perceive = (lambda o, b: lambda frame, now_s, tel, timings, faults:
                          (o, None if o is None else np.zeros(2), b))(obs, back)
        out = loop.step(_blank(rig, t, k), _park_state(rig, t), t + 0.001)
        if obs is not None:
            fed.append(obs)
        if out.hit is not None:
            hits.append(out.hit)
    return loop, hits


def _occluded(rig, xyz, factor):
    """An occluded ball's measurement: too small, hence ``factor`` times too far along
    its ray from the lens (parked)."""
    lens = np.asarray(rig.workspace.park_xyz_m) + np.asarray(rig.calibration.lens_offset_m)
    return lens + factor * (np.asarray(xyz) - lens)


def test_one_jumped_observation_is_an_outlier_not_a_new_ball(rig):
    """An occluded ball at y = 2.2 m measured 1.3 x too far jumps 0.6 m up the table.
    Taken for a new ball, it reset the predictor mid-flight (and re-armed the stroke)."""
    balls = {k: _flight(0.02 * k) for k in range(25)}
    balls[5] = _occluded(rig, balls[5], 1.3)
    assert balls[5][1] - balls[4][1] > 0.5
    loop, hits = _fly(rig, balls)
    assert len(loop.track_log) == 1
    assert len(hits) == 1
    clean, _ = _fly(rig, {k: _flight(0.02 * k) for k in range(25)})
    imp, ref = loop._ball.impact, clean._ball.impact
    assert abs(imp.t_s - ref.t_s) < 0.005 and abs(imp.x_m - ref.x_m) < 0.02
    assert abs(imp.z_m - ref.z_m) < 0.02


def test_the_next_shot_up_the_table_is_a_new_ball_with_all_its_images(rig):
    balls = {k: _flight(0.02 * k) for k in range(16)}          # down to y ~ 1.1 m
    balls.update({16 + k: _flight(0.02 * k, p0=(-0.1, 2.9, 0.25)) for k in range(6)})
    loop, _ = _fly(rig, balls)
    tracks = loop.track_log.tracks()
    assert len(tracks) == 2
    assert len(tracks[1].t_s) == 6  # the held-back first images were fed too
    assert tracks[1].xyz_robot[0][1] == pytest.approx(2.9)


def test_images_fed_before_come_again_without_a_new_ball(rig):
    """A focus switched back hands over the trace's earlier images: the jump test ran on
    the oldest of them (0.7 m up the table from the newest fed) and made a new ball."""
    balls = {k: _flight(0.02 * k) for k in range(25)}
    loop, hits = _fly(rig, balls, backlog_at=12)
    assert len(loop.track_log) == 1 and len(hits) == 1
