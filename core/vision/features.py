"""Feature extraction and single-set elimination (SPEC section 3 steps 4-5).

Seed eqs. 1-4 per pixel set: m00, centroid (uc, vc) = (m10/m00, m01/m00), bounding box
w_bb = |Umax - Umin|, h_bb = |Vmax - Vmin|. Single-set criteria (seed section 3, in seed
pixels, scaled here by s = lambda_p / 366):

    m00 > min_m00_seed_px2 * s^2                 (smaller sets are inaccurate in shape)
    m00 > (min_fill * max(w_bb, h_bb))^2         (the bounding box is filled enough)

Also the optional second-moment ellipse (seed eqs. 3.9-3.12: a = 2 sqrt(l1/m00),
b = 2 sqrt(l2/m00)) and, for a ball cut by the image border, a least-squares circle
through the *visible* part of its outline (the border pixels excluded), which gives the
centre and radius the truncated m00/centroid cannot (appendix A, partial visibility).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from core.frames import BallFeatures
from core.vision.blobs import Blob


def single_set_ok(blob: Blob, min_m00_px2: float, min_fill: float) -> bool:
    """The seed's two single-set criteria (thresholds already in this camera's pixels)."""
    side = max(blob.w_bb_px, blob.h_bb_px)
    return blob.m00 > min_m00_px2 and blob.m00 > (min_fill * side) ** 2


def blob_features(blob: Blob) -> BallFeatures:
    """The BallFeatures of a blob (raises ValueError on non-finite values)."""
    f = BallFeatures(m00=blob.m00, col_c=blob.col_c, row_c=blob.row_c,
                     w_bb_px=blob.w_bb_px, h_bb_px=blob.h_bb_px)
    check_features(f)
    return f


def check_features(f: BallFeatures) -> None:
    vals = (f.m00, f.col_c, f.row_c, f.w_bb_px, f.h_bb_px)
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"non-finite ball features: {f}")
    if f.m00 <= 0:
        raise ValueError(f"ball features need m00 > 0, got {f.m00}")


@dataclass(frozen=True, slots=True)
class Ellipse:
    """Second-moment ellipse: semi-axes a >= b (px), orientation of a (rad, from +col)."""

    col_c: float
    row_c: float
    a_px: float
    b_px: float
    angle_rad: float


def moment_ellipse(mask: np.ndarray, offset: tuple[int, int] = (0, 0)) -> Ellipse | None:
    """Ellipse with the mask's second moments, or None for an empty/degenerate set."""
    m = cv2.moments(mask, binaryImage=True)
    if m["m00"] <= 0:
        return None
    mu20, mu02, mu11 = m["mu20"] / m["m00"], m["mu02"] / m["m00"], m["mu11"] / m["m00"]
    # eigenvalues of the (normalised) inertia matrix [[mu20, mu11], [mu11, mu02]]
    tr, det = mu20 + mu02, mu20 * mu02 - mu11 * mu11
    disc = math.sqrt(max(tr * tr / 4 - det, 0.0))
    l1, l2 = tr / 2 + disc, max(tr / 2 - disc, 0.0)
    # a = 2 sqrt(lambda1 / m00) with lambda from the un-normalised moments
    return Ellipse(
        col_c=offset[0] + m["m10"] / m["m00"],
        row_c=offset[1] + m["m01"] / m["m00"],
        a_px=2 * math.sqrt(l1),
        b_px=2 * math.sqrt(l2),
        angle_rad=0.5 * math.atan2(2 * mu11, mu20 - mu02),
    )


#: fit the border-cut outline through its convex-hull vertices (see visible_outline_circle)
HULL_POINTS = True
#: outline pixel centres lie ~0.5 px inside the edge on average; hull vertices less so
HULL_RADIUS_OFFSET = 0.25


@dataclass(frozen=True, slots=True)
class Circle:
    col_c: float
    row_c: float
    radius_px: float
    n_points: int


