"""The tracer: traces that must and must not pass each criterion (synthetic candidates)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.config import TracerConfig, VisionConfig
from core.vision.tracer import Candidate, Tracer

DT = 0.02
SCALE = 879.3 / 366
# a ball at Y = 2 m: m00 = pi (lambda r / Y)^2, gravity's image acceleration lambda g dt^2 / Y
M00 = math.pi * (879.3 * 0.02 / 2.0) ** 2
G_IMG = 879.3 * 9.81 * DT**2 / 2.0


def tracer(**kw) -> Tracer:
    # rows below are v about the optical-axis row (axis_row_px = 0). The synthetic image
    # parabolas are not projections of 3-D flights, so the approach compensation is off
    # unless a test asks for it (the physical case is tested on its own and in the pipeline)
    kw.setdefault("approach_compensation", False)
    return Tracer(TracerConfig(**kw), VisionConfig(), SCALE, DT, 0.02, axis_row_px=0.0)


def m00_at(k: int) -> float:
    """The ball approaches at 5 m/s from Y = 2 m (0.1 m per image)."""
    return math.pi * (879.3 * 0.02 / (2.0 - 0.1 * k)) ** 2


def falling(k: int, a: float = G_IMG, row0: float = 150.0) -> Candidate:
    return Candidate(300.0 + 4 * k, row0 + 3 * k + 0.5 * a * k * k, m00_at(k))


def feed(tr: Tracer, cands_per_frame):
    out = []
    for k, cands in enumerate(cands_per_frame):
        out.append(tr.update(k * DT, cands))
    return out


def test_falling_ball_focused_on_fourth_image():
    res = feed(tracer(), [[falling(k)] for k in range(8)])
    assert [r.focus is not None for r in res[:3]] == [False, False, False]  # length > 3
    assert all(r.focus is not None for r in res[3:])
    f = res[-1].focus
    assert f.chi2 < 2.5 and f.accel_px == pytest.approx(G_IMG, rel=1e-6)


def test_upward_acceleration_fails_the_sign_criterion():
    # v-down convention: a NEGATIVE second difference is an upward acceleration
    res = feed(tracer(), [[falling(k, a=-G_IMG)] for k in range(8)])
    assert all(r.focus is None for r in res)
    # with only the seed's test and a tiny positive curvature, it passes
    res = feed(tracer(min_vert_accel_g=0.0), [[falling(k, a=0.01)] for k in range(8)])
    assert res[-1].focus is not None


def test_static_distractor_never_focused_and_ball_wins():
    rng = np.random.default_rng(0)
    frames = [[Candidate(100 + rng.normal(0, .05), 100 + rng.normal(0, .05), 400.0), falling(k)]
              for k in range(10)]
    res = feed(tracer(), frames)
    assert all(r.focus is not None and r.focus.last.col > 250 for r in res[3:])
    res = feed(tracer(), [[c[0]] for c in frames])
    assert all(r.focus is None for r in res)


def test_step_criterion_breaks_trace():
    big = 51 * SCALE
    frames = [[falling(k)] for k in range(3)] + [[Candidate(300 + 12 + big, 160, m00_at(3))]]
    tr = tracer()
    feed(tr, frames)
    assert len(tr.traces) == 2  # the jump started a new trace


def test_age_window():
    # 4 images span 60 ms: with a 50 ms age window the fit never has 4 points
    res = feed(tracer(max_trace_age_s=0.05), [[falling(k)] for k in range(8)])
    assert all(r.focus is None for r in res)


def test_chi2_threshold_and_live_change():
    # +-2.5 px zig-zag on the parabola: reduced chi2 ~ (2.5 / sigma)^2 n / (n - 3) > 2.5
    # (and below the 4 sigma that would read as a bounce)
    frames = [[Candidate(c.col, c.row + (2.5 if k % 2 else -2.5), c.m00)]
              for k, c in enumerate(falling(k) for k in range(10))]
    tr = tracer()
    res = feed(tr, frames)
    assert all(r.focus is None for r in res)
    assert tr.traces[0].chi2 > 2.5
    tr2 = tracer()
    tr2.set_config(TracerConfig(max_chi2=1e4, approach_compensation=False))  # (the most)
    assert feed(tr2, frames)[-1].focus is not None


def test_bounce_starts_new_segment_and_keeps_focus():
    # fall for 8 images, bounce at the table (row 300), rise with the same curvature
    rows = []
    v, row = 12.0, 200.0
    for _k in range(16):
        rows.append(row)
        row += v + 0.5 * G_IMG
        v += G_IMG
        if row > 300:
            row = 300 - (row - 300)
            v = -0.8 * v
    frames = [[Candidate(300.0 + 4 * k, r, M00 * (1 + 0.04 * k))] for k, r in enumerate(rows)]
    tr = tracer()
    res = feed(tr, frames)
    ids = {r.focus.id for r in res[4:] if r.focus is not None}
    assert len(ids) == 1 and res[-1].focus.bounces == 1
    assert sum(r.focus is not None for r in res[4:]) >= len(res[4:]) - 1


def test_missed_frames_then_dropped():
    tr = tracer(max_missed_frames=2)
    feed(tr, [[falling(k)] for k in range(6)])
    fid = tr.focus_id
    tr.update(6 * DT, [])
    tr.update(7 * DT, [])
    assert tr.focus_trace() is not None and tr.focus_id == fid  # coasting
    tr.update(8 * DT, [falling(8)])
    assert tr.focus_id == fid  # re-found within the step gate x missed images
    for k in range(9, 12):
        tr.update(k * DT, [])
    assert tr.focus_trace() is None and tr.traces == []


def test_prediction_follows_the_parabola():
    tr = tracer()
    feed(tr, [[falling(k)] for k in range(6)])
    col, row = tr.predict(tr.focus_trace(), 6 * DT)
    exp = falling(6)
    assert col == pytest.approx(exp.col, abs=1e-6) and row == pytest.approx(exp.row, abs=1e-6)


def test_approach_compensation_keeps_an_approaching_ball_above_the_lens():
    # ball 0.3 m above the lens flying toward it at 12 m/s: v = -lambda Z / Y bends upward
    lam, frames = 879.3, []
    for k in range(12):
        t = k * DT
        y, z = 3.0 - 12.0 * t, 0.3 + 1.0 * t - 4.905 * t * t
        frames.append([Candidate(320.0, -lam * z / y, math.pi * (lam * 0.02 / y) ** 2)])
    assert feed(tracer(approach_compensation=True), frames)[-1].focus is not None
    assert all(r.focus is None for r in feed(tracer(approach_compensation=False), frames))


def test_a_trace_that_does_not_approach_is_refused_once_its_window_is_full():
    still = [[Candidate(c.col, c.row, M00)] for c in (falling(k) for k in range(12))]
    res = feed(tracer(), still)
    # 4 points cannot tell (the pixel-count noise floor of the approach speed's error)
    assert res[3].focus is not None
    assert all(r.focus is None for r in res[8:])  # fit_window = 8 points: judged
    assert feed(tracer(min_approach_mps=0.0), still)[-1].focus is not None
    res = feed(tracer(), [[falling(k)] for k in range(12)])
    assert res[-1].focus.confirmed and res[-1].focus.approach_mps == pytest.approx(5, rel=0.1)


def test_approaching_ball_takes_focus_from_a_falling_look_alike():
    # a look-alike that "falls" (camera motion) with a scattered size, focused first
    frames = []
    for k in range(12):
        fake = Candidate(100.0, 100 + 0.5 * G_IMG * k * k, M00 * (1.15 if k % 2 else 0.87))
        frames.append([fake] + ([falling(k - 2)] if k >= 2 else []))
    res = feed(tracer(), frames)
    assert res[3].focus.last.col == 100.0
    assert res[-1].focus.last.col > 250


def _rising_far_ball(n: int) -> list[list[Candidate]]:
    """A far ball (Y from 3.0 m, 4 m/s toward the lens) RISING at 3 m/s, as projected: the
    approach (v = -lambda Z / Y) cuts its image acceleration to ~1/5 of gravity's."""
    lam, frames = 879.3, []
    for k in range(n):
        t = k * DT
        y, z = 3.0 - 4.0 * t, -0.1 + 3.0 * t - 4.905 * t * t
        frames.append([Candidate(320.0, -lam * z / y, math.pi * (lam * 0.02 / y) ** 2)])
    return frames


