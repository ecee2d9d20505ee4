"""Reference-marker sets in one image (SPEC 8; ``[reference]``, used by ``core.pose.reference``).

The markers are matt spheres of a colour nothing else in the hall has. Coarse to fine, as
the ball's search (``core.vision.pipeline``): every ``DECIMATION``-th pixel is classified by
the HSV band ``reference.hsv_lo .. hsv_hi``; each coarse set's padded box is classified
again at full resolution and its largest set taken. A set is a sighting when

* its pixel count m00 lies within ``[min_m00, max_m00]`` (the caller's bounds, from the
  markers' distances),
* it is a solid disc: m00 >= MIN_FILL * (pi / 4) w h of its bounding box (w, h + 1 px;
  a ball passing in front of a marker cuts a bite out of it),
* it does not touch the image border or the edge of the window searched (a cut disc's
  centroid is not the marker's image).

Given search windows (the markers' expected places), only those are classified, at full
resolution.

Its features are the set's moments (seed eqs. 1-4): centroid (m10/m00, m01/m00) and m00.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from core.config import ReferenceConfig
from core.vision.blobs import Blob, coarse_boxes, find_blobs
from core.vision.classify import HsvThreshold, check_image

#: Coarse search on every 3rd pixel (a marker at 4 m is ~30 px across).
DECIMATION = 3
#: A sighting fills at least this share of the ellipse inscribed in its bounding box.
MIN_FILL = 0.8
#: Coarse sets looked at, largest first.
MAX_SETS = 6


class MarkerSets:
    """The marker-coloured solid discs of an image (full-image pixels, largest first)."""

    def __init__(self, rcfg: ReferenceConfig) -> None:
        self.classifier = HsvThreshold(tuple(rcfg.hsv_lo), tuple(rcfg.hsv_hi))

    def find(self, img: np.ndarray, min_m00: float, max_m00: float,
             windows: list[tuple[int, int, int, int]] | None = None) -> list[Blob]:
        """Sightings with min_m00 <= m00 <= max_m00 (see the module docstring), in the whole
        image or, given ``windows`` (c0, c1, r0, r1), in those only (classified at full
        resolution; a set cut by a window's edge is not a sighting)."""
        check_image(img)
        h, w = img.shape[:2]
        boxes: list[tuple[int, int, int, int]] = []
        if windows is None:
            d = DECIMATION
            small = cv2.resize(img, (w // d, h // d), interpolation=cv2.INTER_NEAREST)
            coarse = coarse_boxes(self.classifier.classify(small), step=d,
                                  min_pixels=max(1.0, 0.3 * min_m00 / d / d),
                                  max_pixels=2.0 * max_m00 / d / d)[:MAX_SETS]
            pad = 2 * d + 1
            boxes = [(b.col_min - pad, b.col_max + pad + 1, b.row_min - pad, b.row_max + pad + 1)
                     for b in coarse]
        else:
            boxes = list(windows)
        out: list[Blob] = []
        for c0, c1, r0, r1 in boxes:
            c0, c1, r0, r1 = max(c0, 0), min(c1, w), max(r0, 0), min(r1, h)
            if c1 - c0 < 3 or r1 - r0 < 3:
                continue
            for s in find_blobs(self.classifier.classify(img[r0:r1, c0:c1]), offset=(c0, r0),
                                min_pixels=max(1, int(min_m00)))[:MAX_SETS]:
                disc = math.pi / 4 * (s.w_bb_px + 1) * (s.h_bb_px + 1)
                cut = (s.col_min <= c0 or s.row_min <= r0 or s.col_max >= c1 - 1
                       or s.row_max >= r1 - 1)
                if (s.m00 <= max_m00 and s.m00 >= MIN_FILL * disc and not cut
                        and all(abs(s.col_c - o.col_c) > 1 or abs(s.row_c - o.row_c) > 1
                                for o in out)):
                    out.append(s)
        out.sort(key=lambda s: -s.m00)
        return out
