"""The lens position at a capture from the fixed reference markers in its image (SPEC 8).

A marker i (surveyed centre P_i, robot frame; ``[reference]``) seen in the image gives the
ray from the lens toward it: the unit direction d_i (robot-parallel axes) of the monocular
pose (``core.pose.monocular`` with the marker's radius: the centroid undistorted, the CCD
rotation and the sphere's off-axis image taken out) and the distance D_i from its apparent
size. The lens L is where the rays meet, in least squares over (L, s_1 .. s_n):

    L + s_i d_i = P_i,   i = 1 .. n  (n >= 2)

This uses only the markers' bearings: the size's depth error grows with the distance D as
D sigma_m00 / (2 m00), the rays' with D^2 sigma_theta / b for a baseline b between the
markers (~3 mm at 4 m and 1 m apart, against ~4 cm from a 30 px marker's size). A fix is
trusted when the rays pass close to one point (rms residual <= ``max_residual_m``), each s_i
agrees with its size distance D_i within SIZE_TOLERANCE (a wrong assignment, a look-alike),
and L lies within ``max_jump_m`` of the previous fix (when that is at most JUMP_WINDOW_S
old). One marker alone gives no fix: L = P - D d from its size alone is off by several cm
(the colour band leaves out the anti-aliased rim: a 14 px marker's area ~10 % low, its
distance ~5 % long), so the caller falls back to the robot's reports then.

Which set is which marker: each marker's expected pixel is its projection from a lens guess
(the previous fix, else the caller's); among the sets inside each marker's search window
(``search_half_px`` + the marker's radius about it; only those windows are searched) the
assignment taken is the one
with the most markers and, among those, the pixel offsets between the markers closest to
the expected ones (those change only with the markers' depth, not with the lens's sideways
moves). Without a previous fix, when the caller's guess finds fewer than two markers (or
there is none), the whole image is searched about the park pose, each window widened by
the whole workspace's reach.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from core.config import RigConfig
from core.pose.monocular import PoseEstimator
from core.vision.blobs import Blob
from core.vision.features import blob_features
from core.vision.reference import MarkerSets

#: A marker's triangulated range s_i and its size distance D_i agree within this share.
SIZE_TOLERANCE = 0.25
#: The previous fix bounds the next one (``max_jump_m``) when it is at most this old.
JUMP_WINDOW_S = 0.1
#: A marker's m00 may lie within these multiples of its expected on-axis disc area (the
#: off-axis stretch, motion blur, the anti-aliased rim the colour band leaves out).
AREA_BOUNDS = (0.3, 3.0)


@dataclass(frozen=True)
class LensFix:
    """The lens position (robot frame) at a capture, measured from ``n_markers`` (>= 2)
    markers; ``residual_m``: rms miss of their rays; ``markers_px``: each marker's set
    centroid (None: not seen)."""

    t_capture_s: float
    lens_xyz_robot: np.ndarray
    n_markers: int
    residual_m: float
    markers_px: tuple[tuple[float, float] | None, ...]


def triangulate(points: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(L, s, rms residual) of L + s_i d_i = P_i in least squares; ``points`` (n, 3) the P_i,
    ``dirs`` (n, 3) unit directions, n >= 2 and not all parallel."""
    n = len(points)
    a = np.zeros((3 * n, 3 + n))
    for i in range(n):
        a[3 * i:3 * i + 3, :3] = np.eye(3)
        a[3 * i:3 * i + 3, 3 + i] = dirs[i]
    b = np.asarray(points, dtype=np.float64).reshape(-1)
    x, *_ = np.linalg.lstsq(a, b, rcond=None)
    res = a @ x - b
    return x[:3], x[3:], float(np.sqrt(np.mean(res**2)))