def test_rising_approaching_far_ball_focused_on_fourth_image():
    # 4 points cannot make the approach speed "confident" (pixel-count noise floor), but the
    # compensation at the fitted speed is what brings the gravity test through at image 4
    frames = _rising_far_ball(8)
    res = feed(tracer(approach_compensation=True), frames)
    assert [r.focus is None for r in res[:3]] == [True, True, True]
    assert all(r.focus is not None for r in res[3:])
    # ~ gravity's image acceleration at the newest distance (2.76 m), well above the test
    assert res[3].focus.accel_px == pytest.approx(879.3 * 9.81 * DT**2 / 2.76, rel=0.2)
    # uncompensated, the same 4 images fail the gravity test
    assert feed(tracer(approach_compensation=False), frames)[3].focus is None


def test_sub_minimum_set_extends_a_trace_but_is_never_the_focus_point():
    min_m00 = 15.0 * SCALE**2
    # a far ball near the m00 minimum, approaching (0.9, 1.0, ... x the minimum)
    cands = [Candidate(c.col, c.row, min_m00 * (0.9 + 0.1 * k))
             for k, c in enumerate(falling(k) for k in range(8))]
    first = [Candidate(cands[0].col, cands[0].row, cands[0].m00, full=False)]
    # image 0 only reaches the track floor: the trace still focuses at image 4 (k = 3)
    res = feed(tracer(), [first] + [[c] for c in cands[1:]])
    assert res[2].focus is None and res[3].focus is not None and res[3].point is not None
    # the seed's rule (factor 1 is applied by the pipeline; here: no sub-minimum image)
    res = feed(tracer(), [[]] + [[c] for c in cands[1:]])
    assert res[3].focus is None and res[4].focus is not None
    # the 4th image sub-minimum: no focus yet (the focus needs a full set on its image)
    fourth = Candidate(cands[3].col, cands[3].row, cands[3].m00, full=False)
    res = feed(tracer(), [[c] for c in cands[:3]] + [[fourth]] + [[c] for c in cands[4:]])
    assert res[3].focus is None and res[4].focus is not None
    # once focused, a sub-minimum image coasts (focus kept, no measurement)
    res = feed(tracer(), [[c] for c in cands[:5]] + [[Candidate(cands[5].col, cands[5].row,
                                                                 cands[5].m00, full=False)]])
    assert res[5].focus is not None and res[5].point is None


