"""Measure a ball that hangs still in front of the camera (the identification's target).

Per image: colour classification -> 8-connected blobs -> the single-set criteria (area
m00 >= tracer.min_m00, fill >= tracer.min_fill, not cut by the image border) -> the same
ball at about the same size as last time (|m00 / m00_prev - 1| < 0.5: a distractor or a
partly hidden ball is not the ball held still) -> the nearest to the previous position ->
``core.pose.monocular.PoseEstimator``: its position relative to the lens (camera frame, m).
The search runs in a 160 px window around the previous position, the whole image once the
ball has been lost for half a second; a set of the ball's size cut by the window's edge (not
the image's) sends it to the whole image: a ball half inside the window reads small, so
deep, by as much as the cut.

Where the caller knows where the ball must be (``expect_xyz_camera``: the pose survey, from
the robot's move since it last saw it, the ball being still in the world) the window is
centred on that point's pixel, wide enough for every ball the gate lets in
(``_gate_half_px``; the fixed 160 px did not hold the ball the gate allowed: an operator's
ball position 10 cm off failed the pose survey's first pose), and the ball is the set whose
position is nearest to it, and none farther than ``expect_gate_m(expect)``: an orange
object elsewhere in the hall (seen when the window is searched afresh after a long move) is
not taken for the ball.

The tracer is not used: it looks for ballistic traces, and this ball hangs still. Used by
the simulated and the live identification rig alike (``core.ident.experiment.SimIdentRig``,
``core.ident.live.LiveIdentRig``) and the pose survey (``core.calib.pose_survey``).
"""

from __future__ import annotations

import math

import numpy as np

from core.config import RigConfig

ROI_HALF_PX = 80
LOST_FRAMES = 25  # half a second at 50 Hz: search the whole image again
#: the gate about an expected position: EXPECT_GATE_M + EXPECT_GATE_REL |expect| (m); the
#: relative part covers a calibration's scale error (depth is proportional to lambda_p)
EXPECT_GATE_M = 0.06
EXPECT_GATE_REL = 0.05


def expect_gate_m(expect_xyz_camera: np.ndarray, base_m: float = EXPECT_GATE_M,
                  rel: float = EXPECT_GATE_REL) -> float:
    """How far (m) a measurement may lie from an expected lens-relative position:
    base_m + rel |expect| (the pose survey's first pose passes its wider pair)."""
    return base_m + rel * float(np.linalg.norm(expect_xyz_camera))


class StillBallMeter:
    """Lens-relative position of the still ball in each image, or None."""

    def __init__(self, cfg: RigConfig, classifier) -> None:
        from core.pose.monocular import PoseEstimator

        self.classifier = classifier
        self.pose = PoseEstimator(cfg)
        self._roi_centre: tuple[float, float] | None = None
        self._last_m00: float | None = None
        self._lost = 0
        #: (col, row) px of the ball's centroid in the last image it was measured in (the
        #: distorted image, as the camera gives it); None after an image without it
        self.last_px: tuple[float, float] | None = None
        #: the ball's image area (m00, px^2) there; None likewise
        self.last_m00: float | None = None
        s = cfg.calibration.seed_scale  # what the product knows, not the physical camera
        self._min_m00 = cfg.tracer.min_m00_seed_px2 * s * s
        self._min_fill = cfg.tracer.min_fill

    def measure(self, image: np.ndarray, t_capture_s: float,
                expect_xyz_camera: np.ndarray | None = None,
                gate_m: float | None = None) -> np.ndarray | None:
        """The ball's lens-relative position (camera frame, m) in this image, or None; with
        ``expect_xyz_camera``, only a ball within ``gate_m`` of it (default
        ``expect_gate_m``; module docstring)."""
        from core.vision.features import blob_features

        h, w = image.shape[:2]
        centre, half = self._roi_centre, ROI_HALF_PX
        gate = None
        if expect_xyz_camera is not None:
            expect_xyz_camera = np.asarray(expect_xyz_camera, dtype=np.float64)
            gate = expect_gate_m(expect_xyz_camera) if gate_m is None else float(gate_m)
            px = self.pose.pixel_of(expect_xyz_camera)
            centre = px if px is not None and 0 <= px[0] < w and 0 <= px[1] < h else None
            half = max(half, self._gate_half_px(expect_xyz_camera, gate))
        good = self._whole_sets(image, centre, half)
        if good is None:  # a set cut by the window's edge: the whole image instead
            good = self._whole_sets(image, None, half)
        found = None
        if expect_xyz_camera is not None:
            # the size may change with the move; the position decides
            for b in good:
                xyz = self.pose.estimate(blob_features(b), t_capture_s).xyz_camera
                d = float(np.linalg.norm(xyz - expect_xyz_camera))
                if d <= gate and (found is None or d < found[0]):
                    found = (d, b, xyz)
        else:
            if self._last_m00 is not None:
                good = [b for b in good if abs(b.m00 / self._last_m00 - 1.0) < 0.5]
            if good:
                if self._roi_centre is not None:
                    rc = self._roi_centre
                    good.sort(key=lambda b: (b.col_c - rc[0]) ** 2 + (b.row_c - rc[1]) ** 2)
                b = good[0]
                found = (0.0, b, self.pose.estimate(blob_features(b), t_capture_s).xyz_camera)
        if found is not None:
            _, b, xyz = found
            self._roi_centre = (b.col_c, b.row_c)
            self._last_m00 = b.m00
            self._lost = 0
            self.last_px = (float(b.col_c), float(b.row_c))
            self.last_m00 = float(b.m00)
            return xyz
        self.last_px = None
        self.last_m00 = None
        self._lost += 1
        if self._lost > LOST_FRAMES:
            self._roi_centre = None
            self._last_m00 = None
        return None

    def _gate_half_px(self, expect_xyz_camera: np.ndarray, gate_m: float) -> int:
        """The window's half size that holds every ball within ``gate_m`` of the expected
        place: the gate and two ball radii at the nearest depth it allows, in pixels
        (lambda (gate + 2 R) / (depth - gate), the calibration's lambda)."""
        depth = float(expect_xyz_camera[1]) - gate_m
        if depth <= 0.05:
            return 10**6  # the gate reaches the lens: the whole image
        return math.ceil(self.pose.image_distance_px * (gate_m + 2 * self.pose.radius_m)
                         / depth)

    def _whole_sets(self, image: np.ndarray, centre, half: int) -> list | None:
        """The single-set blobs in the window of ``half`` px about ``centre`` (the whole
        image for None) not cut by the image border; None when one touches a window edge
        that is not the image border (the ball half inside: its area, and so its depth,
        would be wrong)."""
        from core.vision.blobs import find_blobs
        from core.vision.features import single_set_ok

        h, w = image.shape[:2]
        c0, r0, c1, r1 = 0, 0, w, h
        if centre is not None:
            c0, r0 = max(0, int(centre[0]) - half), max(0, int(centre[1]) - half)
            c1, r1 = min(w, c0 + 2 * half), min(h, r0 + 2 * half)
        sub = np.ascontiguousarray(image[r0:r1, c0:c1])
        blobs = find_blobs(self.classifier.classify(sub), offset=(c0, r0))
        if centre is not None and any(
                b.m00 >= self._min_m00
                and ((c0 > 0 and b.col_min <= c0) or (r0 > 0 and b.row_min <= r0)
                     or (c1 < w and b.col_max >= c1 - 1) or (r1 < h and b.row_max >= r1 - 1))
                for b in blobs):
            return None
        return [b for b in blobs if single_set_ok(b, self._min_m00, self._min_fill)
                and not b.touches_border(w, h)]
