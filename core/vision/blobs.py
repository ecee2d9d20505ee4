"""Pixel set representation (SPEC section 3 step 3): 8-connected blobs of a binary mask.

``find_blobs(mask)`` labels the mask with ``cv2.connectedComponentsWithStats``
(connectivity 8) and returns one ``Blob`` per pixel set with its zeroth and first moments
(seed eqs. 1-2: m00 = number of pixels, centroid (m10/m00, m01/m00)) and its pixel extent.
``offset`` (col, row) and ``step`` map mask pixels back to full-image pixels when the mask
is a window (ROI) or a decimated copy (every ``step``-th pixel) of the image; then m00 is
scaled by step^2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True, slots=True)
class Blob:
    """One pixel set in full-image pixels (col, row). Extents are inclusive pixel indices."""

    m00: float
    col_c: float
    row_c: float
    col_min: int
    col_max: int
    row_min: int
    row_max: int
    label: int = 0

    @property
    def w_bb_px(self) -> float:
        """Seed eq. 3: w_bb = |U_max - U_min|."""
        return float(self.col_max - self.col_min)

    @property
    def h_bb_px(self) -> float:
        """Seed eq. 4: h_bb = |V_max - V_min|."""
        return float(self.row_max - self.row_min)

    def touches_border(self, width: int, height: int) -> bool:
        return (self.col_min <= 0 or self.row_min <= 0 or self.col_max >= width - 1
                or self.row_max >= height - 1)


def label_mask(mask: np.ndarray) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """cv2.connectedComponentsWithStats with 8-connectivity (n, labels, stats, centroids)."""
    if mask.dtype != np.uint8 or mask.ndim != 2:
        raise ValueError(f"mask must be a 2-D uint8 array, got {mask.dtype} {mask.shape}")
    return cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_32S)


def find_blobs(
    mask: np.ndarray,
    offset: tuple[int, int] = (0, 0),
    step: int = 1,
    min_pixels: int = 1,
) -> list[Blob]:
    """Blobs of ``mask`` (non-zero = foreground), largest first.

    For ``step`` > 1 the mask pixel (i, j) stands for image pixel (step i, step j); the
    extents then cover the step x step cell each pixel represents.
    """
    n, _labels, stats, cents = label_mask(mask)
    if n <= 1:
        return []
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.nonzero(areas >= min_pixels)[0] + 1
    keep = keep[np.argsort(-stats[keep, cv2.CC_STAT_AREA], kind="stable")]
    oc, orow = offset
    blobs = []
    for lab in keep:
        x, y, w, h, a = (int(v) for v in stats[lab, :5])
        cx, cy = cents[lab]
        blobs.append(Blob(
            m00=float(a * step * step),
            col_c=float(oc + cx * step + (step - 1) / 2),
            row_c=float(orow + cy * step + (step - 1) / 2),
            col_min=oc + x * step,
            col_max=oc + (x + w) * step - 1,
            row_min=orow + y * step,
            row_max=orow + (y + h) * step - 1,
            label=int(lab),
        ))
    return blobs


@dataclass(frozen=True, slots=True)
class CoarseBox:
    """A pixel set of a (decimated) search mask, in full-image pixels: its extent
    (inclusive) and its approximate pixel count ``m00_est`` (full-image pixels)."""

    m00_est: float
    col_min: int
    col_max: int
    row_min: int
    row_max: int


def coarse_boxes(
    mask: np.ndarray,
    offset: tuple[int, int] = (0, 0),
    step: int = 1,
    min_pixels: float = 1.0,
    max_pixels: float = math.inf,
) -> list[CoarseBox]:
    """The outer 8-connected pixel sets of ``mask`` as boxes, largest first: the cheap first
    pass of the coarse-to-fine search (``cv2.findContours`` on the outer borders only, a
    fraction of the cost of labelling every pixel; each box is then refined at full
    resolution, where the exact moments are taken).

    The pixel count of a set is estimated from its outer border polygon (vertices at pixel
    centres) with Pick's theorem, pixels = A + B / 2 + 1 (A its area, B the number of
    border pixels, here the polygon's length: exact for straight and diagonal runs);
    holes are not subtracted. ``min_pixels``/``max_pixels``: kept when
    min_pixels <= estimate <= max_pixels (mask pixels).
    """
    if mask.dtype != np.uint8 or mask.ndim != 2:
        raise ValueError(f"mask must be a 2-D uint8 array, got {mask.dtype} {mask.shape}")
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    oc, orow = offset
    out = []
    for c in contours:
        x, y, w, h = cv2.boundingRect(c)
        if w * h < min_pixels:  # the box bounds the count from above
            continue
        est = cv2.contourArea(c) + _border_pixels(c) / 2 + 1
        if not min_pixels <= est <= max_pixels:
            continue
        out.append(CoarseBox(est * step * step, oc + x * step, oc + (x + w) * step - 1,
                             orow + y * step, orow + (y + h) * step - 1))
    out.sort(key=lambda b: -b.m00_est)
    return out


def _border_pixels(contour: np.ndarray) -> float:
    """Border pixels of a CHAIN_APPROX_SIMPLE contour: the chain-code steps between its
    vertices (each straight or diagonal run of n steps is n pixels), max(|dx|, |dy|)."""
    p = contour.reshape(-1, 2)
    if len(p) < 2:
        return 0.0  # a single pixel: A = 0, B = 0, 1 pixel
    d = np.abs(np.diff(p, axis=0, append=p[:1]))
    return float(np.maximum(d[:, 0], d[:, 1]).sum())