def test_trace_survives_a_five_image_occlusion():
    cands = [falling(k) for k in range(12)]
    frames = [[c] for c in cands[:2]] + [[]] * 5 + [[c] for c in cands[7:]]
    res = feed(tracer(), frames)
    # 2 images before, the 2nd after the gap is the trace's 4th point: focus there
    assert res[7].focus is None and res[8].focus is not None
    assert res[8].focus.id == res[0].traces[0].id  # the trace that began before the gap
    res = feed(tracer(max_missed_frames=3), frames)
    assert res[8].focus is None and res[10].focus is not None  # restarted after the gap


def test_a_displaced_track_floor_point_leaves_the_fit_once_four_full_ones_exist():
    # image 0: the ball half hidden (a not-full set, its centroid 6 px off the parabola).
    # While fewer than 4 full points exist it is in the fit; from 4 full points on, the
    # fit uses those alone (the exact parabola: the image acceleration of gravity)
    cands = [falling(k) for k in range(8)]

    def accel_and_chi2(first: Candidate) -> list[tuple[float, float]]:
        tr, out = tracer(), []
        for k, c in enumerate([first, *cands[1:]]):
            f = tr.update(k * DT, [c]).focus  # a live Trace: read its fit now
            out.append((f.accel_px, f.chi2) if f is not None else (math.nan, math.nan))
        return out

    hidden = Candidate(cands[0].col, cands[0].row + 6.0, 0.5 * cands[0].m00, full=False)
    fits = accel_and_chi2(hidden)
    assert abs(fits[3][0] - G_IMG) > 0.1  # 4 points, 3 of them full: all four fitted
    assert fits[4][0] == pytest.approx(G_IMG, rel=1e-6) and fits[4][1] < 1e-9
    # the same point as a full set stays in the fit
    fits = accel_and_chi2(Candidate(hidden.col, hidden.row, cands[0].m00))
    assert abs(fits[4][0] - G_IMG) > 0.1 and fits[4][1] > 0.01


