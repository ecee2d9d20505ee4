"""Measure a ball that hangs still in front of the camera (the identification's target).

Per image: colour classification -> 8-connected blobs -> the single-set criteria (area
m00 >= tracer.min_m00, fill >= tracer.min_fill, not cut by the image border) -> the same
ball at about the same size as last time (|m00 / m00_prev - 1| < 0.5: a distractor or a
partly hidden ball is not the ball held still) -> the nearest to the previous position ->
``core.pose.monocular.PoseEstimator``: its position relative to the lens (camera frame, m).
The search runs in a 160 px window around the previous position, the whole image once the
ball has been lost for half a second. The tracer is not used: it looks for ballistic
traces, and this ball hangs still. Used by the simulated and the live identification rig
alike (``core.ident.experiment.SimIdentRig``, ``core.ident.live.LiveIdentRig``).
"""

from __future__ import annotations

import numpy as np

from core.config import RigConfig

ROI_HALF_PX = 80
LOST_FRAMES = 25  # half a second at 50 Hz: search the whole image again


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
        s = cfg.camera.seed_scale
        self._min_m00 = cfg.tracer.min_m00_seed_px2 * s * s
        self._min_fill = cfg.tracer.min_fill

    def measure(self, image: np.ndarray, t_capture_s: float) -> np.ndarray | None:
        from core.vision.blobs import find_blobs
        from core.vision.features import blob_features, single_set_ok

        h, w = image.shape[:2]
        off = (0, 0)
        sub = image
        if self._roi_centre is not None:
            c0 = max(0, int(self._roi_centre[0]) - ROI_HALF_PX)
            r0 = max(0, int(self._roi_centre[1]) - ROI_HALF_PX)
            sub = image[r0:min(h, r0 + 2 * ROI_HALF_PX), c0:min(w, c0 + 2 * ROI_HALF_PX)]
            off = (c0, r0)
        blobs = find_blobs(self.classifier.classify(np.ascontiguousarray(sub)), offset=off)
        good = [b for b in blobs
                if single_set_ok(b, self._min_m00, self._min_fill) and not b.touches_border(w, h)]
        if self._last_m00 is not None:
            good = [b for b in good if abs(b.m00 / self._last_m00 - 1.0) < 0.5]
        if good:
            if self._roi_centre is not None:
                rc = self._roi_centre
                good.sort(key=lambda b: (b.col_c - rc[0]) ** 2 + (b.row_c - rc[1]) ** 2)
            b = good[0]
            self._roi_centre = (b.col_c, b.row_c)
            self._last_m00 = b.m00
            self._lost = 0
            self.last_px = (float(b.col_c), float(b.row_c))
            return self.pose.estimate(blob_features(b), t_capture_s).xyz_camera
        self.last_px = None
        self._lost += 1
        if self._lost > LOST_FRAMES:
            self._roi_centre = None
            self._last_m00 = None
        return None