def fit_circle(points: np.ndarray) -> Circle | None:
    """Algebraic (Kasa) least-squares circle through (N, 2) points (col, row).

    x^2 + y^2 + D x + E y + F = 0 solved linearly; centre (-D/2, -E/2),
    radius sqrt(D^2/4 + E^2/4 - F).
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 5:
        return None
    x, y = pts[:, 0], pts[:, 1]
    mx, my = x.mean(), y.mean()
    x, y = x - mx, y - my
    a = np.column_stack([x, y, np.ones_like(x)])
    b = -(x * x + y * y)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    d, e, f = sol
    r2 = d * d / 4 + e * e / 4 - f
    if not np.isfinite(r2) or r2 <= 0:
        return None
    return Circle(col_c=float(mx - d / 2), row_c=float(my - e / 2),
                  radius_px=float(math.sqrt(r2)), n_points=len(pts))


def visible_outline_circle(
    blob_mask: np.ndarray, offset: tuple[int, int], width: int, height: int,
    hull_points: bool = HULL_POINTS,
) -> Circle | None:
    """Circle through the outline of a blob cut by the image border.

    ``blob_mask``: uint8 mask of this blob only (a window of the image at ``offset``).
    Outline points on the image border are dropped (they are the cut, not the ball's
    edge); the rest (pixel centres of the boundary, moved out by half a pixel on average,
    hence the + 0.5 on the radius) are fitted with ``fit_circle``. None when fewer than
    a quarter of the outline is visible.
    """
    contours, _ = cv2.findContours(blob_mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    pts = max(contours, key=len).reshape(-1, 2).astype(np.float64)
    pts[:, 0] += offset[0]
    pts[:, 1] += offset[1]
    inner = ((pts[:, 0] > 0) & (pts[:, 0] < width - 1)
             & (pts[:, 1] > 0) & (pts[:, 1] < height - 1))
    vis = pts[inner]
    if len(vis) < max(8, len(pts) // 4):
        return None
    if hull_points:
        # motion blur flattens the ball's sides (coverage >= 1/2 is the disc minus two
        # slivers along the motion), occlusion dents it; the hull keeps only the arcs'
        # vertices there. Border points are dropped after the hull.
        hull = cv2.convexHull(vis.astype(np.float32)).reshape(-1, 2).astype(np.float64)
        if len(hull) >= 6:
            vis = hull
    c = fit_circle(vis)
    if c is None:
        return None
    return Circle(c.col_c, c.row_c, c.radius_px + (HULL_RADIUS_OFFSET if hull_points and
                                                    len(vis) < len(pts) else 0.5), c.n_points)


#: hull vertices farther from their circle than this share of its radius (rms) are not a
#: ball's outline cut by a chord (``hull_circle``)
HULL_MAX_RMS = 0.05


def hull_circle(blob_mask: np.ndarray, offset: tuple[int, int]) -> Circle | None:
    """Circle through the convex hull of a blob's outline.

    A ball partly hidden behind a foreground object keeps its own outline where it is
    visible; the hull bridges the hidden part with a straight chord whose two end points
    are the only hull vertices there, so a circle through the hull vertices recovers the
    ball (appendix A partial visibility, the occlusion case)."""
    contours, _ = cv2.findContours(blob_mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    hull = cv2.convexHull(max(contours, key=len)).reshape(-1, 2).astype(np.float64)
    if len(hull) < 6:
        return None
    hull[:, 0] += offset[0]
    hull[:, 1] += offset[1]
    c = fit_circle(hull)
    if c is None:
        return None
    # a blur streak's hull is a stadium, not a circle's arc: its vertices miss the circle
    # (rms 0.075 R against 0.026 R for a ball cut by a chord, on rendered frames)
    res = np.hypot(hull[:, 0] - c.col_c, hull[:, 1] - c.row_c) - c.radius_px
    if float(np.sqrt(np.mean(res * res))) > HULL_MAX_RMS * c.radius_px:
        return None
    return Circle(c.col_c, c.row_c, c.radius_px + 0.5, c.n_points)


#: a focus set whose major/minor variance ratio exceeds this is treated as a blur streak
#: (a round set's ratio scatters near 1 with pixel noise; chosen on rendered rallies:
#: 1.15 cut the pose error's p95 from 5.5 % to 5.0 % on a held-out seed)
BLUR_MIN_ELONGATION = 1.15


def swept_disc(mask: np.ndarray) -> tuple[float, float, float, float] | None:
    """(m00, major variance, minor variance, r^2) of a pixel set taken as a disc of radius r
    swept over a length L along its major axis (motion blur); None for an empty set.

    The classified set of such a disc is close to a stadium: m00 = pi r^2 + 2 r L, and its
    variance across the path (the smaller principal second moment) is
    sigma^2 = (pi r^2 r^2/4 + 2 r L r^2/3) / m00. Eliminating L,
        pi r^4 / 12 - (m00 / 3) r^2 + sigma^2 m00 = 0,
    whose smaller root is the disc's r^2 (for a disc, sigma^2 = r^2 / 4 and r^2 = m00 / pi;
    a pixel, a unit square, adds 1/12 px^2 to the continuous sigma^2; a negative
    discriminant is taken as 0). The variances returned are the set's own."""
    m = cv2.moments(mask.astype(np.uint8), binaryImage=True)
    m00 = m["m00"]
    if m00 <= 0:
        return None
    mu20, mu02, mu11 = m["mu20"] / m00, m["mu02"] / m00, m["mu11"] / m00
    tr, det = mu20 + mu02, mu20 * mu02 - mu11 * mu11
    s2 = tr / 2 - math.sqrt(max(tr * tr / 4 - det, 0.0))  # the minor variance
    a, b, c = math.pi / 12, -m00 / 3, (s2 + 1.0 / 12.0) * m00
    r2 = (-b - math.sqrt(max(b * b - 4 * a * c, 0.0))) / (2 * a)
    return m00, tr - s2, s2, r2


def deblurred_area(mask: np.ndarray, min_elongation: float = BLUR_MIN_ELONGATION
                   ) -> float | None:
    """Disc area pi r^2 (<= m00) of a ball smeared along a straight path (motion blur), from
    its set (``swept_disc``); None for an empty or degenerate set, or one whose major to
    minor variance ratio is not above ``min_elongation``."""
    sd = swept_disc(mask)
    if sd is None:
        return None
    m00, l1, s2, r2 = sd
    if not l1 > min_elongation * s2:
        return None  # round enough: no streak worth correcting
    return min(math.pi * r2, m00) if r2 > 0 else None
