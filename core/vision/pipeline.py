"""The vision sensor, frame -> focused ball features (SPEC section 3 steps 2-5).

Per image:
1. search: once a focus is confirmed (``Trace.confirmed``), only a window (ROI) of
   half-size roi_half_size_seed_px s (+ the ball's radius) around the trace's predicted
   position, otherwise the whole frame; either is classified decimated by
   ``search_decimation`` (every n-th pixel, with the table pooled to 5 bits) and each
   coarse blob (``coarse_boxes``: outer contours only) is refined at full resolution (full
   table) in its padded bounding box, keeping every pixel set found there;
2. single-set criteria on each full-resolution blob (``core.vision.features``); sets that
   pass them only at the track floor (TracerConfig.track_m00_factor) are offered to the
   tracer as not ``full`` (they extend traces, never measure the focus); a blob cut
   by the image border is judged on the circle through its visible outline, is offered to
   the tracer as that circle (centre, pi R^2), and, with ``pose_correct_border``, that
   circle replaces its m00/centroid in the focus features; likewise a focus blob that
   fills less than OCCLUDED_FILL of the circle through its convex hull (partly hidden by a
   foreground object) is measured by that circle; any other focus set is measured, with
   ``pose_correct_coverage`` and a known ball colour, by the ball's coverage integral
   around it (``core.vision.coverage``: sub-pixel, blur-proof; a crop around every
   candidate is kept for it), and where that cannot be trusted (a background of more than
   one colour) or without it, with ``pose_correct_blur``, an elongated set (motion blur) by
   the disc area from its second moments (``deblurred_area``);
3. the tracer links candidates into traces and names the focus.

When the focus is lost for more than max_missed_frames the next image is searched full
frame. Garbage (wrong dtype/shape) raises ValueError naming the problem; an all-black or
all-orange image simply gives no focus.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from core.config import REPO_ROOT, CalibrationConfig, RigConfig, TracerConfig, VisionConfig
from core.frames import BallFeatures, Frame
from core.vision.blobs import Blob, coarse_boxes, label_mask
from core.vision.classify import ColourLUT, HsvThreshold, check_image, load_classifier
from core.vision.coverage import MARGIN_PX, coverage_area
from core.vision.features import (
    Circle,
    blob_features,
    deblurred_area,
    hull_circle,
    single_set_ok,
    visible_outline_circle,
)
from core.vision.split import shading_split
from core.vision.tracer import Candidate, Trace, Tracer, TracerResult


@dataclass
class FocusResult:
    """The focused ball in one image. features: distorted pixel coordinates (border-corrected
    when ``truncated``); raw_features: the blob as measured."""

    features: BallFeatures
    trace_id: int
    chi2: float
    n_images: int
    roi_used: bool
    t_capture_s: float
    timings_ms: dict[str, float] = field(default_factory=dict)
    raw_features: BallFeatures | None = None
    truncated: bool = False
    seq: int = -1
    #: the features' m00 is the ball's coverage area (``core.vision.coverage``)
    coverage: bool = False
    #: the focused trace's earlier measurements not reported before, oldest first: when a
    #: trace first becomes the focus (after ``min_trace_length`` images) the images that
    #: built it are measurements of the same ball too (``vision.focus_backlog``)
    backlog: tuple[FocusResult, ...] = ()


#: a set filling at least this share of its bounding box is solid enough for the shading
#: split (an ellipse fills pi/4 = 0.785; a speckled, half-classified patch far less)
SPLIT_SOLIDITY = 0.6

#: a blob filling less than this share of the circle through its hull is taken as partly
#: hidden (occluded) and measured by that circle
OCCLUDED_FILL = 0.85


@dataclass(frozen=True)
class _Ref:
    """What the pipeline remembers about a candidate (for the focus features/overlay):
    the blob, the circle through its visible outline when cut by the border, and its
    label window (for the occlusion check on the focus only)."""

    blob: Blob
    circle: Circle | None
    labels: np.ndarray | None = None
    label: int = 0
    origin: tuple[int, int] = (0, 0)
    #: (image crop, the set's mask, every ball pixel's mask) around the set, for its
    #: coverage area (``pose_correct_coverage``); None when not taken
    crop: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def occluded_circle(self) -> Circle | None:
        if self.labels is None:
            return None
        c = hull_circle((self.labels == self.label).astype(np.uint8), self.origin)
        b = self.blob
        if c is None or not b.m00 < OCCLUDED_FILL * math.pi * c.radius_px**2:
            return None
        # the circle must stay close to the blob: its diameter at most ~2x the visible extent
        if 2 * c.radius_px > 2.2 * (max(b.w_bb_px, b.h_bb_px) + 1):
            return None
        return c


def resolve_classifier(vcfg: VisionConfig, cal: CalibrationConfig | None = None
                       ) -> ColourLUT | HsvThreshold:
    """The configured classifier: the calibration's colour table (trained on this camera's
    image) if set, else the configured LUT file, else the HSV thresholds."""
    path = cal.colour_table if cal is not None and cal.colour_table else vcfg.classifier_path
    if path:
        p = Path(path)
        if not p.is_absolute():
            d = Path(vcfg.data_dir)
            p = (d if d.is_absolute() else REPO_ROOT / d) / p
        return load_classifier(p)
    return HsvThreshold(vcfg.hsv_lo, vcfg.hsv_hi)


def ball_colour_dir(c: ColourLUT | HsvThreshold, vcfg: VisionConfig) -> np.ndarray | None:
    """The ball's colour direction for the coverage area: the trained LUT's, else
    ``vision.ball_colour_bgr``; None (the set's own area is used) without either, or with
    ``pose_correct_coverage`` off."""
    if not vcfg.pose_correct_coverage:
        return None
    d = getattr(c, "ball_colour_dir", None)
    if d is None and vcfg.ball_colour_bgr is not None:
        d = np.asarray(vcfg.ball_colour_bgr, dtype=np.float64)
        d = d / np.linalg.norm(d)
    return d


def _coarse_of(c: ColourLUT | HsvThreshold) -> ColourLUT | HsvThreshold:
    """The classifier for the decimated search: a LUT above 5 bits is pooled to 5 bits (a
    coarse bin is ball if any of its fine bins is; 16-bit indices are cheaper)."""
    return c.coarsened(5) if isinstance(c, ColourLUT) and c.bits > 5 else c


class VisionPipeline:
    """Stateful per-camera vision sensor (one instance per image stream). The ROI is searched
    only while the confirmed focus was seen in the previous image; otherwise the whole
    frame."""

    def __init__(self, cfg: RigConfig):
        self.width = cfg.camera.width_px
        self.height = cfg.camera.height_px
        self.frame_period_s = cfg.camera.frame_period_s
        self.radius_m = cfg.ball.radius_m
        self.vcfg = cfg.vision
        self.cal = cfg.calibration
        self.scale = self.cal.seed_scale
        self.classifier: ColourLUT | HsvThreshold
        self._use_classifier(resolve_classifier(self.vcfg, self.cal))
        self.tracer = Tracer(cfg.tracer, self.vcfg, self.scale, self.frame_period_s,
                             self.radius_m, self.height / 2 + self.cal.optical_axis_px[1])
        self._overlay: np.ndarray | None = None
        self._last: TracerResult | None = None
        self._cfg = cfg
        self._lens_ref: tuple[float, float] | None = None  # (X, Z) of the reference lens
        self._shift = (0.0, 0.0)  # this image's lens (dX, dZ) from it (``_lens_shift``)
        self._pose = None
        self._last_mask: tuple[np.ndarray, tuple[int, int], int] | None = None

    # ------------------------------------------------------------------ operator controls
    @property
    def tracer_config(self) -> TracerConfig:
        return self.tracer.tcfg

    def set_tracer(self, t: TracerConfig | dict) -> None:
        """New tracer thresholds from the next image on (validated; ValueError keeps the old)."""
        data = t.model_dump() if isinstance(t, TracerConfig) else dict(t)
        try:
            new = TracerConfig.model_validate(data)
        except Exception as err:
            raise ValueError(f"tracer settings refused: {err}") from None
        self.tracer.set_config(new)

    def set_classifier(self, c: ColourLUT | HsvThreshold | str | Path | None) -> None:
        """A trained LUT (object or .npz path), HSV thresholds, or None = config default."""
        if c is None:
            c = resolve_classifier(self.vcfg, self.cal)
        elif isinstance(c, str | Path):
            c = load_classifier(c)
        elif not isinstance(c, ColourLUT | HsvThreshold):
            raise ValueError(f"not a classifier: {type(c).__name__}")
        self._use_classifier(c)

    def _use_classifier(self, c: ColourLUT | HsvThreshold) -> None:
        self._coarse = _coarse_of(c)
        self.classifier = c
        self._ball_dir = ball_colour_dir(c, self.vcfg)

    def set_calibration(self, cal: CalibrationConfig) -> None:
        """A new calibration; a changed colour table is loaded first (ValueError naming the
        file keeps the old calibration and classifier)."""
        new = CalibrationConfig.model_validate(cal.model_dump())
        if new.colour_table != self.cal.colour_table:
            self._use_classifier(resolve_classifier(self.vcfg, new))
        self.cal = new
        self.scale = self.cal.seed_scale
        self.tracer.scale = self.scale
        self.tracer.axis_row_px = self.height / 2 + self.cal.optical_axis_px[1]

    def reset(self) -> None:
        self.tracer.reset()
        self._overlay = None
        self._last = None
        self._lens_ref = None

    def last_overlay(self) -> np.ndarray | None:
        return self._overlay

    # ------------------------------------------------------------------ search
    def _thresholds(self) -> tuple[float, float, float]:
        tc = self.tracer.tcfg
        return tc.min_m00_seed_px2 * self.scale**2, tc.min_fill, \
            self.vcfg.max_blob_fraction * self.width * self.height

    def _window_candidates(self, img: np.ndarray,
                           box: tuple[int, int, int, int]) -> list[Candidate]:
        """Classify img[r0:r1, c0:c1] at full resolution; candidates passing the single-set
        criteria (every pixel set in the window, so a coarse blob that is two sets at full
        resolution yields both)."""
        c0, c1, r0, r1 = box
        mask = self.classifier.classify(img[r0:r1, c0:c1])
        n, labels, stats, cents = label_mask(mask)
        self._last_mask = (mask, (c0, r0), 1)
        if n <= 1:
            return []
        min_m00, min_fill, max_m00 = self._thresholds()
        seed_m00, seed_fill = min_m00, min_fill
        # the track floor (TracerConfig.track_m00_factor f): both single-set criteria are
        # area tests, m00 > min_m00 and m00 > (min_fill side)^2; the floor scales both
        # areas by f (a motion-blurred ball is elongated along its path and fails the fill
        # test first). Only a set passing the seed's own criteria is "full".
        f = self.tracer.tcfg.track_m00_factor
        min_m00, min_fill = min_m00 * f, min_fill * math.sqrt(f)
        # every pixel set above the m00 floor (the same test as below, done in numpy):
        # a coarse blob may be two pixel sets at full resolution (a ball next to an orange
        # look-alike merges in the decimated mask), so a refinement keeps them all
        areas = stats[1:, cv2.CC_STAT_AREA]
        labs = (np.nonzero((areas > min_m00) & (areas <= max_m00))[0] + 1).tolist()
        tc = self.tracer.tcfg
        # a flat patch holds >= split_flat_fraction f of its set's pixels, a sub-set at
        # least min_m00 of the rest: smaller sets cannot be split (no test needed)
        split_m00 = (min_m00 / (1 - tc.split_flat_fraction)
                     if tc.split_contrast > 0 and tc.split_flat_fraction < 1 else math.inf)
        focus = self.tracer.focus_trace()
        out, subs = [], []
        for lab in labs:
            a = int(stats[lab, cv2.CC_STAT_AREA])
            if a <= min_m00 or a > max_m00:
                continue
            x, y, w, h = (int(v) for v in stats[lab, :4])
            cx, cy = cents[lab]
            blob = Blob(float(a), float(c0 + cx), float(r0 + cy), c0 + x, c0 + x + w - 1,
                        r0 + y, r0 + y + h - 1, lab)
            circle = None
            if blob.touches_border(self.width, self.height):
                bm = (labels[y:y + h, x:x + w] == lab).astype(np.uint8)
                circle = visible_outline_circle(bm, (c0 + x, r0 + y), self.width, self.height)
                if circle is None or not self._truncated_ok(blob, circle, seed_fill):
                    continue
                full = a > seed_m00
            else:
                # a solid set (it fills SPLIT_SOLIDITY of its box; a speckled one has no
                # interior to judge) may be a ball merged with a flat patch, also when the
                # merged set fails the fill test (a wide patch)
                if (a >= split_m00 and a >= SPLIT_SOLIDITY * w * h
                        and not (focus is not None and self._is_focus_alone(focus, blob))):
                    subs += self._split_candidates(img, labels, stats[lab], lab, (c0, r0),
                                                   (min_m00, min_fill), (seed_m00, seed_fill))
                if not single_set_ok(blob, min_m00, min_fill):
                    continue
                full = single_set_ok(blob, seed_m00, seed_fill)
            win = labels[y:y + h, x:x + w] if circle is None else None
            crop = (self._crop(img, labels, mask, lab, (c0, r0), (x, y, w, h))
                    if circle is None and self._ball_dir is not None else None)
            ref = _Ref(blob, circle, win, lab, (c0 + x, r0 + y), crop)
            if circle is None:
                out.append(Candidate(blob.col_c, blob.row_c, blob.m00, ref, full=full))
            else:
                # cut by the border: the tracer judges the whole disc (its centre and
                # area pi R^2), not the visible part, whose area understates the size (the
                # distance of the approach fit) and whose centroid is pulled off the centre
                out.append(Candidate(circle.col_c, circle.row_c,
                                     math.pi * circle.radius_px**2, ref, full=full))
        return out + subs

    def _is_focus_alone(self, focus: Trace, blob: Blob) -> bool:
        """True when a set within the focus trace's step gates is too small to be the focus
        ball merged with a flat patch: the ball keeps >= area_ratio_min of its last size
        b (else the tracer would not take it), the patch >= f of the set, so such a set
        has m00 >= area_ratio_min b / (1 - f). (Saves the test on the focus ball itself.)"""
        tc, last = self.tracer.tcfg, focus.last
        if focus.missed > 0:
            return False
        s = self.scale
        col, row = self._to_image(last.col, last.row, last.m00)
        return (abs(blob.col_c - col) < tc.max_step_u_seed_px * s
                and abs(blob.row_c - row) < tc.max_step_v_seed_px * s
                and blob.m00 < tc.area_ratio_min * last.m00 / (1 - tc.split_flat_fraction))

    def _split_candidates(self, img: np.ndarray, labels: np.ndarray, stat: np.ndarray,
                          lab: int, origin: tuple[int, int], floor: tuple[float, float],
                          seed: tuple[float, float]) -> list[Candidate]:
        """The sub-sets of pixel set ``lab`` (a flat look-alike with a shaded ball in front
        of it, ``core.vision.split``) that pass the single-set criteria at the track floor
        ``floor`` (full: at the seed's ``seed``); sets cut by the image border are left out
        (their outline circle would mix the two objects). The focus features of a sub-set
        are its own moments, uncorrected."""
        c0, r0 = origin
        x, y, w, h = (int(v) for v in stat[:4])
        tc = self.tracer.tcfg
        sp = shading_split(img[r0 + y:r0 + y + h, c0 + x:c0 + x + w],
                           (labels[y:y + h, x:x + w] == lab).view(np.uint8),
                           tc.split_contrast, tc.split_flat_fraction, floor[0])
        if sp is None:
            return []
        out = []
        for j, sub in enumerate(sp.subsets, start=1):
            ox, oy = c0 + x + sub.x, r0 + y + sub.y
            blob = Blob(sub.m00, c0 + x + sub.col_c, r0 + y + sub.row_c, ox, ox + sub.w - 1,
                        oy, oy + sub.h - 1, j)
            if blob.touches_border(self.width, self.height) or not single_set_ok(blob, *floor):
                continue
            # measured as it is: the occlusion and blur corrections assume a whole set (on
            # rendered rallies its m00 is within 2 % of the disc's in the median, while
            # the circle through its hull is 6-19 % too large)
            out.append(Candidate(blob.col_c, blob.row_c, blob.m00, _Ref(blob, None),
                                 full=single_set_ok(blob, *seed)))
        return out

    def _truncated_ok(self, blob: Blob, c: Circle, min_fill: float) -> bool:
        """Fill criterion for a blob cut by the border: its pixels cover enough of the part
        of the fitted circle that lies inside the image (pi R^2 clipped, by rasterising)."""
        if not (0.5 < c.radius_px < max(self.width, self.height)):
            return False
        pad = 2
        x0 = max(int(c.col_c - c.radius_px) - pad, 0)
        x1 = min(int(c.col_c + c.radius_px) + pad + 1, self.width)
        y0 = max(int(c.row_c - c.radius_px) - pad, 0)
        y1 = min(int(c.row_c + c.radius_px) + pad + 1, self.height)
        if x0 >= x1 or y0 >= y1:
            return False
        m = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.circle(m, (round((c.col_c - x0) * 16), round((c.row_c - y0) * 16)),
                   round(c.radius_px * 16), 1, -1, cv2.LINE_8, 4)
        inside = float(m.sum())
        # seed: m00 > (0.75 w)^2 for a full disc is m00 > 0.716 pi R^2; same share here
        return inside > 0 and blob.m00 > (min_fill**2 * 4 / math.pi) * inside \
            and blob.m00 < 1.3 * inside

    def _full_candidates(self, img: np.ndarray,
                         box: tuple[int, int, int, int] | None = None) -> list[Candidate]:
        """Coarse-to-fine search of the whole image (or of ``box``): every d-th pixel is
        classified with the coarse table, each coarse blob refined at full resolution."""
        d = self.vcfg.search_decimation
        c0, c1, r0, r1 = box if box is not None else (0, self.width, 0, self.height)
        if d == 1 or (c1 - c0) < 8 * d or (r1 - r0) < 8 * d:
            return self._window_candidates(img, (c0, c1, r0, r1))
        sub = img[r0:r1, c0:c1]
        # every d-th pixel (nearest-neighbour resize = sub[::d, ::d], faster than a copy)
        small = cv2.resize(sub, ((c1 - c0) // d, (r1 - r0) // d),
                           interpolation=cv2.INTER_NEAREST)
        mask = self._coarse.classify(small)
        min_m00, _fill, max_m00 = self._thresholds()
        min_m00 *= self.tracer.tcfg.track_m00_factor
        coarse = coarse_boxes(mask, offset=(c0, r0), step=d,
                              min_pixels=max(1.0, 0.4 * min_m00 / d / d),
                              max_pixels=max_m00 / d / d)[: self.vcfg.max_candidates]
        out: list[Candidate] = []
        seen: set[tuple[int, int]] = set()
        for b in coarse:
            pad = 2 * d + 1
            wbox = (max(b.col_min - pad, 0), min(b.col_max + pad + 1, self.width),
                    max(b.row_min - pad, 0), min(b.row_max + pad + 1, self.height))
            for c in self._window_candidates(img, wbox):
                key = (round(c.col), round(c.row))
                if key not in seen:
                    seen.add(key)
                    out.append(c)
        self._last_mask = (mask, (c0, r0), d)
        return out

    def _roi_box(self, t_s: float) -> tuple[int, int, int, int] | None:
        f = self.tracer.focus_trace()
        if f is None or not self.vcfg.roi or not f.confirmed or f.missed > 0:
            return None  # not (or no longer) seen: the whole frame is searched
        pc, pr = self._to_image(*self.tracer.predict(f, t_s), f.last.m00)
        rad = math.sqrt(max(f.last.m00, 1.0) / math.pi)
        half = self.tracer.tcfg.roi_half_size_seed_px * self.scale + 1.5 * rad
        box = (max(int(pc - half), 0), min(int(pc + half) + 1, self.width),
               max(int(pr - half), 0), min(int(pr + half) + 1, self.height))
        if box[0] >= box[1] or box[2] >= box[3]:
            return None
        return box

    # ------------------------------------------------------------------ per image
    def _px_per_m(self, m00: float) -> float:
        """Image pixels per metre at the distance of a ball of area m00: lambda_p / Y =
        sqrt(m00) / (sqrt(pi) r) (the monocular pose, SPEC section 3 step 6)."""
        return math.sqrt(max(m00, 1.0)) / (math.sqrt(math.pi) * self.radius_m)

    def _to_image(self, col: float, row: float, m00: float) -> tuple[float, float]:
        """A tracer position (seen from the reference lens) in this image, for a ball of
        area m00: col - dX lambda_p / Y, row + dZ lambda_p / Y."""
        k = self._px_per_m(m00)
        return col - self._shift[0] * k, row + self._shift[1] * k

    def _to_reference(self, c: Candidate) -> Candidate:
        """A candidate as seen from the reference lens (the inverse of ``_to_image``)."""
        k = self._px_per_m(c.m00)
        return replace(c, col=c.col + self._shift[0] * k, row=c.row - self._shift[1] * k)

    def _lens_shift(self, lens_xyz_robot) -> tuple[float, float]:
        """(dX, dZ) of the lens at this capture from the reference lens position (taken when
        no trace is alive), robot frame; (0, 0) without a lens position."""
        if lens_xyz_robot is None:
            self._lens_ref = None
            return 0.0, 0.0
        lens = (float(lens_xyz_robot[0]), float(lens_xyz_robot[2]))
        if not all(math.isfinite(v) for v in lens):
            raise ValueError(f"lens position must be finite, got {lens_xyz_robot}")
        if self._lens_ref is None or not self.tracer.traces:
            self._lens_ref = lens
        return lens[0] - self._lens_ref[0], lens[1] - self._lens_ref[1]

    def _crop(self, img: np.ndarray, labels: np.ndarray, mask: np.ndarray, lab: int,
              origin: tuple[int, int], bbox: tuple[int, int, int, int]
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The image around set ``lab`` (its box + coverage.MARGIN_PX, inside the image),
        with the set's mask and the mask of every ball pixel there (``labels`` and ``mask``
        cover the classified window at ``origin``; beyond it nothing is ball)."""
        c0, r0 = origin
        x, y, w, h = bbox
        m = MARGIN_PX
        xa, xb = max(c0 + x - m, 0), min(c0 + x + w + m, self.width)
        ya, yb = max(r0 + y - m, 0), min(r0 + y + h + m, self.height)
        wh, ww = labels.shape
        ia, ib = max(xa, c0), min(xb, c0 + ww)
        ja, jb = max(ya, r0), min(yb, r0 + wh)
        blob = np.zeros((yb - ya, xb - xa), dtype=bool)
        ball = np.zeros_like(blob)
        blob[ja - ya:jb - ya, ia - xa:ib - xa] = labels[ja - r0:jb - r0, ia - c0:ib - c0] == lab
        ball[ja - ya:jb - ya, ia - xa:ib - xa] = mask[ja - r0:jb - r0, ia - c0:ib - c0] > 0
        return img[ya:yb, xa:xb].copy(), blob, ball

    def _focus_result(self, tr: Trace, point, roi_used: bool, seq: int) -> FocusResult:
        """The measurement of one trace point: its blob's features, replaced by the circle
        through its outline when cut by the border or occluded (``pose_correct_border``),
        else by its coverage area (``pose_correct_coverage``), else by the deblurred disc
        area (``pose_correct_blur``)."""
        ref: _Ref = point.ref
        raw = blob_features(ref.blob)
        feats, truncated, cov = raw, False, False
        c = None
        if self.vcfg.pose_correct_border:
            c = ref.circle if ref.circle is not None else ref.occluded_circle()
        if c is not None:
            feats = BallFeatures(m00=math.pi * c.radius_px**2, col_c=c.col_c,
                                 row_c=c.row_c, w_bb_px=2 * c.radius_px,
                                 h_bb_px=2 * c.radius_px)
            truncated = True
        elif (ref.crop is not None and self._ball_dir is not None
              and (a := coverage_area(*ref.crop, self._ball_dir)) is not None):
            feats = BallFeatures(m00=a, col_c=raw.col_c, row_c=raw.row_c,
                                 w_bb_px=raw.w_bb_px, h_bb_px=raw.h_bb_px)
            cov = True
        elif self.vcfg.pose_correct_blur and ref.labels is not None:
            a = deblurred_area((ref.labels == ref.label).astype(np.uint8))
            if a is not None and a < raw.m00:
                feats = BallFeatures(m00=a, col_c=raw.col_c, row_c=raw.row_c,
                                     w_bb_px=raw.w_bb_px, h_bb_px=raw.h_bb_px)
        return FocusResult(features=feats, trace_id=tr.id, chi2=tr.chi2,
                           n_images=len(tr.points), roi_used=roi_used,
                           t_capture_s=float(point.t_s), raw_features=raw,
                           truncated=truncated, seq=seq, coverage=cov)

    def process(self, frame: Frame, debug: bool = False,
                lens_xyz_robot=None) -> FocusResult | None:
        """Find the focused ball in ``frame``; None = no focus in this image.

        ``lens_xyz_robot``: where the lens was at the capture (the robot's reports), if
        known. The eye-in-hand camera moves with the robot, and an accelerating robot adds
        its own acceleration to the ball's image motion (at ~3 g it turns a falling ball's
        image fall upward: the tracer's sign test fails and false bounces appear). With it,
        the tracer sees every set as from the reference lens position:
        u_ref = u + dX lambda_p / Y, v_ref = v - dZ lambda_p / Y, lambda_p / Y = sqrt(m00) /
        (sqrt(pi) r); the search window is mapped back to the image, and the focus's
        features stay the image's own."""
        t_start = time.perf_counter()
        img = frame.image
        check_image(img)
        if img.shape[:2] != (self.height, self.width):
            raise ValueError(f"image is {img.shape[1]}x{img.shape[0]}, the camera is "
                             f"{self.width}x{self.height}")
        t_s = float(frame.t_capture_s)
        if not math.isfinite(t_s):
            raise ValueError(f"t_capture_s must be finite, got {frame.t_capture_s}")
        self._shift = self._lens_shift(lens_xyz_robot)
        box = self._roi_box(t_s)
        roi_used = box is not None
        cands = self._full_candidates(img, box)
        if self._shift != (0.0, 0.0):
            cands = [self._to_reference(c) for c in cands]
        t_search = time.perf_counter()
        res = self.tracer.update(t_s, cands)
        self._last = res
        t_trace = time.perf_counter()
        out = None
        if res.focus is not None and res.point is not None:
            tr = res.focus
            backlog = ()
            if self.vcfg.focus_backlog:
                backlog = tuple(self._focus_result(tr, p, roi_used, -1)  # (seq unknown)
                                for p in tr.points[:-1]
                                if p.full and p.t_s > tr.reported_until_s)
            out = self._focus_result(tr, res.point, roi_used, frame.seq)
            out.backlog = backlog
            tr.reported_until_s = t_s
        t_end = time.perf_counter()
        if out is not None:
            out.timings_ms = {"search": 1e3 * (t_search - t_start),
                              "tracer": 1e3 * (t_trace - t_search),
                              "total": 1e3 * (t_end - t_start)}
        if debug:
            from core.pose.monocular import PoseEstimator
            from core.vision.overlay import draw_overlay

            xyz = None
            if out is not None:
                if self._pose is None:
                    self._pose = PoseEstimator(self._cfg)
                self._pose.set_calibration(self.cal)
                xyz = self._pose.estimate(out.features, t_s).xyz_camera
            self._overlay = draw_overlay(img, self._last_mask, cands, res, out, box, xyz,
                                         to_image=self._to_image)
        return out