def near_descent(k: int) -> Candidate:
    """A lob's end seen by the camera: 0.70 m away, approaching at 2.25 m/s, falling from
    4 m/s under gravity (projected: row = -lambda Z / Y, m00 = pi (lambda r / Y)^2);
    its image steps grow from ~110 to ~180 px per image."""
    t = k * DT
    y, z = 0.70 - 2.25 * t, -4.0 * t - 4.905 * t * t
    return Candidate(320.0, -879.3 * z / y, math.pi * (879.3 * 0.02 / y) ** 2)


def test_near_fast_descent_passes_the_step_gate_about_its_prediction():
    steps = [near_descent(k + 1).row - near_descent(k).row for k in range(3)]
    assert max(steps) > 50 * SCALE  # beyond the seed's fixed row gate
    # the seed's gates about the last point only: the trace breaks at the long step
    res = feed(tracer(approach_compensation=True, step_from_prediction=False),
               [[near_descent(k)] for k in range(4)])
    assert res[-1].focus is None
    # also about the predicted position: focused on the 4th image
    res = feed(tracer(approach_compensation=True), [[near_descent(k)] for k in range(4)])
    assert [r.focus is not None for r in res] == [False, False, False, True]
    assert res[-1].point is not None and res[-1].focus.accel_px > 0


def test_a_long_step_off_the_predicted_course_is_refused():
    # the same long step, but sideways (off the course): a new trace, no focus
    cands = [near_descent(k) for k in range(4)]
    c = cands[3]
    cands[3] = Candidate(c.col + 60 * SCALE, cands[2].row + 30, c.m00)
    res = feed(tracer(approach_compensation=True), [[x] for x in cands])
    assert res[-1].focus is None and len(res[-1].traces) == 2


def test_coasting_look_alike_trace_does_not_swallow_a_ball_entering_far_from_it():
    # a static look-alike traced for 10 images, gone for 3; then a falling ball appears
    # 150 px above it: within the gap-wide gates about its last point (4 x 120 px) but
    # far from its prediction, so the ball starts a trace of its own and is focused on
    # its 4th image (glued to the look-alike's trace its fit would be rejected)
    still = Candidate(300.0, 300.0, M00)
    frames = [[still] for _ in range(10)] + [[] for _ in range(3)]
    frames += [[falling(k)] for k in range(4)]
    res = feed(tracer(), frames)
    look_alike_id = res[9].traces[0].id
    f = res[-1].focus
    assert f is not None and f.id != look_alike_id and len(f.points) == 4
    assert res[-1].point is not None


