"""The vision pipeline on synthetic drawn frames: focus, ROI, garbage input, live settings."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from core.config import load_config
from core.frames import Frame
from core.vision.classify import ColourLUT, HsvThreshold
from core.vision.pipeline import VisionPipeline

ORANGE = (20, 110, 240)
DT = 0.02


@pytest.fixture
def cfg():
    c = load_config()
    c.vision.classifier_path = ""  # plain HSV thresholds: independent of the shipped LUT
    return c


def ball_frame(k: int, with_ball: bool = True, distractor: bool = False) -> np.ndarray:
    """A ball flying toward the camera (5 m/s from 2 m) under gravity, projected with the
    default calibration (lambda 879.3, optical-axis row 240 + 75.4)."""
    img = np.full((480, 640, 3), (90, 100, 105), np.uint8)
    if distractor:
        cv2.circle(img, (100, 100), 12, ORANGE, -1)
    if with_ball:
        t = k * DT
        x, y, z = -0.1 + 0.5 * t, 2.0 - 5.0 * t, 0.05 + 0.5 * t - 4.905 * t * t
        col = 320 + 41.5 + 879.3 * x / y
        row = 240 + 75.4 - 879.3 * z / y
        rad = 879.3 * 0.02 / y
        cv2.circle(img, (round(col * 16), round(row * 16)), round(rad * 16), ORANGE, -1,
                   cv2.LINE_8, 4)
    return img


def run(pipe, frames):
    return [pipe.process(Frame(f, k * DT, k)) for k, f in enumerate(frames)]


def test_focus_after_four_images_then_roi(cfg):
    pipe = VisionPipeline(cfg)
    res = run(pipe, [ball_frame(k) for k in range(11)])
    assert [r is None for r in res[:3]] == [True, True, True]
    assert all(r is not None for r in res[3:])
    # the ROI is used once the focus is confirmed (a full, approaching fit window)
    assert not any(r.roi_used for r in res[3:7]) and all(r.roi_used for r in res[8:])
    f = res[-1].features
    drawn = np.all(ball_frame(10) == ORANGE, axis=2)  # known moments of the drawn disc
    rows, cols = np.nonzero(drawn)
    assert f.m00 == drawn.sum()
    assert (f.col_c, f.row_c) == pytest.approx((cols.mean(), rows.mean()), abs=1e-9)
    assert f.w_bb_px == cols.max() - cols.min()
    assert res[-1].n_images == 11 and res[-1].t_capture_s == pytest.approx(10 * DT)
    assert set(res[-1].timings_ms) >= {"search", "tracer", "total"}


def test_a_new_focus_reports_the_images_that_built_it(cfg):
    """When the trace first becomes the focus (4th image), the three images before it come
    with it as measurements, oldest first, each with its own capture time and the very
    features a focus on it would have had; later images carry no backlog."""
    pipe = VisionPipeline(cfg)
    res = run(pipe, [ball_frame(k) for k in range(7)])
    first = res[3]
    assert [b.t_capture_s for b in first.backlog] == pytest.approx([0.0, DT, 2 * DT])
    assert all(r.backlog == () for r in res[4:])
    for k, b in enumerate(first.backlog):
        drawn = np.all(ball_frame(k) == ORANGE, axis=2)
        rows, cols = np.nonzero(drawn)
        assert b.features.m00 == drawn.sum() and b.trace_id == first.trace_id
        assert (b.features.col_c, b.features.row_c) == pytest.approx(
            (cols.mean(), rows.mean()), abs=1e-9)
    cfg.vision.focus_backlog = False  # the seed's behaviour: the focus from then on only
    res = run(VisionPipeline(cfg), [ball_frame(k) for k in range(5)])
    assert res[3] is not None and res[3].backlog == ()


def test_static_distractor_does_not_take_focus(cfg):
    pipe = VisionPipeline(cfg)
    res = run(pipe, [ball_frame(k, distractor=True) for k in range(10)])
    assert all(r is not None and r.features.col_c > 250 for r in res[3:])
    pipe.reset()
    assert all(r is None for r in run(pipe, [ball_frame(k, False, True) for k in range(10)]))


def test_lost_ball_falls_back_to_full_frame(cfg):
    pipe = VisionPipeline(cfg)
    frames = [ball_frame(k) for k in range(6)] + [ball_frame(0, with_ball=False)] * 5
    res = run(pipe, frames)
    assert all(r is None for r in res[6:])
    assert pipe._roi_box(11 * DT) is None  # focus dropped after max_missed_frames


@pytest.mark.parametrize("fill", [(0, 0, 0), ORANGE, (255, 255, 255)])
def test_uniform_frames_give_no_ball(cfg, fill):
    pipe = VisionPipeline(cfg)
    img = np.full((480, 640, 3), fill, np.uint8)
    assert all(r is None for r in run(pipe, [img] * 8))


def test_garbage_frames_raise_clear_errors(cfg):
    pipe = VisionPipeline(cfg)
    with pytest.raises(ValueError, match="uint8"):
        pipe.process(Frame(np.zeros((480, 640, 3), np.float32), 0.0, 0))
    with pytest.raises(ValueError, match="HxWx3"):
        pipe.process(Frame(np.zeros((480, 640), np.uint8), 0.0, 0))
    with pytest.raises(ValueError, match="camera is 640x480"):
        pipe.process(Frame(np.zeros((240, 320, 3), np.uint8), 0.0, 0))
    with pytest.raises(ValueError, match="finite"):
        pipe.process(Frame(np.zeros((480, 640, 3), np.uint8), float("nan"), 0))
    # still working afterwards
    assert run(pipe, [ball_frame(k) for k in range(5)])[-1] is not None


def test_noise_speckle_and_thin_lines_rejected(cfg):
    rng = np.random.default_rng(0)
    img = np.full((480, 640, 3), (90, 100, 105), np.uint8)
    ys, xs = rng.integers(0, 480, 3000), rng.integers(0, 640, 3000)
    img[ys, xs] = ORANGE  # single-pixel speckle: m00 criterion
    img[200:203, 50:600] = ORANGE  # a thin line: fill criterion
    pipe = VisionPipeline(cfg)
    pipe.process(Frame(img, 0.0, 0))
    assert pipe.tracer.traces == []


def test_set_tracer_validates_and_applies(cfg):
    pipe = VisionPipeline(cfg)
    with pytest.raises(ValueError, match="tracer settings refused"):
        pipe.set_tracer({"max_chi2": -1})
    assert pipe.tracer_config.max_chi2 == 2.5
    pipe.set_tracer({**cfg.tracer.model_dump(), "min_trace_length": 6})
    res = run(pipe, [ball_frame(k) for k in range(8)])
    assert res[4] is None and res[5] is not None


def test_set_classifier(cfg, tmp_path):
    pipe = VisionPipeline(cfg)
    assert isinstance(pipe.classifier, HsvThreshold)
    rng = np.random.default_rng(0)
    ball = np.clip(np.array(ORANGE) + rng.normal(0, 4, (500, 3)), 0, 255)
    bg = np.clip(np.array((90, 100, 105)) + rng.normal(0, 4, (500, 3)), 0, 255)
    lut = ColourLUT.train_from_pixels(ball, bg)
    p = lut.save(tmp_path / "l.npz")
    pipe.set_classifier(p)
    assert isinstance(pipe.classifier, ColourLUT)
    assert run(pipe, [ball_frame(k) for k in range(6)])[-1] is not None
    with pytest.raises(ValueError, match="no such classifier"):
        pipe.set_classifier(tmp_path / "missing.npz")
    assert isinstance(pipe.classifier, ColourLUT)  # the previous one stays
    with pytest.raises(ValueError, match="not a classifier"):
        pipe.set_classifier(42)


def test_the_calibrations_colour_table_replaces_the_configured_classifier(cfg, tmp_path):
    """calibration.colour_table (the colour procedure's table from clicks on this camera's
    image) is the classifier when set; a calibration naming a table that cannot be loaded
    is refused and the previous one stays (classifier included)."""
    rng = np.random.default_rng(0)
    ball = np.clip(np.array(ORANGE) + rng.normal(0, 4, (500, 3)), 0, 255)
    bg = np.clip(np.array((90, 100, 105)) + rng.normal(0, 4, (500, 3)), 0, 255)
    p = ColourLUT.train_from_pixels(ball, bg).save(tmp_path / "clicked.npz")
    assert isinstance(VisionPipeline(cfg).classifier, HsvThreshold)
    cal = cfg.calibration.model_copy(update={"colour_table": str(p)})
    with_table = cfg.model_copy(update={"calibration": cal})
    assert isinstance(VisionPipeline(with_table).classifier, ColourLUT)
    pipe = VisionPipeline(cfg)
    pipe.set_calibration(cal)
    assert isinstance(pipe.classifier, ColourLUT) and pipe.cal.colour_table == str(p)
    broken = cal.model_copy(update={"colour_table": str(tmp_path / "gone.npz"), "kappa": 0.1})
    with pytest.raises(ValueError, match="no such classifier"):
        pipe.set_calibration(broken)
    assert pipe.cal.colour_table == str(p) and pipe.cal.kappa == cal.kappa
    with pytest.raises(ValueError, match="no such classifier"):
        VisionPipeline(cfg.model_copy(update={"calibration": broken}))


def test_ball_cut_by_the_border_is_kept_and_corrected(cfg):
    pipe = VisionPipeline(cfg)

    def at(k):  # approaching at 3 m/s along the ray through the left edge (col ~ 1)
        t = k * DT
        y = 1.2 - 3.0 * t
        x, z = -0.41 * y, 0.3 * t - 4.905 * t * t
        return 361.5 + 879.3 * x / y, 315.4 - 879.3 * z / y, 879.3 * 0.02 / y

    frames = []
    for k in range(8):
        img = np.full((480, 640, 3), (90, 100, 105), np.uint8)
        col, row, rad = at(k)
        cv2.circle(img, (round(col * 16), round(row * 16)), round(rad * 16), ORANGE, -1,
                   cv2.LINE_8, 4)
        frames.append(img)
    res = run(pipe, frames)
    last = res[-1]
    col, row, rad = at(7)
    assert col < 2 and last is not None and last.truncated
    assert last.raw_features.m00 < 0.75 * math.pi * rad**2
    assert last.features.m00 == pytest.approx(math.pi * rad**2, rel=0.05)
    assert last.features.col_c == pytest.approx(col, abs=1.0)


def test_debug_overlay(cfg):
    pipe = VisionPipeline(cfg)
    frames = [ball_frame(k) for k in range(6)]
    for k, f in enumerate(frames):
        pipe.process(Frame(f, k * DT, k), debug=True)
    ov = pipe.last_overlay()
    assert ov.shape == frames[-1].shape and ov.dtype == np.uint8
    assert not np.array_equal(ov, frames[-1])
    assert np.array_equal(frames[-1], ball_frame(5))  # the input is untouched


def test_ball_beside_a_large_look_alike_is_still_found(cfg):
    # a large orange disc 2 px from the ball's edge: one set in the decimated mask, two at
    # full resolution; the refinement must keep the ball (not only the set nearest the
    # coarse centroid, which is the look-alike's)
    img = np.full((480, 640, 3), (90, 100, 105), np.uint8)
    cv2.circle(img, (300, 240), 40, ORANGE, -1)
    cv2.circle(img, (300 + 40 + 2 + 6, 240), 6, ORANGE, -1)
    pipe = VisionPipeline(cfg)
    d = cfg.vision.search_decimation
    coarse_mask = pipe._coarse.classify(np.ascontiguousarray(img[::d, ::d]))
    n_coarse = cv2.connectedComponents(coarse_mask, connectivity=8)[0] - 1
    assert n_coarse == 1  # merged when decimated
    cands = pipe._full_candidates(img)
    assert any(abs(c.col - 348) < 1 and abs(c.row - 240) < 1 for c in cands)
    assert any(abs(c.col - 300) < 1 for c in cands)


def test_far_ball_just_under_the_m00_minimum_is_tracked_not_measured(cfg):
    # m00 between track_m00_factor x the minimum and the minimum: a candidate marked not
    # full (extends traces); under the floor: no candidate
    pipe = VisionPipeline(cfg)
    min_m00 = cfg.tracer.min_m00_seed_px2 * cfg.calibration.seed_scale**2

    def cands_for(side_px: int):  # a square: m00 = side^2 exactly, well filled
        img = np.full((480, 640, 3), (90, 100, 105), np.uint8)
        img[240:240 + side_px, 320:320 + side_px] = ORANGE
        return pipe._full_candidates(img)

    assert 0.8 * min_m00 < 9 * 9 <= min_m00 < 10 * 10 and 0.8 * min_m00 > 8 * 8
    (c,) = cands_for(9)
    assert c.m00 == 81 and not c.full
    (c,) = cands_for(10)
    assert c.m00 == 100 and c.full
    assert cands_for(8) == []


def test_motion_blurred_ball_failing_the_fill_test_is_tracked_not_measured(cfg):
    # a streak 8 px wide and 17 px long (a far ball blurred along its path): m00 = 136
    # fails the seed's fill test m00 > (0.75 x 16)^2 = 144, passes the floor's 0.8 x 144
    pipe = VisionPipeline(cfg)
    img = np.full((480, 640, 3), (90, 100, 105), np.uint8)
    img[200:217, 300:308] = ORANGE  # 8 x 17 = 136 px, side 16
    (c,) = pipe._full_candidates(img)
    assert c.m00 == 136 and not c.full  # so it only extends a trace
    img[200:217, 300:311] = ORANGE  # 11 x 17 = 187 > 144: the seed's criteria pass
    (c,) = pipe._full_candidates(img)
    assert c.full
    img[:] = (90, 100, 105)
    img[200:240, 300:306] = ORANGE  # a 6 x 40 bar: fails even the track floor's fill
    assert pipe._full_candidates(img) == []


LOOK_ALIKE = (30, 115, 240)  # a flat orange patch (a shirt) behind the ball's path


def ball_at(k: int) -> tuple[float, float, float]:
    """(col, row, radius) of ball_frame's ball in image k."""
    t = k * DT
    x, y, z = -0.1 + 0.5 * t, 2.0 - 5.0 * t, 0.05 + 0.5 * t - 4.905 * t * t
    return 320 + 41.5 + 879.3 * x / y, 240 + 75.4 - 879.3 * z / y, 879.3 * 0.02 / y


