"""Pixel classification (SPEC section 3 step 2): is this BGR value a ball pixel?

Two classifiers with one interface, ``classify(image_bgr) -> mask`` (uint8, 255 = ball):

``ColourLUT`` — the seed's supervised segmentation of RGB values. The colour cube is cut
into ``2^bits`` bins per channel; from labelled ball and background pixels we count the
class histograms ``H_b``, ``H_g``, smooth them (Gaussian, ``smooth_bins``) and keep, per bin,
the naive-Bayes likelihood ratio test

    p(c | ball) / p(c | background) > threshold,   p(c | k) = (H_k(c) + eps) / (N_k + eps n)

so a bin never seen in either class stays background. Applying it is one table look-up per
pixel: ``lut[(b >> s) << 2 bits | (g >> s) << bits | (r >> s)]`` (vectorised numpy).

``HsvThreshold`` — plain ``cv2.inRange`` in OpenCV HSV (H 0-180): the fallback and the
default when no classifier has been trained.

``ColourLUT.save`` writes an ``.npz`` (the table + JSON metadata) atomically (temporary
file + ``os.replace``); ``load_classifier`` refuses malformed files with a clear error.
"""

from __future__ import annotations

import contextlib
import json
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter

FORMAT = "pongbot-colour-lut"
FORMAT_VERSION = 1