def test_the_seeds_sign_test_alone_refuses_a_too_flat_fall():
    """min_vert_accel_g = 0 leaves only the seed's test: the image acceleration must beat
    0.001 seed px per frame^2, i.e. 0.001 x lambda_p / 366 px here (the gravity test,
    accel >= 0 at 0, passes all of these)."""
    thr = 0.001 * SCALE  # 0.0024 px / frame^2
    for a, focused in ((0.8 * thr, False), (0.0, False), (1.25 * thr, True)):
        res = feed(tracer(min_vert_accel_g=0.0), [[falling(k, a=a)] for k in range(8)])
        assert (res[-1].focus is not None) is focused, a
        assert res[-1].traces[0].chi2 < 1e-6  # an exact parabola: only the sign test decides
    # 1.5x the unscaled 0.001: below the threshold once scaled by lambda_p / 366
    res = feed(tracer(min_vert_accel_g=0.0), [[falling(k, a=0.0015)] for k in range(8)])
    assert all(r.focus is None for r in res)


def _step_after_three(du: float, dv: float) -> Tracer:
    tr = tracer()
    feed(tr, [[falling(k)] for k in range(3)])
    nxt = falling(3)
    last = falling(2)
    # the 4th set (du, dv) off the trace's last point: the other coordinate on course
    col = last.col + du if du else nxt.col
    row = last.row + dv if dv else nxt.row
    tr.update(3 * DT, [Candidate(col, row, nxt.m00)])
    return tr


@pytest.mark.parametrize("axis", ["u", "v"])
def test_step_gates_are_50_seed_px_scaled_from_both_sides(axis):
    """|u_i - u_(i-1)| < 50 px and |v_i - v_(i-1)| < 50 px in seed pixels, scaled by
    lambda_p / 366 (120 px here): a 45 px x s step continues the trace, 55 px x s breaks
    it (both far beyond the prediction gate, so the step about the last point decides)."""
    for seed_px, traces in ((45.0, 1), (55.0, 2)):
        step = seed_px * SCALE
        tr = _step_after_three(step if axis == "u" else 0.0, step if axis == "v" else 0.0)
        assert len(tr.traces) == traces, (axis, seed_px)
        assert len(tr.traces[0].points) == (4 if traces == 1 else 3)


@pytest.mark.parametrize("speck_at", [0, 2, 4])
def test_a_one_image_speck_does_not_swallow_a_ball_appearing_far_from_it(speck_at):
    """A lone orange set, unseen for 1-5 images, had gates widened by its misses to the
    whole image (a lone point has no course): the ball appearing ~370 px away joined its
    trace, focused later and brought the speck into its backlog, ~1 m off."""
    lam, r = 879.3, 0.02

    def ball(k):  # a 3-D flight projected (the approach compensation on, as configured)
        t = k * DT
        y, z = 3.0 - 5.0 * t, 0.3 + 1.0 * t - 0.5 * 9.81 * t * t
        return Candidate(320 + lam * 0.1 / y, 240 - lam * z / y, math.pi * (lam * r / y) ** 2)

    tr = Tracer(TracerConfig(), VisionConfig(), SCALE, DT, r, axis_row_px=240.0)
    focus_at = None
    for k in range(20):
        cands = [Candidate(60.0, 420.0, 150.0)] if k == speck_at else []
        if k >= 5:
            cands.append(ball(k - 5))
        res = tr.update(k * DT, cands)
        if res.focus is not None and focus_at is None:
            focus_at = k - 5
            assert all(p.col > 300 for p in res.focus.points)  # the ball's, not the speck
    assert focus_at == 3  # as without the speck


@pytest.mark.parametrize("length", [8, 9, 12])
def test_a_minimum_trace_length_above_the_fit_window_still_focuses(length):
    """The length was counted after the cut to fit_window (8): 9 and more never focused."""
    tr = tracer(min_trace_length=length)
    out = feed(tr, [[falling(k)] for k in range(16)])
    first = next(k for k, r in enumerate(out) if r.focus is not None)
    assert first == length - 1
