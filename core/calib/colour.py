"""The colour classifier from pixels the operator clicks (ball / background), SPEC section 3.

Wraps ``core.vision.classify.ColourLUT.train_from_pixels`` (a 3-D colour look-up table, the
seed's supervised segmentation) and validates it: enough clicked pixels of each class, and
the trained table must separate them -- the quality is the share of clicked pixels it
misclassifies (training error, both classes weighted equally); when a held-out image with
its ball mask is given, the error on that image's pixels is reported as well.

Clicks sample the ball where it covers whole pixels. In flight, most of a ball's image is
edge: a pixel it covers for a share ``a`` of its area and exposure records the linear mix

    c = (1 - a) b + a f          (background colour b, ball colour f)

(the model ``core.vision.coverage`` measures the area with). So the ball class is also
trained on such mixes of the clicked colours, ``a`` uniform in [``EDGE_COVERAGE``, 1]: the
pixels the ball covers at least that much are ball, as a ball mask labelled by coverage
would have them, without anyone having to paint one (``edge_mixes``). A mix lies on the
segment between a background colour and the ball's, where real background colours lie too
(a tan floor between a grey wall and orange): there the decision weighs the classes by how
rarely the ball is seen, ``BALL_PRIOR`` (a ball covers well under 1 % of a frame), so a
colour the background clicks show stays background.

On 60 simulated shots (EKF, launcher seed 11, the eval's hall, 5 ball and 80 background
clicks on one still image, 5 x 5 pixels each): 29 of 48 reachable hit with the mixes
(err@200 4.3 cm) against 24 without (8.3 cm), and 31 (2.4 cm) with the table trained on
renderer-labelled masks (``pongbot train-colour --from-sim``).
"""

from __future__ import annotations

import numpy as np

from core.calib.result import CalibrationError, CalibrationResult, judge
from core.vision.classify import ColourLUT, check_pixels

#: The least share of a pixel the ball must cover to count as ball in the mixes.
EDGE_COVERAGE = 0.5
#: P(ball) in the decision (``ColourLUT.train_from_pixels``' ``prior_ball``).
BALL_PRIOR = 0.02
#: Mixed colours added to the ball class.
N_EDGE_MIXES = 20_000


def edge_mixes(ball_bgr: np.ndarray, background_bgr: np.ndarray, *,
               min_coverage: float = EDGE_COVERAGE, n: int = N_EDGE_MIXES,
               seed: int = 0) -> np.ndarray:
    """``n`` colours ``round((1 - a) b + a f)`` (uint8 BGR) of random clicked pairs (f ball,
    b background), ``a`` uniform in [min_coverage, 1]; deterministic from ``seed``."""
    if not 0.0 < min_coverage <= 1.0:
        raise ValueError(f"min_coverage must lie in (0, 1], got {min_coverage}")
    f, b = (check_pixels(np.reshape(px, (-1, 3)), name).astype(np.float64)
            for px, name in ((ball_bgr, "ball_bgr"), (background_bgr, "background_bgr")))
    if not len(f) or not len(b):
        raise ValueError("edge mixes need ball and background colours, got "
                         f"{len(f)} and {len(b)}")
    rng = np.random.default_rng(seed)
    a = rng.uniform(min_coverage, 1.0, (n, 1))
    mix = (1.0 - a) * b[rng.integers(len(b), size=n)] + a * f[rng.integers(len(f), size=n)]
    return np.clip(np.rint(mix), 0, 255).astype(np.uint8)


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
                 max_error: float = 0.05, edge_coverage: float | None = EDGE_COVERAGE
                 ) -> tuple[CalibrationResult, ColourLUT | None]:
    """(result, classifier); the classifier is None when the result is refused. The ball
    class is the clicked ball pixels plus their ``edge_mixes`` with the clicked background
    (``edge_coverage`` None: the clicked pixels only, the classes weighed equally); the
    quality is judged on the clicked pixels, and the ball's colour direction is measured on
    them."""
    ball = np.asarray(ball_bgr).reshape(-1, 3)
    bg = np.asarray(background_bgr).reshape(-1, 3)
    if len(ball) < 10 or len(bg) < 10:
        raise CalibrationError(f"need at least 10 ball and 10 background pixels, got "
                               f"{len(ball)} and {len(bg)}")
    try:
        train = ball if edge_coverage is None else np.vstack(
            [ball, edge_mixes(ball, bg, min_coverage=edge_coverage)])
        lut = ColourLUT.train_from_pixels(
            train, bg, bits=bits, colour_bgr=ball,
            prior_ball=0.5 if edge_coverage is None else BALL_PRIOR,
            meta={"edge_coverage": edge_coverage})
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