class ReferenceLocator:
    """Marker sets -> which marker -> the lens position (see the module docstring)."""

    def __init__(self, cfg: RigConfig) -> None:
        self.rcfg = cfg.reference
        self.markers = np.asarray(self.rcfg.markers_xyz_m, dtype=np.float64)
        self.sets = MarkerSets(self.rcfg)
        self.pose = PoseEstimator(cfg)
        self.pose.radius_m = self.rcfg.radius_m
        self.park_lens = (np.asarray(cfg.workspace.park_xyz_m, dtype=np.float64)
                          + np.asarray(cfg.calibration.lens_offset_m, dtype=np.float64))
        ws = cfg.workspace
        self.reach_m = math.hypot(ws.x_max_m - ws.x_min_m, ws.z_max_m - ws.z_min_m)
        self.last: LensFix | None = None
        #: why the newest image gave no trusted fix ("" when it did)
        self.last_reject = ""

    # ------------------------------------------------------------------ geometry
    def _ray(self, blob: Blob, t_s: float) -> tuple[np.ndarray, float]:
        """(unit direction, size distance) of a marker set."""
        xyz = np.asarray(self.pose.estimate(blob_features(blob), t_s).xyz_camera,
                         dtype=np.float64)
        dist = float(np.linalg.norm(xyz))
        return xyz / dist, dist

    # ------------------------------------------------------------------ per image
    def locate(self, img: np.ndarray, t_capture_s: float,
               lens_guess: np.ndarray | None = None) -> LensFix | None:
        """The lens position at this capture from the markers in ``img``; None (and
        ``last_reject`` says why) when no marker is usable."""
        t = float(t_capture_s)
        prev = self.last if (self.last is not None
                             and 0 < t - self.last.t_capture_s <= JUMP_WINDOW_S) else None
        if prev is not None:
            guess = prev.lens_xyz_robot
        elif lens_guess is not None:
            guess = np.asarray(lens_guess, dtype=np.float64)
        else:
            guess = None
        choice, sets = (None, []) if guess is None else self.sightings(img, guess, 0.0)
        if (choice is None or sum(c is not None for c in choice) < 2) and prev is None:
            # no recent fix to go by (and the guess, if any, did not find them): the whole
            # image, about the park pose with the workspace's reach
            choice, sets = self.sightings(img, self.park_lens, self.reach_m)
        if choice is None:
            self.last_reject = ("no marker in view" if not sets else
                                f"{len(sets)} marker-coloured set(s), none where a marker "
                                f"should be")
            return None
        idx = [i for i, s in enumerate(choice) if s is not None]
        if len(idx) < 2:
            return self._reject(f"only marker {idx[0]} in view (two are needed)")
        rays = [self._ray(choice[i], t) for i in idx]
        lens, s, res = triangulate(self.markers[idx], np.array([d for d, _ in rays]))
        if res > self.rcfg.max_residual_m:
            return self._reject(f"the markers' rays miss each other by {res * 1e3:.0f} mm "
                                f"(> reference.max_residual_m)")
        for i, si, (_, dist) in zip(idx, s, rays, strict=True):
            if not abs(si - dist) <= SIZE_TOLERANCE * dist:
                return self._reject(f"marker {i} is {si:.2f} m away by the rays but "
                                    f"{dist:.2f} m by its size")
        if prev is not None:
            jump = float(np.linalg.norm(lens - prev.lens_xyz_robot))
            if jump > self.rcfg.max_jump_m:
                return self._reject(f"the lens moved {jump * 100:.0f} cm since the previous "
                                    f"image (> reference.max_jump_m)")
        px = tuple((s.col_c, s.row_c) if s is not None else None for s in choice)
        fix = LensFix(t, lens, len(idx), res, px)
        self.last = fix
        self.last_reject = ""
        return fix

    def sightings(self, img: np.ndarray, guess: np.ndarray, slack: float
                  ) -> tuple[tuple[Blob | None, ...] | None, list[Blob]]:
        """(each marker's set or None, all sets found) about the lens position ``guess``
        (``slack`` > 0: anywhere within that of it, the whole image searched; else only
        each marker's window)."""
        lam, r = self.pose.image_distance_px, self.rcfg.radius_m
        dists = np.linalg.norm(self.markers - guess, axis=1)
        near = max(float(dists.min()) - slack, 2 * r)
        area = [math.pi * (lam * r / d) ** 2 for d in (near, float(dists.max()) + slack)]
        expected = self._expected(guess, dists, slack)
        windows = None if slack > 0 else [
            (int(e[0] - g), int(e[0] + g) + 1, int(e[1] - g), int(e[1] + g) + 1)
            for e, g in expected if e is not None]
        sets = self.sets.find(img, AREA_BOUNDS[0] * area[1], AREA_BOUNDS[1] * area[0], windows)
        return self._assign(sets, expected), sets

    def _reject(self, why: str) -> None:
        self.last_reject = why
        return None

    def _expected(self, guess: np.ndarray, dists: np.ndarray, slack: float
                  ) -> list[tuple[tuple[float, float] | None, float]]:
        """Per marker: its pixel seen from ``guess`` (None behind the lens) and the
        half-size of its search window there (``search_half_px`` + its radius, widened by
        ``slack`` at its distance)."""
        lam = self.pose.image_distance_px
        return [(self.pose.pixel_of(p - guess),
                 self.rcfg.search_half_px + lam * (self.rcfg.radius_m + slack) / float(d))
                for p, d in zip(self.markers, dists, strict=True)]

    def _assign(self, sets: list[Blob],
                expected: list[tuple[tuple[float, float] | None, float]]
                ) -> tuple[Blob | None, ...] | None:
        """Each marker's set (None: not seen) among the sets inside its window
        (``_expected``), or None when no marker is seen."""
        cands: list[list[int | None]] = []
        for e, gate in expected:
            opts: list[int | None] = [None]
            if e is not None:
                opts += [j for j, s in enumerate(sets)
                         if abs(s.col_c - e[0]) <= gate and abs(s.row_c - e[1]) <= gate]
            cands.append(opts)
        best, best_key = None, None
        for combo in itertools.product(*cands):
            used = [j for j in combo if j is not None]
            if not used or len(set(used)) < len(used):
                continue
            mismatch = 0.0
            seen = [(i, j) for i, j in enumerate(combo) if j is not None]
            for (i, a), (k, b) in itertools.combinations(seen, 2):
                de = np.subtract(expected[k][0], expected[i][0])
                dm = (sets[b].col_c - sets[a].col_c, sets[b].row_c - sets[a].row_c)
                mismatch += float(np.hypot(*(dm - de)))
            if len(seen) == 1:
                (i, a), = seen
                e = expected[i][0]
                mismatch = float(np.hypot(sets[a].col_c - e[0], sets[a].row_c - e[1]))
            key = (-len(seen), mismatch)
            if best_key is None or key < best_key:
                best, best_key = combo, key
        if best is None:
            return None
        return tuple(sets[j] if j is not None else None for j in best)
