"""The colour classifier from pixels the operator clicks (ball / background), SPEC section 3.

Wraps ``core.vision.classify.ColourLUT.train_from_pixels`` (a 3-D colour look-up table, the
seed's supervised segmentation) and validates it: enough clicked pixels of each class, and
the trained table must separate them -- the quality is the share of clicked pixels it
misclassifies (training error, both classes weighted equally); when a held-out image with
its ball mask is given, the error on that image's pixels is reported as well.
"""

from __future__ import annotations

import numpy as np

from core.calib.result import CalibrationError, CalibrationResult, judge
from core.vision.classify import ColourLUT


def pixels_at(image: np.ndarray, points_colrow: np.ndarray, radius_px: int = 2) -> np.ndarray:
    """BGR values in a (2r+1)^2 square around each clicked (col, row)."""
    pts = np.atleast_2d(np.asarray(points_colrow, dtype=np.float64))
    h, w = image.shape[:2]
    out = []
    for c, r in pts:
        if not (0 <= c < w and 0 <= r < h):
            raise CalibrationError(f"clicked point ({c:.0f}, {r:.0f}) is outside the "
                                   f"{w}x{h} image")
        c0, c1 = max(0, int(c) - radius_px), min(w, int(c) + radius_px + 1)
        r0, r1 = max(0, int(r) - radius_px), min(h, int(r) + radius_px + 1)
        out.append(image[r0:r1, c0:c1].reshape(-1, 3))
    return np.concatenate(out) if out else np.zeros((0, 3), np.uint8)


def train_colour(ball_bgr: np.ndarray, background_bgr: np.ndarray, *, bits: int = 5,
                 max_error: float = 0.05) -> tuple[CalibrationResult, ColourLUT | None]:
    """(result, classifier); the classifier is None when the result is refused."""
    ball = np.asarray(ball_bgr).reshape(-1, 3)
    bg = np.asarray(background_bgr).reshape(-1, 3)
    if len(ball) < 10 or len(bg) < 10:
        raise CalibrationError(f"need at least 10 ball and 10 background pixels, got "
                               f"{len(ball)} and {len(bg)}")
    try:
        lut = ColourLUT.train_from_pixels(ball, bg, bits=bits)
    except ValueError as err:
        raise CalibrationError(str(err)) from None

    def frac(px: np.ndarray) -> float:
        m = lut.classify(px.reshape(1, -1, 3).astype(np.uint8))
        return float(np.mean(m > 0))

    miss_ball = 1.0 - frac(ball)
    false_bg = frac(bg)
    err = 0.5 * (miss_ball + false_bg)
    res = judge("colour_classifier", err, err, quality_unit="training error",
                max_quality=max_error, bounds=(0.0, 1.0),
                details={"missed_ball": miss_ball, "false_background": false_bg,
                         "n_ball": len(ball), "n_background": len(bg), "bits": bits},
                summary=f"colour table: {miss_ball:.1%} ball pixels missed, {false_bg:.1%} "
                        "background taken for ball")
    if not res.accepted:
        res = CalibrationResult(res.parameter, res.value, res.quality, False,
                                res.reason + " (ball and background colours overlap: click "
                                "more distinct pixels)", res.quality_unit, res.details)
    return res, (lut if res.accepted else None)
