"""Sub-pixel ball area from colour mixing: the coverage integral of the ball's image.

A pixel the ball covers for a fraction alpha of its area and of the exposure (anti-aliased
edge, motion blur) records the mixture

    c = g ((1 - alpha) b + alpha s f) + noise

with b the background there, f the ball's colour, s its shading (Lambert under white light:
an intensity) and g the frame's illumination gain. The integral of alpha over the image is
the ball's disc area -- motion blur spreads the disc along its path without changing the
integral -- so

    A = sum over pixels of alpha

measures the size without the classification threshold: the set's m00 counts the pixels
whose alpha lies above a colour-dependent level, which a blur streak's ends and sides fall
below (the blur correction from second moments, ``deblurred_area``, models that cut only
roughly). Shading drops out in the plane orthogonal to the ball's colour direction f_hat
(``core.vision.classify.colour_direction``, trained with the colour table): there
c_perp = (1 - alpha) b_perp whatever s is, hence

    alpha = 1 - (c_perp . b_perp) / |b_perp|^2

* b_perp: the median over a ring of pixels just outside the band the ball can reach, not
  classified as ball;
* the band: the set dilated by BAND_PX + BAND_PER_SWEEP L, with L the sweep length of the
  disc-swept-along-a-line model of the set (``sweep``): a streak's ends ramp over L, and
  their faint part lies outside the set;
* A: the sum of alpha over the set and the band.

f_hat must be known: its component along the background cannot be told from the mixing
itself (a ball colour f + eps b fits every pixel with alpha scaled by 1 / (1 + s eps)).

No value is returned (the caller keeps its other measures) where the model cannot be
trusted: a background too close to the ball's colour (|b_perp| < MIN_CONTRAST), a ring of
more than one colour (its mean alpha, ideally 0, times the band's pixels above MAX_RING_BIAS
of the area), another ball-coloured set (of MIN_OTHER_PX or more) inside the band, or too
few ring pixels.
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np

from core.vision.features import swept_disc

#: pixels beyond the set that may still hold part of the ball's edge (anti-aliasing)
BAND_PX = 2
#: extra band along a blur streak, per pixel of the sweep length L the set's moments give
#: (they see only its classified part: chosen so that synthetic streaks of up to 3.5 ball
#: radii are summed whole)
BAND_PER_SWEEP = 1.5
#: the band is at most this wide
MAX_BAND_PX = 12
#: width of the background ring outside the band
RING_PX = 2
MIN_RING = 12
#: a ball-coloured set this large (px) inside the band is another object: no estimate
MIN_OTHER_PX = 6
#: least background contrast orthogonal to the ball's colour (8-bit levels)
MIN_CONTRAST = 25.0
#: largest share of the area the ring's mean alpha (ideally 0) may imply over the band
MAX_RING_BIAS = 0.01
#: margin a crop needs around the set's bounding box for ``coverage_area``
MARGIN_PX = MAX_BAND_PX + RING_PX + 1


@lru_cache(maxsize=8)
def _perp_basis(f: tuple[float, float, float]) -> np.ndarray:
    """(3, 2) orthonormal basis (float32) of the plane orthogonal to the colour ``f``."""
    v = np.asarray(f, dtype=np.float64)
    q, _ = np.linalg.qr(np.column_stack([v / np.linalg.norm(v), np.eye(3)]))
    return q[:, 1:3].astype(np.float32)


def sweep_length(blob: np.ndarray) -> float | None:
    """Sweep length L = (m00 - pi r^2) / (2 r) (px) of the swept disc that matches the pixel
    set (``core.vision.features.swept_disc``, r^2 kept inside [0, m00 / pi]); None for an
    empty set."""
    sd = swept_disc(blob)
    if sd is None:
        return None
    m00, _l1, _s2, r2 = sd
    r2 = min(max(r2, 0.0), m00 / math.pi)
    r = math.sqrt(r2)
    return max((m00 - math.pi * r2) / (2 * r), 0.0) if r > 0 else 0.0


def coverage_area(img_bgr: np.ndarray, blob: np.ndarray, ball_mask: np.ndarray,
                  ball_dir_bgr: np.ndarray) -> float | None:
    """Coverage area (px^2) of the ball whose classified set is ``blob`` in the crop
    ``img_bgr`` (H x W x 3 uint8, MARGIN_PX around the set where the image allows);
    ``ball_mask`` (H x W) marks every ball-classified pixel of the crop; ``ball_dir_bgr``
    is the ball's colour direction. None where the mixing model cannot be trusted (module
    docstring)."""
    blob = blob.astype(bool)
    x, y, w, h = cv2.boundingRect(blob.view(np.uint8))
    if w == 0:
        return None
    length = sweep_length(blob[y:y + h, x:x + w])
    band = min(math.ceil(BAND_PX + BAND_PER_SWEEP * length), MAX_BAND_PX)
    # only the set's box + band + ring is looked at
    m = band + RING_PX + 1
    sl = (slice(max(y - m, 0), y + h + m), slice(max(x - m, 0), x + w + m))
    img_bgr, blob, ball_mask = img_bgr[sl], blob[sl], ball_mask[sl]
    # distance of every pixel from the set (0 on it): the band and the ring beyond it
    dist = cv2.distanceTransform(np.where(blob, 0, 255).astype(np.uint8), cv2.DIST_L2, 3)
    region = dist <= band
    others = ball_mask.astype(bool) & ~blob
    if others.any():
        # another ball-coloured set within the ball's reach; speckles smaller than
        # MIN_OTHER_PX are the faint ends of the ball's own streak, summed with it
        _n, lab, st, _ = cv2.connectedComponentsWithStats(others.astype(np.uint8),
                                                          connectivity=8)
        big = np.flatnonzero(st[1:, cv2.CC_STAT_AREA] >= MIN_OTHER_PX) + 1
        if len(big) and np.isin(lab[region], big).any():
            return None
    ring = (dist > band) & (dist <= band + RING_PX) & ~others
    if int(ring.sum()) < MIN_RING:
        return None
    basis = _perp_basis(tuple(float(v) for v in ball_dir_bgr))
    cp_ring = img_bgr[ring].astype(np.float32) @ basis  # (n, 2): colour orthogonal to f_hat
    k = len(cp_ring) // 2  # the median (of the two middle values for an even count)
    part = np.partition(cp_ring, (k - 1, k), axis=0)
    b = part[k] if len(cp_ring) % 2 else 0.5 * (part[k - 1] + part[k])
    bn2 = float(b @ b)
    if bn2 < MIN_CONTRAST ** 2:
        return None
    # sum over the region of alpha = n - (sum of c) . (basis b) / |b|^2 (alpha is linear in c)
    n_reg = int(region.sum())
    c_sum = np.asarray(cv2.mean(img_bgr, mask=region.astype(np.uint8))[:3]) * n_reg
    area = n_reg - float(c_sum @ (basis @ b)) / bn2
    n_band = n_reg - int(blob.sum())
    # the ring's own alpha averages 0 where the background is one colour plus noise; a
    # second colour in it shifts the mean, and the band's background likewise: refuse when
    # that shift over the band's pixels outside the set would move the area by MAX_RING_BIAS
    ring_mean = 1.0 - float((cp_ring @ b).mean()) / bn2
    if abs(ring_mean) * n_band > MAX_RING_BIAS * max(area, 1.0):
        return None
    return area