def shaded_ball_in_front_of_patch(k: int) -> np.ndarray:
    """ball_frame's flight drawn as a Lambert-shaded sphere (ambient 0.62, light from the
    upper left and the camera) in front of a flat look-alike covering images 0-6, with
    pixel noise."""
    img = np.full((480, 640, 3), (150, 160, 165), np.uint8)
    cv2.ellipse(img, (330, 285), (75, 50), 0, 0, 360, LOOK_ALIKE, -1, cv2.LINE_AA)
    col, row, rad = ball_at(k)
    yy, xx = np.mgrid[:480, :640]
    nx, ny = (xx - col) / rad, (yy - row) / rad
    disc = nx * nx + ny * ny <= 1
    nz = np.sqrt(np.clip(1 - nx * nx - ny * ny, 0, 1))
    light = np.array([-0.25, -0.86, 0.45]) / np.linalg.norm([-0.25, -0.86, 0.45])
    shade = 0.62 + 0.38 * np.maximum(nx * light[0] + ny * light[1] + nz * light[2], 0)
    img[disc] = (shade[disc, None] * np.array(ORANGE)).astype(np.uint8)
    noise = np.random.default_rng(k).normal(0, 3, img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def test_ball_in_front_of_a_flat_look_alike_is_focused_within_four_images(cfg):
    frames = [shaded_ball_in_front_of_patch(k) for k in range(9)]
    # colour alone: the ball and the patch are one pixel set in images 0-6
    for k in range(7):
        hsv = cv2.cvtColor(frames[k], cv2.COLOR_BGR2HSV)
        mask = cv2.inRange(hsv, tuple(cfg.vision.hsv_lo), tuple(cfg.vision.hsv_hi))
        labels = cv2.connectedComponents(mask, connectivity=8)[1]
        col, row, _ = ball_at(k)
        assert labels[round(row), round(col)] == labels[285, 330] != 0
    res = run(VisionPipeline(cfg), frames)
    assert all(r is None for r in res[:3])
    for k in range(3, 9):  # the focus from the 4th image on, on the ball
        col, row, rad = ball_at(k)
        f = res[k].features
        assert math.hypot(f.col_c - col, f.row_c - row) < 0.25 * rad
        assert 0.8 < f.m00 / (math.pi * rad * rad) < 1.2
    # the shading split off: no focus while the ball is in front of the patch
    cfg.tracer.split_contrast = 0.0
    assert all(r is None for r in run(VisionPipeline(cfg), frames)[:7])


def test_ball_cut_by_the_border_is_offered_to_the_tracer_as_its_whole_disc(cfg):
    # a ball entering through the top edge: the tracer sees the disc's centre and area
    # pi R^2 (the visible part's area would put it too far away for the approach fit)
    pipe = VisionPipeline(cfg)
    img = np.full((480, 640, 3), (90, 100, 105), np.uint8)
    col, row, rad = 300.0, 6.0, 20.0
    cv2.circle(img, (round(col * 16), round(row * 16)), round(rad * 16), ORANGE, -1,
               cv2.LINE_8, 4)
    cands = pipe._full_candidates(img)
    assert len(cands) == 1
    c = cands[0]
    assert c.ref.blob.m00 < 0.8 * math.pi * rad**2  # the visible part
    assert c.m00 == pytest.approx(math.pi * rad**2, rel=0.08)
    assert c.row == pytest.approx(row, abs=1.5) and c.col == pytest.approx(col, abs=1.0)


def test_the_cameras_own_acceleration_is_taken_out_with_the_lens_position(cfg):
    """The eye-in-hand camera accelerating downward at 3 g makes the falling ball of
    ``ball_frame`` rise in the image with +2 g: the seed's sign test refuses it. Given the
    lens position at each capture the tracer sees it from the reference lens: focused on
    the 4th image, as from a parked camera; the features stay the image's own."""
    a_lens = 3 * 9.81

    def frame(k: int) -> tuple[np.ndarray, np.ndarray]:
        t = k * DT
        lens_z = -0.5 * a_lens * t * t
        img = np.full((480, 640, 3), (90, 100, 105), np.uint8)
        x, y, z = -0.1 + 0.5 * t, 2.0 - 5.0 * t, 0.05 + 0.5 * t - 4.905 * t * t - lens_z
        col, row = 320 + 41.5 + 879.3 * x / y, 240 + 75.4 - 879.3 * z / y
        cv2.circle(img, (round(col * 16), round(row * 16)), round(879.3 * 0.02 / y * 16),
                   ORANGE, -1, cv2.LINE_8, 4)
        return img, np.array([0.0, 0.0, lens_z])

    frames = [frame(k) for k in range(9)]  # then it leaves through the image top
    blind = run(VisionPipeline(cfg), [f for f, _ in frames])
    assert all(r is None for r in blind)
    pipe = VisionPipeline(cfg)
    seen = [pipe.process(Frame(f, k * DT, k), lens_xyz_robot=lens)
            for k, (f, lens) in enumerate(frames)]
    assert all(r is None for r in seen[:3]) and all(r is not None for r in seen[3:])
    drawn = np.all(frames[8][0] == ORANGE, axis=2)
    rows, _ = np.nonzero(drawn)
    assert seen[-1].features.row_c == pytest.approx(rows.mean(), abs=1e-9)
    with pytest.raises(ValueError, match="lens position must be finite"):
        pipe.process(Frame(frames[0][0], 1.0, 99), lens_xyz_robot=np.array([np.nan, 0, 0]))


def test_a_blurred_rendered_balls_focus_area_is_its_coverage():
    """With the shipped LUT (it carries the ball's colour direction) the focus m00 is the
    coverage integral: within 1 % of the disc the renderer drew, where the blur correction
    from second moments (coverage off) is several per cent off."""
    from core.sim.camera import CameraRenderer

    c = load_config()
    c.sim.camera.distractor_rate = 0.0
    c.sim.camera.occlusion_rate = 0.0
    c.sim.camera.render_background = False  # one colour behind the ball: see test_coverage
    off = c.model_copy(deep=True)
    off.vision.pose_correct_coverage = False
    lens = np.asarray(c.calibration.lens_offset_m, dtype=np.float64)
    renderer = CameraRenderer(c, seed=4)
    pipes = {"on": VisionPipeline(c), "off": VisionPipeline(off)}
    assert pipes["on"]._ball_dir is not None and pipes["off"]._ball_dir is None
    errs = {"on": [], "off": []}
    for k in range(14):
        t = k * DT  # a drive toward the camera, falling
        ball = np.array([-0.4 + 3.0 * t, 2.8 - 7.0 * t, 0.35 + 0.5 * t - 4.905 * t * t])
        vel = np.array([3.0, -7.0, 0.5 - 9.81 * t])
        img, truth = renderer.render(ball, lens, t, vel)
        assert truth.blur_px > 5
        for name, pipe in pipes.items():
            out = pipe.process(Frame(img, t, k), lens_xyz_robot=lens)
            if out is not None and not out.truncated:
                errs[name].append(out.features.m00 / truth.area_px - 1)
    assert len(errs["on"]) >= 8 and len(errs["off"]) == len(errs["on"])
    on, off_ = np.abs(errs["on"]), np.abs(errs["off"])
    assert np.median(on) < 0.01
    assert np.median(off_) > 2 * np.median(on)


def test_without_a_ball_colour_the_set_measures_the_ball(cfg):
    """The HSV thresholds know no ball colour: no coverage area unless one is configured."""
    pipe = VisionPipeline(cfg)
    assert pipe._ball_dir is None
    cfg.vision.ball_colour_bgr = (20.0, 110.0, 240.0)
    pipe = VisionPipeline(cfg)
    orange = np.array(ORANGE) / np.linalg.norm(ORANGE)
    assert pipe._ball_dir is not None and float(pipe._ball_dir @ orange) > 0.9999