def check_image(image: np.ndarray) -> None:
    """Raise ValueError unless ``image`` is an HxWx3 uint8 array."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8 BGR, got dtype {image.dtype}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be HxWx3 BGR, got shape {image.shape}")


def check_pixels(px: np.ndarray, name: str) -> np.ndarray:
    """``px`` as an (N, 3) uint8 array of BGR values; ValueError naming ``name`` when it is
    not that shape, not finite or outside 0..255."""
    px = np.asarray(px)
    if px.ndim != 2 or px.shape[1] != 3:
        raise ValueError(f"{name} must be an (N, 3) array of BGR values, got shape {px.shape}")
    if px.size and (np.issubdtype(px.dtype, np.floating) and not np.isfinite(px).all()):
        raise ValueError(f"{name} contains NaN or infinite values")
    if px.size and (px.min() < 0 or px.max() > 255):
        raise ValueError(f"{name} values must lie in 0..255")
    return px.astype(np.uint8)


#: above this share of pixels inside the ball box, every pixel is looked up directly
SCREEN_MAX_FRACTION = 0.3


def _check_bits(bits) -> None:
    """ValueError unless ``bits`` (per colour channel of a LUT) is an integer 3..7."""
    if isinstance(bits, bool) or not isinstance(bits, (int, np.integer)) or not 3 <= bits <= 7:
        raise ValueError(f"bits per channel must be 3..7, got {bits}")


@dataclass
class HsvThreshold:
    """Fallback classifier: lo <= HSV(pixel) <= hi (OpenCV HSV ranges, inclusive)."""

    lo: tuple[int, int, int] = (3, 110, 70)
    hi: tuple[int, int, int] = (24, 255, 255)
    kind: str = field(default="hsv", init=False)

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        if lo.shape != (3,) or hi.shape != (3,) or (lo > hi).any() or lo.min() < 0:
            raise ValueError(f"HSV thresholds must be 3 values with lo <= hi: {self.lo} {self.hi}")
        self._lo = lo.astype(np.uint8)
        self._hi = hi.astype(np.uint8)

    def classify(self, image_bgr: np.ndarray) -> np.ndarray:
        """uint8 mask, 255 where the pixel lies inside the HSV box."""
        hsv = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2HSV)
        return cv2.inRange(hsv, self._lo, self._hi)

    def describe(self) -> dict:
        return {"kind": self.kind, "lo": list(self.lo), "hi": list(self.hi)}


#: ball pixels darker than this (|BGR|, 8-bit levels) carry too little colour to vote on its
#: direction
MIN_COLOUR_NORM = 40.0


def colour_direction_meta(pixels_bgr: np.ndarray) -> list[float]:
    """``colour_direction`` as a table stores it (``meta["ball_colour_dir"]``, 6 decimals);
    ValueError when the pixels are too dark to give one."""
    return [round(float(v), 6) for v in colour_direction(pixels_bgr)]


def colour_direction(pixels_bgr: np.ndarray) -> np.ndarray:
    """Unit BGR direction of a ball's colour from its pixels (N x 3): the per-channel median
    of the pixels' own directions c / |c|, normalised. Under white light, shading and
    illumination scale a colour without turning it, so every fully covered ball pixel has
    this direction (``core.vision.coverage`` needs it); the median keeps a minority of edge
    pixels, mixed with the background, from turning it. ValueError with fewer than 10
    usable pixels."""
    px = np.asarray(pixels_bgr, dtype=np.float64).reshape(-1, 3)
    n = np.linalg.norm(px, axis=1)
    ok = n > MIN_COLOUR_NORM
    if int(ok.sum()) < 10:
        raise ValueError(f"need at least 10 ball pixels brighter than {MIN_COLOUR_NORM:g} "
                         f"to measure the ball's colour, got {int(ok.sum())}")
    d = np.median(px[ok] / n[ok, None], axis=0)
    return d / np.linalg.norm(d)


def _parse_direction(value: object) -> np.ndarray | None:
    """A stored ball colour direction (3 finite numbers, not all zero), or None when absent;
    ValueError naming the problem otherwise."""
    if value is None:
        return None
    try:
        d = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"ball_colour_dir must be 3 numbers, got {value!r}") from None
    if d.shape != (3,) or not np.all(np.isfinite(d)) or not np.linalg.norm(d) > 0:
        raise ValueError(f"ball_colour_dir must be 3 finite numbers, not all zero, got {value!r}")
    return d / np.linalg.norm(d)


class ColourLUT:
    """A trained 3-D colour look-up table. ``lut`` has 2^(3 bits) entries, 0 or 255.
    ``meta["ball_colour_dir"]``, when present, is the trained ball's colour direction
    (``colour_direction``)."""

    kind = "lut"

    def __init__(self, lut: np.ndarray, bits: int, meta: dict | None = None):
        _check_bits(bits)
        lut = np.asarray(lut)
        n = 1 << (3 * bits)
        if lut.shape == (1 << bits,) * 3:
            lut = lut.reshape(-1)
        if lut.shape != (n,):
            raise ValueError(
                f"look-up table must have {n} entries for {bits} bits, got {lut.shape}")
        self.bits = bits
        self.shift = 8 - bits
        self.lut = np.where(lut > 0, 255, 0).astype(np.uint8)
        self.meta = dict(meta or {})
        self.ball_colour_dir = _parse_direction(self.meta.get("ball_colour_dir"))
        # the BGR box holding every ball bin: a pixel outside it is background for sure
        ball = np.nonzero(self.lut.reshape((1 << bits,) * 3))
        if len(ball[0]):
            self._box_lo = np.array([a.min() << self.shift for a in ball], np.uint8)
            self._box_hi = np.array([((a.max() + 1) << self.shift) - 1 for a in ball],
                                    np.uint8)
        else:
            self._box_lo = self._box_hi = None

    # ------------------------------------------------------------------ training
    @classmethod
    def train_from_pixels(
        cls,
        ball_bgr: np.ndarray,
        background_bgr: np.ndarray,
        bits: int = 5,
        smooth_bins: float = 0.7,
        threshold: float = 1.0,
        prior_ball: float | None = 0.5,
        meta: dict | None = None,
        colour_bgr: np.ndarray | None = None,
    ) -> ColourLUT:
        """Learn the table from labelled BGR values (N x 3 ball, M x 3 background).

        The ball's colour direction is measured on ``colour_bgr`` (fully covered ball pixels,
        when the labels know them), else on the ball pixels themselves.

        Ball where p(c | ball) P(ball) > threshold p(c | bg) P(bg). ``prior_ball`` None uses
        the labelled frequencies (P(ball) = N / (N + M): the Bayes rule that minimises the
        pixel error on the training images -- right for truth masks, whose edge pixels are
        labelled by coverage); 0.5 weighs the two classes equally (right for a handful of
        clicked pixels).
        """
        _check_bits(bits)  # before the histogram, whose size is 2^(3 bits)
        if not (np.isfinite(smooth_bins) and smooth_bins >= 0):
            raise ValueError(f"smoothing must be >= 0 bins, got {smooth_bins}")
        if not (np.isfinite(threshold) and threshold > 0):
            raise ValueError(f"the decision threshold must be > 0, got {threshold}")
        ball = check_pixels(ball_bgr, "ball_bgr")
        bg = check_pixels(background_bgr, "background_bgr")
        if len(ball) < 10:
            raise ValueError(f"need at least 10 ball pixels to train, got {len(ball)}")
        if len(bg) < 10:
            raise ValueError(f"need at least 10 background pixels to train, got {len(bg)}")
        if prior_ball is None:
            prior_ball = len(ball) / (len(ball) + len(bg))
        if not 0 < prior_ball < 1:
            raise ValueError(f"prior_ball must lie in (0, 1), got {prior_ball}")
        nb = 1 << bits
        shape = (nb, nb, nb)

        def hist(px: np.ndarray) -> np.ndarray:
            q = (px >> (8 - bits)).astype(np.int64)
            idx = (q[:, 0] << (2 * bits)) | (q[:, 1] << bits) | q[:, 2]
            h = np.bincount(idx, minlength=nb**3).astype(np.float64).reshape(shape)
            if smooth_bins > 0:
                h = gaussian_filter(h, smooth_bins, mode="constant")
            return h

        hb, hg = hist(ball), hist(bg)
        eps = 1e-3
        # p(c | k) = (H_k(c) + eps) / (N_k + eps * n_bins)
        pb = (hb + eps) / (hb.sum() + eps * hb.size)
        pg = (hg + eps) / (hg.sum() + eps * hg.size)
        # decide ball where p(c|ball) P(ball) > threshold * p(c|bg) P(bg), and the bin was
        # actually populated by ball samples (an unseen colour stays background)
        ratio_needed = threshold * (1 - prior_ball) / prior_ball
        lut = (pb > ratio_needed * pg) & (hb > 0.05)
        info = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "n_ball": len(ball),
            "n_background": len(bg),
            "bits": bits,
            "smooth_bins": smooth_bins,
            "threshold": threshold,
            "prior_ball": prior_ball,
            "ball_bins": int(lut.sum()),
        }
        colour_px = ball if colour_bgr is None else check_pixels(colour_bgr, "colour_bgr")
        # too few bright ball pixels: a table without it (the coverage area is then off)
        with contextlib.suppress(ValueError):
            info["ball_colour_dir"] = colour_direction_meta(colour_px)
        info.update(meta or {})
        return cls(lut.reshape(-1), bits, info)

    @classmethod
    def train_from_images(
        cls,
        images: list[np.ndarray],
        masks: list[np.ndarray],
        max_background_per_image: int | None = 200_000,
        seed: int = 0,
        exclude_edge: bool = True,
        **kwargs,
    ) -> ColourLUT:
        """Train from images and ball masks (non-zero = ball). With ``exclude_edge`` a
        2-pixel band around each ball is left out of both classes (hand-drawn masks are
        unsure there); without it every pixel counts (exact truth masks)."""
        if len(images) != len(masks) or not images:
            raise ValueError(f"need as many masks as images (>0): {len(images)} vs {len(masks)}")
        rng = np.random.default_rng(seed)
        balls, bgs = [], []
        k = np.ones((5, 5), np.uint8)
        for i, (img, m) in enumerate(zip(images, masks, strict=True)):
            check_image(img)
            m = np.asarray(m)
            if m.ndim == 3:
                m = m[..., 0]
            if m.shape != img.shape[:2]:
                raise ValueError(f"mask {i} has shape {m.shape}, image {img.shape[:2]}")
            ball_m = (m > 0).astype(np.uint8)
            inner = cv2.erode(ball_m, np.ones((3, 3), np.uint8)) if exclude_edge else ball_m
            outer = cv2.dilate(ball_m, k) if exclude_edge else ball_m
            balls.append(img[inner > 0])
            bg = img[outer == 0]
            if max_background_per_image is not None and len(bg) > max_background_per_image:
                bg = bg[rng.choice(len(bg), max_background_per_image, replace=False)]
            bgs.append(bg)
        return cls.train_from_pixels(np.concatenate(balls), np.concatenate(bgs), **kwargs)

    # ------------------------------------------------------------------ applying
    def classify(self, image_bgr: np.ndarray) -> np.ndarray:
        """uint8 mask (255 = ball), one table look-up per pixel inside the ball bins' BGR box.

        Most of a scene lies outside the box around the table's ball bins, so the pixels
        are first screened with one ``cv2.inRange`` pass and only those inside are looked
        up (the same answer as looking up every pixel, at a fraction of the cost)."""
        h, w = image_bgr.shape[:2]
        if self._box_lo is None:
            return np.zeros((h, w), np.uint8)
        inside = cv2.findNonZero(cv2.inRange(image_bgr, self._box_lo, self._box_hi))
        if inside is None:
            return np.zeros((h, w), np.uint8)
        if len(inside) > SCREEN_MAX_FRACTION * h * w:
            return self._lookup(image_bgr)
        xy = inside.reshape(-1, 2)
        cols, rows = xy[:, 0], xy[:, 1]
        out = np.zeros((h, w), np.uint8)
        out[rows, cols] = self._lookup(image_bgr[rows, cols])
        return out

    def _lookup(self, bgr: np.ndarray) -> np.ndarray:
        """The table entry of each pixel of ``bgr`` (..., 3)."""
        q = bgr.astype(np.uint16 if self.bits <= 5 else np.uint32) >> self.shift
        idx = (q[..., 0] << (2 * self.bits)) | (q[..., 1] << self.bits) | q[..., 2]
        return np.take(self.lut, idx)

    def coarsened(self, bits: int) -> ColourLUT:
        """The same table at ``bits`` < self.bits per channel: a coarse bin is ball when any
        of the fine bins it holds is (max-pooling; for a liberal first pass)."""
        if not 3 <= bits <= self.bits:
            raise ValueError(f"can only coarsen to 3..{self.bits} bits, got {bits}")
        n, f = 1 << bits, 1 << (self.bits - bits)
        cube = self.lut.reshape((n, f, n, f, n, f))
        return ColourLUT(cube.max(axis=(1, 3, 5)).reshape(-1), bits,
                         {**self.meta, "coarsened_from_bits": self.bits})

    def describe(self) -> dict:
        return {"kind": self.kind, "bits": self.bits, **self.meta}

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> Path:
        """Write ``path`` (.npz) atomically: a half-written file never replaces a good one."""
        from core.io.atomic import atomic_write

        return atomic_write(path, lambda fh: np.savez_compressed(
            fh, lut=(self.lut > 0).astype(np.uint8), bits=np.int64(self.bits),
            meta=np.array(json.dumps(self.meta))), binary=True)


Classifier = ColourLUT | HsvThreshold


def load_classifier(path: str | Path) -> ColourLUT:
    """Load a ``ColourLUT`` written by ``save``; ValueError naming the file on any problem."""
    p = Path(path)
    try:
        found = p.is_file()
    except OSError as err:  # a name longer than the file system takes (ENAMETOOLONG)
        raise ValueError(f"{str(p)[:80]}...: cannot be a classifier file "
                         f"({err.strerror or err})") from None
    if not found:
        raise ValueError(f"{p}: no such classifier file")
    try:
        z = np.load(p, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError("a single array, not an .npz archive")
        with z:
            lut, bits_arr, meta = z["lut"], z["bits"], json.loads(str(z["meta"]))
    except KeyError as err:
        raise ValueError(f"{p}: not a colour classifier file "
                         f"({err.args[0] if err.args else err})") from None
    except Exception as err:
        raise ValueError(f"{p}: not a colour classifier file ({type(err).__name__}: "
                         f"{err})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        fmt = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ValueError(f"{p}: not a colour classifier file (format {fmt!r})")
    if bits_arr.shape != () or bits_arr.dtype.kind not in "iu":
        raise ValueError(f"{p}: 'bits' must be one integer, got {bits_arr.dtype} "
                         f"{bits_arr.shape}")
    if lut.dtype.kind not in "biuf" or (lut.dtype.kind == "f" and not np.isfinite(lut).all()):
        raise ValueError(f"{p}: the look-up table must hold finite numbers, got {lut.dtype}")
    try:
        table = ColourLUT(lut, int(bits_arr), meta)
    except ValueError as err:
        raise ValueError(f"{p}: {err}") from None
    if not table.lut.any():
        raise ValueError(f"{p}: the look-up table has no ball colour (every bin is "
                         f"background): the ball would never be seen")
    return table


def train_from_pixels(ball_bgr: np.ndarray, background_bgr: np.ndarray, **kwargs) -> ColourLUT:
    """A LUT from operator-clicked pixels (N x 3 ball, M x 3 background BGR values);
    keyword arguments as ``ColourLUT.train_from_pixels`` (bits, smooth_bins, threshold)."""
    return ColourLUT.train_from_pixels(ball_bgr, background_bgr, **kwargs)


def train_from_image(image_bgr: np.ndarray, ball_mask: np.ndarray, **kwargs) -> ColourLUT:
    """A LUT from one labelled image (mask non-zero = ball); see ``train_from_images``."""
    return ColourLUT.train_from_images([image_bgr], [ball_mask], **kwargs)
