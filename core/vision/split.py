"""Shading split of a merged pixel set: a ball in front of a flat look-alike of its colour.

Colour alone cannot separate a ball flying in front of an orange patch (a cap, a shirt, a
poster, a second ball lying still): both classify as ball and form ONE pixel set. The two
differ in shading. A flat, evenly lit patch has one brightness (up to pixel noise), while a
sphere's brightness varies over its disc (Lambert: ambient + diffuse n . l, from the lit
cap to the flat ambient of its shadow side), mostly away from the patch's level.

For a set S (its pixels in the window ``bgr``), with brightness V its brightest colour
channel on average (R for an orange ball; shading scales the three channels alike):

1. the interior I = S eroded by one pixel (the anti-aliased rim of a patch mixes it with
   the background: neither level);
2. the patch level L: the centre of the densest 5-level band of the histogram of V over I;
   the tolerance m = max(contrast L, MIN_TOLERANCE);
3. the set is a flat patch when the share of I within L +- m is at least ``flat_fraction``
   (a lone ball is not: its shading spreads V far wider than m, see below);
4. the sub-sets: the 8-connected sets of {p in I : |V(p) - L| > m} (cores of at least
   CORE_SHARE min_pixels), each with the set's rim pixels next to it that the erosion
   removed, kept when it then has at least ``min_pixels`` pixels (the pixel-noise specks
   of a flat patch are far smaller).

Step 3 keeps a lone ball whole: its V runs from ambient to fully lit, so no +-m band holds
half of it. A sub-set misses the ball's pixels that happen to be as bright as the patch
(the highlight, near the rim, and edge pixels mixed with the patch); the pipeline takes its
moments as they are (on rendered rallies its m00 is the disc's within 2 % in the median;
the circle through its hull is larger by 6-19 %). A patch whose level lies inside the
ball's own shading range (as bright as its mid-tones) cuts the ball in two sub-sets, its lit
and its shadow side; both are offered. The rendered look-alikes are all at least as bright
as the ball's lit side.

Cost: an erosion, a masked mean and a histogram of the set's box (the labelling only when
enough pixels are off-level): a few tens of microseconds for a few thousand pixels. The
pipeline calls it only for a set that passes the single-set criteria and is large enough
to hold a sub-set beside its flat share (m00 >= min_pixels / (1 - flat_fraction)).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: the tolerance about the patch level never drops under this (grey levels): pixel noise
MIN_TOLERANCE = 3
#: the width (grey levels) of the histogram band whose centre is the patch level
MODE_BAND = 5
#: an off-level core needs this share of min_pixels before its rim is given back (a small
#: ball at the patch's edge loses a large share of its pixels to the erosion)
CORE_SHARE = 0.25

_K3 = np.ones((3, 3), np.uint8)


@dataclass(frozen=True)
class SubSet:
    """One sub-set, in the window's coordinates: ``mask`` (uint8 0/1) covers the window's
    columns x..x+w-1 and rows y..y+h-1; m00 its pixel count, (col_c, row_c) its centroid."""

    mask: np.ndarray
    x: int
    y: int
    m00: float
    col_c: float
    row_c: float

    @property
    def w(self) -> int:
        return int(self.mask.shape[1])

    @property
    def h(self) -> int:
        return int(self.mask.shape[0])


@dataclass(frozen=True)
class SplitResult:
    """The sub-sets of a flat patch (``subsets``), its brightness level L, the tolerance m
    and ``flat_share``, the share of the set's interior within L +- m."""

    subsets: tuple[SubSet, ...]
    level: int
    tolerance: int
    flat_share: float


def brightest_channel(bgr: np.ndarray, set_mask: np.ndarray) -> int:
    """The colour channel (0 B, 1 G, 2 R) brightest on average over the set: Lambert shading
    under white light scales all three alike, and the brightest has the finest levels."""
    return int(np.argmax(cv2.mean(bgr, set_mask)[:3]))


def shading_split(bgr: np.ndarray, set_mask: np.ndarray, contrast: float,
                  flat_fraction: float, min_pixels: float) -> SplitResult | None:
    """Split the set ``set_mask`` (uint8, non-zero = the set; same height/width as ``bgr``)
    when it is a flat patch with darker or brighter sub-sets (module docstring).

    Returns None when the set is not a flat patch (or too small to have an interior);
    otherwise its sub-sets of at least ``min_pixels`` pixels (possibly none), each with
    the set's rim pixels next to it that the erosion took back."""
    if bgr.shape[:2] != set_mask.shape[:2]:
        raise ValueError(f"window {bgr.shape[:2]} and set mask {set_mask.shape[:2]} differ")
    if not contrast > 0:
        return None
    inner = cv2.erode(set_mask, _K3, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    ch = brightest_channel(bgr, set_mask)
    hist = cv2.calcHist([bgr], [ch], inner, [256], [0, 256]).ravel()
    c = np.cumsum(hist)
    total = float(c[-1])
    if total <= 0 or total < 2 * min_pixels:  # (min_pixels 0, a set with no interior)
        return None
    # densest MODE_BAND-level band: band[i] = sum hist[i + 1 : i + 1 + MODE_BAND]
    level = int(np.argmax(c[MODE_BAND:] - c[:-MODE_BAND])) + 1 + MODE_BAND // 2
    m = max(round(contrast * level), MIN_TOLERANCE)
    lo, hi = max(level - m, 0), min(level + m, 255)
    n_flat = float(c[hi] - (c[lo - 1] if lo > 0 else 0.0))
    flat = n_flat / total
    if flat < flat_fraction:
        return None
    core_min = CORE_SHARE * min_pixels
    if total - n_flat < core_min:  # too few off-level pixels for any sub-set
        return SplitResult((), level, m, flat)
    lo3, hi3 = [0, 0, 0], [255, 255, 255]
    lo3[ch], hi3[ch] = lo, hi
    off = cv2.bitwise_and(cv2.bitwise_not(cv2.inRange(bgr, tuple(lo3), tuple(hi3))), inner)
    _n, labels, stats, _c = cv2.connectedComponentsWithStats(off, connectivity=8,
                                                             ltype=cv2.CV_32S)
    out = []
    hh, ww = set_mask.shape[:2]
    for j in (np.nonzero(stats[1:, cv2.CC_STAT_AREA] >= core_min)[0] + 1).tolist():
        x, y, w, h = (int(q) for q in stats[j, :4])
        # the sub-set's box grown by the rim pixel, clipped to the window
        x0, y0, x1, y1 = max(x - 1, 0), max(y - 1, 0), min(x + w + 1, ww), min(y + h + 1, hh)
        sub = (labels[y0:y1, x0:x1] == j).view(np.uint8)
        # the rim back: set pixels next to the sub-set that the erosion removed (not the
        # patch's interior pixels around it)
        rim = cv2.bitwise_and(set_mask[y0:y1, x0:x1], cv2.bitwise_not(inner[y0:y1, x0:x1]))
        grown = (cv2.bitwise_or(sub, cv2.bitwise_and(cv2.dilate(sub, _K3), rim)) != 0
                 ).view(np.uint8)
        mo = cv2.moments(grown, binaryImage=True)
        if mo["m00"] < min_pixels:
            continue
        out.append(SubSet(grown, x0, y0, float(mo["m00"]), x0 + mo["m10"] / mo["m00"],
                          y0 + mo["m01"] / mo["m00"]))
    return SplitResult(tuple(out), level, m, flat)
