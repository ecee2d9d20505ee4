"""The tracer (SPEC section 3 step 5): pixel sets linked across images into traces, the
focus on the trace that looks most like a ball in flight.

Every image, the candidates (pixel sets that passed the single-set criteria) are assigned
greedily, nearest to the prediction first, to the live traces within the step gates;
the rest start new traces. A trace missing for more than ``max_missed_frames`` images is
dropped. Several traces live side by side, so a static orange look-alike is traced too but
does not take the focus from the ball.

Criteria (TracerConfig; seed pixels scaled by s = lambda_p / 366 at run time):

* steps:   |u_i - u_{i-1}| < max_step_u_seed_px s,  |v_i - v_{i-1}| < max_step_v_seed_px s
           (times the number of images since the trace was last seen), and (beyond the
           seed) the area within area_ratio_min..max of the last one; beyond the
           seed, with ``step_from_prediction`` a trace with a course (>= 2 points) also
           takes a point within pred_gate x those gates of its prediction (a near ball falling at
           4-5 m/s steps ~130 px per image at 0.6 m on the 879 px, 50 Hz camera, more than
           the seed's 50 px x s = 120 px), and a coasting trace (>= 2 points) is continued
           only within one image's gates of its prediction (the gap-wide gates about its
           last point let a dead look-alike's trace swallow a ball entering the image far
           from it);
* length:  the current segment has >= min_trace_length points (seed: "length > 3");
           points may come from sets that pass the single-set criteria only at the track
           floor (``Candidate.full`` False); the focus is taken only on an image whose
           set is full, and a focus whose new set is not full coasts (no measurement);
           once the fit window holds min_trace_length full points, the fit (chi2,
           accelerations, approach) uses the full points alone;
* age:     only points younger than max_trace_age_s (seed: 600 ms) take part in the fit.
           The seed kills a trace that old; our launcher's slow serves fly longer than
           600 ms, so here the age bounds a sliding window instead;
* shape:   a least-squares quadratic v(k) = a + b k + c k^2 over the last ``fit_window``
           points of the segment (k = time in nominal frame periods), and
               chi2 = sum_i ((v_i - v_fit(k_i)) / sigma_i)^2 / (n - 3),
               sigma_i = chi2_sigma_seed_px s + chi2_sigma_rel d_i    (d_i blob diameter)
           i.e. the residual variance over the assumed centroid noise (reduced chi-square,
           so ~1 for a perfect parabola seen with that noise); eligible when < max_chi2;
* acceleration: the seed's v_i - 2 v_{i-1} + v_{i-2} < -0.001 is written for the seed's
           upward-positive v on the inverted CCD; with our v growing DOWNWARD the falling
           ball has a positive second difference. We test the fitted 2c (the second
           difference of the fitted parabola, px/frame^2, less noisy than a raw triple):
               -(2c) / s < max_vert_accel_seed_px            (seed's sign, translated)
               2c > min_vert_accel_g * g dt^2 sqrt(m00) / (sqrt(pi) r)   (beyond the seed)
           the second: gravity's image acceleration at the blob's distance
           Y = sqrt(pi) r lambda_p / sqrt(m00) is lambda_p g dt^2 / Y px/frame^2;
* approach: with an eye-in-hand camera v = -lambda_p Z / Y also bends as Y shrinks; with
           ``approach_compensation`` each v_i is first rescaled to the current distance,
           v_i Y_i / Y_now, with Y_i from a straight-line fit of 1/sqrt(m00_i) ~ Y_i, which
           removes that bend (the criteria stay loose on purpose for the camera's own
           motion). Every approaching fit is compensated, also a short window's noisy
           one: uncompensated, a rising far ball's image acceleration is cut by
           ~2 dZ/dt |dY/dt| / (g Y) and fails the gravity test at 4 points;
* bounce:  at the table the vertical velocity flips, the parabola breaks. A new point that
           lies more than ``bounce_sigma`` sigma ABOVE the segment's prediction (smaller
           row), on its horizontal course and of the same size, starts a new quadratic
           segment of the same trace; while that segment is
           shorter than min_trace_length the trace keeps a focus it had (bounce hold),
           judged by the step gates only.

* approach (beyond the seed): the ball comes toward the robot, so its distance
           Y_i = sqrt(pi) r lambda_p / sqrt(m00_i) shrinks; the straight-line fit of Y_i over
           the window gives the approach speed, which must reach min_approach_mps once the
           window is full (fit_window points), and be within two standard errors of it
           before (short windows are noisy). A static orange look-alike seen by the
           swaying eye-in-hand camera can "fall" in the image; it never approaches.

Focus: among eligible traces, approaching ones first, then the lowest chi2; the current
focus keeps it unless another trace approaches and it does not, or (both alike) the
other's chi2 is below ``focus_keep_factor`` times its own (no flicker). ``confirmed``:
eligible with a full, approaching window (the pipeline only narrows its search to the ROI
around a confirmed focus, so a wrong early focus cannot blind it to the real ball).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from core.config import SEED_IMAGE_DISTANCE_PX, TracerConfig, VisionConfig
from core.frames import GRAVITY_MPS2

#: relative distance noise of a blob, sigma_Y / Y ~ Y_NOISE / sqrt(m00) (pixel counting
#: on blurred, noisy edges); the floor of the approach speed's standard error
Y_NOISE = 0.5
#: at most this many traces are kept (the oldest-missed are dropped first)
MAX_TRACES = 24


@dataclass(frozen=True, slots=True)
class Candidate:
    """One pixel set offered to the tracer (full-image pixels). ``ref`` is opaque."""

    col: float
    row: float
    m00: float
    ref: object = None
    full: bool = True  # passes the seed's m00 minimum (False: only the track floor)


@dataclass(slots=True)
class TracePoint:
    t_s: float
    col: float
    row: float
    m00: float
    ref: object = None
    full: bool = True


@dataclass
class Trace:
    """A sequence of pixel sets believed to be one object. ``seg_start`` indexes the first
    point of the current quadratic segment (a bounce starts a new one)."""

    id: int
    points: list[TracePoint] = field(default_factory=list)
    seg_start: int = 0
    missed: int = 0
    chi2: float = math.inf
    accel_px: float = 0.0
    eligible: bool = False
    bounces: int = 0
    hit_this_frame: bool = False
    approach_mps: float = 0.0
    approaching: bool = False
    confirmed: bool = False
    #: capture time of the newest point the pipeline has reported as a measurement (its
    #: focus or backlog); -inf: none yet
    reported_until_s: float = -math.inf

    @property
    def last(self) -> TracePoint:
        return self.points[-1]

    def segment(self) -> list[TracePoint]:
        return self.points[self.seg_start:]


@dataclass(frozen=True)
class TracerResult:
    """focus: the focused trace (None = no ball); point: its newest point when it was seen
    in this image (None while it is coasting)."""

    focus: Trace | None
    point: TracePoint | None
    traces: tuple[Trace, ...]


def _fit_quadratic(k: list[float], y: list[float],
                   w2: list[float]) -> tuple[float, float, float] | None:
    """Weighted least squares y ~ p0 + p1 k + p2 k^2 with weights w2 (= 1 / sigma^2);
    returns (p0, p1, p2), None when the points do not fix a parabola.

    Normal equations (A^T W A) p = A^T W y, the 3x3 system solved by Cramer's rule in plain
    Python (a trace has at most fit_window points: far cheaper than numpy calls)."""
    s0 = s1 = s2 = s3 = s4 = t0 = t1 = t2 = 0.0
    for ki, yi, wi in zip(k, y, w2, strict=True):
        kk = ki * ki
        s0 += wi
        s1 += wi * ki
        s2 += wi * kk
        s3 += wi * kk * ki
        s4 += wi * kk * kk
        t0 += wi * yi
        t1 += wi * ki * yi
        t2 += wi * kk * yi
    # | s0 s1 s2 |       | t0 |
    # | s1 s2 s3 | p  =  | t1 |
    # | s2 s3 s4 |       | t2 |
    c0 = s2 * s4 - s3 * s3
    c1 = s1 * s4 - s3 * s2
    c2 = s1 * s3 - s2 * s2
    det = s0 * c0 - s1 * c1 + s2 * c2
    if not abs(det) > 1e-12 * max(s0 * s2 * s4, 1e-300):
        return None
    p0 = (t0 * c0 - s1 * (t1 * s4 - s3 * t2) + s2 * (t1 * s3 - s2 * t2)) / det
    p1 = (s0 * (t1 * s4 - s3 * t2) - t0 * c1 + s2 * (s1 * t2 - t1 * s2)) / det
    p2 = (s0 * (s2 * t2 - t1 * s3) - s1 * (s1 * t2 - t1 * s2) + t0 * c2) / det
    return p0, p1, p2


def _fit_line(x: list[float], y: list[float]) -> tuple[float, float]:
    """Ordinary least squares y ~ a + b x; returns (a, b)."""
    n = len(x)
    xm, ym = sum(x) / n, sum(y) / n
    sxx = sxy = 0.0
    for xi, yi in zip(x, y, strict=True):
        sxx += (xi - xm) * (xi - xm)
        sxy += (xi - xm) * (yi - ym)
    b = sxy / sxx if sxx > 0 else 0.0
    return ym - b * xm, b


class Tracer:
    """Stateful tracer over a stream of images. Thresholds: ``TracerConfig`` (seed px) and
    ``VisionConfig``; ``scale`` = lambda_p / 366; ``ball_radius_m`` for the gravity and
    approach tests; ``axis_row_px``: row of the optical-axis pixel (about which the
    approach compensation rescales v)."""

    def __init__(self, tcfg: TracerConfig, vcfg: VisionConfig, scale: float,
                 frame_period_s: float, ball_radius_m: float = 0.02,
                 axis_row_px: float = 240.0):
        if not (scale > 0 and frame_period_s > 0 and ball_radius_m > 0):
            raise ValueError("scale, frame_period_s and ball_radius_m must be positive")
        self.tcfg = tcfg
        self.vcfg = vcfg
        self.scale = scale
        self.dt = frame_period_s
        self.r = ball_radius_m
        self.axis_row_px = float(axis_row_px)  # row of the optical-axis pixel (Z = 0)
        self.traces: list[Trace] = []
        self.focus_id: int | None = None
        self._next_id = 1

    # ------------------------------------------------------------------ config / state
    def set_config(self, tcfg: TracerConfig) -> None:
        self.tcfg = TracerConfig.model_validate(tcfg.model_dump())

    def reset(self) -> None:
        self.traces.clear()
        self.focus_id = None

    def focus_trace(self) -> Trace | None:
        return next((t for t in self.traces if t.id == self.focus_id), None)

    # ------------------------------------------------------------------ prediction
    def predict(self, trace: Trace, t_s: float) -> tuple[float, float]:
        """Image position (col, row) of ``trace`` at ``t_s``: quadratic (row) / linear (col)
        extrapolation of the current segment's last points."""
        seg = trace.segment()[-self.vcfg.fit_window:]
        if len(seg) < 2:
            p = trace.last
            return p.col, p.row
        k = [(p.t_s - t_s) / self.dt for p in seg]
        cols = [p.col for p in seg]
        rows = [p.row for p in seg]
        fit = _fit_quadratic(k, rows, [1.0] * len(k)) if len(seg) >= 3 else None
        if fit is not None:
            row0 = fit[0]
        elif k[-1] != k[-2]:
            row0 = rows[-1] - k[-1] * (rows[-1] - rows[-2]) / (k[-1] - k[-2])
        else:
            row0 = rows[-1]
        col0 = _fit_line(k[-4:], cols[-4:])[0]
        return float(col0), float(row0)

    # ------------------------------------------------------------------ per image
    def update(self, t_s: float, candidates: list[Candidate]) -> TracerResult:
        """Feed one image's candidates (captured at ``t_s``); returns the focus."""
        tc, s = self.tcfg, self.scale
        for tr in self.traces:
            tr.hit_this_frame = False
        # --- association: greedy on the distance to each trace's prediction
        pairs = []
        for ti, tr in enumerate(self.traces) if candidates else ():
            course = len(tr.segment()) >= 2
            # a lone point has no course to widen its gates with the images it went unseen:
            # after 2-5 of them a one-image speck's gates spanned the whole image and took
            # in a ball appearing anywhere (its backlog then began with the speck, ~1 m off)
            gap = tr.missed + 1 if course else 1
            g1u, g1v = tc.max_step_u_seed_px * s, tc.max_step_v_seed_px * s
            gu, gv = g1u * gap, g1v * gap
            lo, hi = tc.area_ratio_min**gap, tc.area_ratio_max**gap
            last = tr.last
            # a trace with a course (>= 2 points in its segment) is also continued within
            # pred_gate x one image's gates of its prediction (step_from_prediction): a near
            # ball's fall outgrows the gates about its last point. A coasting one is continued only
            # there (the gap-wide gates about its last point let a dead look-alike's trace
            # swallow a ball entering the image far from it)
            coasting = tr.missed > 0 and course
            by_pred = course and tc.step_from_prediction
            pred = None  # the prediction only for a trace with a candidate in its gates
            for ci, c in enumerate(candidates):
                ratio = c.m00 / max(last.m00, 1e-9)
                if not lo < ratio < hi:
                    continue
                near_last = abs(c.col - last.col) < gu and abs(c.row - last.row) < gv
                if not (near_last or by_pred):
                    continue
                if pred is None:
                    pred = self.predict(tr, t_s)
                du, dv = abs(c.col - pred[0]), abs(c.row - pred[1])
                if coasting:
                    if not (near_last and du < g1u and dv < g1v):
                        continue
                elif not (near_last or (by_pred and du < tc.pred_gate * g1u
                                        and dv < tc.pred_gate * g1v)):
                    continue
                pairs.append((math.hypot(c.col - pred[0], c.row - pred[1]), ti, ci))
        pairs.sort(key=lambda x: x[0])
        used_t, used_c = set(), set()
        for _d, ti, ci in pairs:
            if ti in used_t or ci in used_c:
                continue
            used_t.add(ti)
            used_c.add(ci)
            self._extend(self.traces[ti], t_s, candidates[ci])
        # --- unseen traces coast, then die
        for ti, tr in enumerate(self.traces):
            if ti not in used_t:
                tr.missed += 1
        self.traces = [tr for tr in self.traces if tr.missed <= tc.max_missed_frames]
        # --- new traces for unclaimed candidates
        for ci, c in enumerate(candidates):
            if ci not in used_c:
                tr = Trace(id=self._next_id,
                           points=[TracePoint(t_s, c.col, c.row, c.m00, c.ref, c.full)])
                tr.hit_this_frame = True
                self._next_id += 1
                self.traces.append(tr)
        if len(self.traces) > MAX_TRACES:
            self.traces.sort(key=lambda t: (t.id != self.focus_id, t.missed, -len(t.points)))
            del self.traces[MAX_TRACES:]
        # --- evaluate and focus
        for tr in self.traces:
            self._evaluate(tr, t_s)
        self._choose_focus()
        f = self.focus_trace()
        # a set under the seed's m00 minimum (track floor) continues the trace but is no
        # measurement: the focus then coasts through that image
        point = f.last if (f is not None and f.hit_this_frame and f.last.full) else None
        return TracerResult(focus=f, point=point, traces=tuple(self.traces))

    def _sigma(self, m00: float) -> float:
        """Assumed centroid noise of a set of m00 pixels (diameter d = 2 sqrt(m00 / pi))."""
        d = 2 * math.sqrt(max(m00, 0.0) / math.pi)
        return self.vcfg.chi2_sigma_seed_px * self.scale + self.vcfg.chi2_sigma_rel * d

    def _extend(self, tr: Trace, t_s: float, c: Candidate) -> None:
        seg = tr.segment()
        if len(seg) >= 3:
            pc, pr = self.predict(tr, t_s)
            sig = self._sigma(c.m00)
            last = tr.last
            # bounce: the ball is above where the falling parabola puts it, while it keeps
            # its horizontal course and its size (a look-alike elsewhere does not)
            tc = self.tcfg
            if (c.row < pr - tc.bounce_sigma * sig
                    and abs(c.col - pc) < tc.bounce_sigma * sig + 0.25 * abs(pc - last.col) + 2
                    and tc.bounce_area_ratio_min < c.m00 / last.m00
                    < tc.bounce_area_ratio_max):
                tr.seg_start = len(tr.points)
                tr.bounces += 1
        tr.points.append(TracePoint(t_s, c.col, c.row, c.m00, c.ref, c.full))
        tr.missed = 0
        tr.hit_this_frame = True
        # keep memory bounded: the fit never needs more than fit_window + a few points
        keep = max(self.vcfg.fit_window, self.tcfg.min_trace_length) + 4
        if tr.seg_start > 0 and len(tr.points) > keep:
            drop = min(tr.seg_start, len(tr.points) - keep)
            del tr.points[:drop]
            tr.seg_start -= drop
        elif tr.seg_start == 0 and len(tr.points) > 4 * keep:
            del tr.points[: len(tr.points) - keep]

    def _evaluate(self, tr: Trace, t_s: float) -> None:
        """chi2 of the quadratic fit of the (approach-compensated) rows + the criteria.
        The length criterion counts the segment's points younger than max_trace_age_s; the
        fit takes the newest fit_window of them (counted after the cut to fit_window, a
        min_trace_length above it could never be met: no focus at all)."""
        tc = self.tcfg
        aged = [p for p in tr.segment() if t_s - p.t_s < tc.max_trace_age_s]
        tr.eligible = False
        tr.chi2 = math.inf
        if len(aged) < max(tc.min_trace_length, 4):
            return
        pts = aged[-self.vcfg.fit_window:]
        n_window = len(pts)
        # points from sets that pass only the track floor (partly hidden, blurred, at the
        # m00 minimum) are the least accurate: once the window holds enough full ones, the
        # fit uses those alone (one displaced early point bends a short parabola)
        full_pts = [p for p in pts if p.full]
        if len(full_pts) < n_window and len(full_pts) >= max(
                min(tc.min_trace_length, self.vcfg.fit_window), 4):
            pts = full_pts
        n = len(pts)
        t_last = pts[-1].t_s
        k = [(p.t_s - t_last) / self.dt for p in pts]
        sqrt_m00 = [math.sqrt(max(p.m00, 1e-9)) for p in pts]
        # approach: Y_i = sqrt(pi) r lambda / sqrt(m00_i), straight line in time
        lam = self.scale * SEED_IMAGE_DISTANCE_PX
        c_y = math.sqrt(math.pi) * self.r * lam
        y_m = [c_y / q for q in sqrt_m00]
        tt = [ki * self.dt for ki in k]
        a1, b1 = _fit_line(tt, y_m)
        tr.approach_mps = -b1
        # standard error of that slope, sqrt(s^2 / sum (t - tbar)^2), with s at least the
        # pixel-count noise of m00 (sigma_Y / Y ~ Y_NOISE / sqrt(m00)): 4 points say little
        yfit = [a1 + b1 * ti for ti in tt]
        s2_fit = sum((yi - fi) ** 2 for yi, fi in zip(y_m, yfit, strict=True)) / (n - 2)
        s2_floor = sum((Y_NOISE * yi / q) ** 2 for yi, q in zip(y_m, sqrt_m00, strict=True)) / n
        tm = sum(tt) / n
        sxx = sum((ti - tm) ** 2 for ti in tt)
        se = math.sqrt(max(s2_fit, s2_floor) / sxx) if sxx > 0 else math.inf
        ratio = [1.0] * n
        if tc.approach_compensation and tr.approach_mps > 0 and min(yfit) > 0:
            # a receding or static fit is not compensated. A short window's approach speed
            # is noisy, but without the compensation a rising, approaching far ball's image
            # acceleration is cut by ~2 dZ/dt |dY/dt| / (g Y) (often below the gravity
            # test) until the window is long enough to be confident
            ratio = [fi / yfit[-1] for fi in yfit]
        # v about the optical-axis row: v = -lambda Z / Y, so v Y_i / Y_now ~ Z_i
        v = [(p.row - self.axis_row_px) * ri for p, ri in zip(pts, ratio, strict=True)]
        sig = [self._sigma(p.m00) * ri for p, ri in zip(pts, ratio, strict=True)]
        w2 = [1.0 / (si * si) for si in sig]
        fit = _fit_quadratic(k, v, w2)
        if fit is None:
            return
        p0, p1, p2 = fit
        chi2 = 0.0
        for ki, vi, wi in zip(k, v, w2, strict=True):
            r = vi - (p0 + p1 * ki + p2 * ki * ki)
            chi2 += r * r * wi
        tr.chi2 = chi2 / (n - 3)
        tr.accel_px = 2 * p2
        # seed: v_i - 2 v_{i-1} + v_{i-2} < -0.001 in its upward-positive v (see docstring)
        seed_ok = -tr.accel_px / self.scale < tc.max_vert_accel_seed_px
        g_img = GRAVITY_MPS2 * self.dt**2 * sqrt_m00[-1] / (math.sqrt(math.pi) * self.r)
        grav_ok = tr.accel_px >= tc.min_vert_accel_g * g_img
        tr.approaching = tc.min_approach_mps <= 0 or tr.approach_mps >= tc.min_approach_mps
        full = n_window >= self.vcfg.fit_window
        # a short window only has to be compatible with approaching (2 standard errors)
        maybe = tc.min_approach_mps <= 0 or tr.approach_mps + 2 * se >= tc.min_approach_mps
        # the focus is taken only on an image whose set passes the m00 minimum itself
        newest_ok = tr.last.full or tr.id == self.focus_id
        tr.eligible = bool(seed_ok and grav_ok and tr.chi2 < tc.max_chi2 and newest_ok
                           and (tr.approaching if full else maybe))
        tr.confirmed = tr.eligible and full and tr.approaching

    def _in_bounce_hold(self, tr: Trace) -> bool:
        return (tr.bounces > 0 and len(tr.segment()) < max(self.tcfg.min_trace_length, 4)
                and tr.missed == 0)

    def _choose_focus(self) -> None:
        cur = self.focus_trace()
        elig = [t for t in self.traces if t.eligible]
        # approaching traces first, then the lowest chi2
        best = min(elig, key=lambda t: (not t.approaching, t.chi2)) if elig else None
        if cur is not None and (cur.eligible or self._in_bounce_hold(cur)):
            if (best is not None and best.id != cur.id and cur.eligible
                    and ((best.approaching and not cur.approaching)
                         or (best.approaching == cur.approaching
                             and best.chi2 < self.vcfg.focus_keep_factor * cur.chi2))):
                self.focus_id = best.id
            return
        if cur is not None and cur.missed > 0 and best is None:
            return  # coasting through a short dropout (it dies after max_missed_frames)
        self.focus_id = best.id if best is not None else None
