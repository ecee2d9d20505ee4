"""``pongbot train-colour``: train the colour look-up table (seed: supervised segmentation
of RGB values) from labelled images, or from simulator renders.

    pongbot train-colour IMG1.png IMG2.png --ball-mask M1.png M2.png --out lut.npz
    pongbot train-colour --from-sim 200 --out data/colour_lut_sim.npz
    pongbot train-colour --from-sim 300 --seed 3 --table OLD.npz --out NEW.npz

``--table OLD.npz`` keeps OLD's table and measures only the ball's colour direction (the
coverage area's unmixing colour, ``core.vision.classify.colour_direction``) on the
labelled pixels: on the fully covered ones for renders, on each hand mask's interior.

Masks: greyscale/colour PNGs of the image's size, white (non-zero) = ball. Hand-drawn
masks leave a 2-pixel band around each ball out of training (``--keep-edges`` keeps it).

``--from-sim N`` renders N frames (launcher shots, varied lens positions, rooms, noise,
blur, flicker; distractors off, since an orange look-alike has the ball's colour and must
be rejected by the tracer, not by the colour) and labels each pixel with the renderer's
truth: ball where the ball covers at least half of the pixel (``ball_truth_mask``). That
is the operator's labelling done exactly, so the LUT learns where half-covered edge
pixels fall; the decision threshold is then calibrated so that the ball's pixel count is
unbiased on those images (``calibrate_threshold``).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import cv2
import numpy as np

from app.arg_types import seed
from core.config import RigConfig, load_config
from core.vision.classify import ColourLUT, colour_direction_meta, load_classifier


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("images", nargs="*", help="training images (BGR/RGB files OpenCV reads)")
    p.add_argument("--ball-mask", nargs="*", default=[], dest="masks",
                   help="one mask per image, white = ball")
    p.add_argument("--from-sim", type=int, default=0, metavar="N",
                   help="also train on N simulator renders labelled by the renderer")
    p.add_argument("--out", required=True, help="output .npz (written atomically)")
    p.add_argument("--bits", type=int, default=5, choices=range(3, 8), metavar="{3..7}",
                   help="bits per channel (default 5: 32^3)")
    p.add_argument("--smooth", type=float, default=0.7, help="histogram smoothing, bins")
    p.add_argument("--threshold", type=float, default=None,
                   help="likelihood-ratio factor (default: calibrated so the ball's pixel "
                        "count is unbiased on the training images)")
    p.add_argument("--keep-edges", action="store_true", help="train on mask edge pixels too")
    p.add_argument("--seed", type=seed, default=0, help="simulator seed")
    p.add_argument("--table", default=None, metavar="LUT.npz",
                   help="keep this trained table; measure only the ball's colour direction")


def ball_truth_mask(cfg: RigConfig, ball_rel_m: np.ndarray, vel_rel_mps: np.ndarray | None,
                    rays: np.ndarray, min_cover: float = 0.5) -> np.ndarray:
    """uint8 mask, 255 where the ball covers at least ``min_cover`` of the pixel (its centre
    ray inside the ball's tangent cone, averaged over the exposure like the renderer's
    motion blur; 1.0: covered all the exposure). ``rays``: (H, W, 3) unit pixel rays
    (``core.sim.camera.pixel_rays``); uses the simulator's truth (camera, exposure): this is
    the renderer's labelling."""
    r = cfg.ball.radius_m
    centres = [np.asarray(ball_rel_m, dtype=np.float64)]
    if cfg.sim.camera.motion_blur and vel_rel_mps is not None and cfg.sim.camera.exposure_s > 0:
        travel = np.asarray(vel_rel_mps, dtype=np.float64) * cfg.sim.camera.exposure_s
        depth = max(float(centres[0][1]), r)
        blur_px = float(np.linalg.norm(travel)) / depth * cfg.camera.image_distance_px
        n = int(min(12, max(1, math.ceil(blur_px / 1.5))))
        if n > 1:
            centres = [centres[0] + travel * (i / (n - 1) - 0.5) for i in range(n)]
    cover = np.zeros(rays.shape[:2], np.float32)
    for c in centres:
        dist = float(np.linalg.norm(c))
        if dist <= r:
            continue
        # inside the tangent cone: angle(ray, c) <= asin(r / |c|)
        cos_edge = math.sqrt(1.0 - (r / dist) ** 2)
        cover += ((rays @ (c / dist)) >= cos_edge).astype(np.float32)
    return np.where(cover / len(centres) >= min_cover, 255, 0).astype(np.uint8)


def sim_training_set(cfg: RigConfig, n: int, seed: int = 0
                     ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """``n`` rendered frames with their ball masks (see the module docstring) and the masks
    of the pixels the ball covers all the exposure (its own colour, shaded)."""
    from core.sim.camera import CameraRenderer, pixel_rays
    from core.sim.launcher import Launcher

    c = cfg.model_copy(deep=True)
    c.sim.camera.distractor_rate = 0.0
    c.sim.camera.occlusion_rate = 0.0
    rng = np.random.default_rng(seed)
    launcher = Launcher(c, seed + 17)
    shots = launcher.shots(max(4, n // 8))
    images, masks, pures = [], [], []
    ws = c.workspace
    home = np.array(c.calibration.lens_offset_m)
    renderer = None
    cols, rows = np.meshgrid(np.arange(c.camera.width_px), np.arange(c.camera.height_px))
    rays = pixel_rays(cols, rows, c.camera).astype(np.float32)
    tries = 0
    while len(images) < n and tries < 20 * n:
        if renderer is None or tries % 40 == 0:
            renderer = CameraRenderer(c, seed=int(rng.integers(1 << 30)))
        tries += 1
        traj = launcher.trajectory(shots[int(rng.integers(len(shots)))])
        t = float(rng.uniform(traj.t_s[0], traj.t_s[-1]))
        st = traj.state_at(t)
        lens = home + np.array([rng.uniform(ws.x_min_m, ws.x_max_m) * 0.5, 0.0,
                                rng.uniform(ws.z_min_m, ws.z_max_m) * 0.5])
        if st.pos_m[1] - lens[1] < 0.25:
            continue
        img, truth = renderer.render(st.pos_m, lens, t, st.vel_mps)
        if not truth.visible or truth.area_px < 20:
            continue
        m = ball_truth_mask(c, st.pos_m - lens, st.vel_mps, rays)
        if not m.any():
            continue
        images.append(img)
        masks.append(m)
        # covered all the exposure, one pixel in from that edge (a pixel whose centre is
        # just inside is still partly background)
        pures.append(cv2.erode(ball_truth_mask(c, st.pos_m - lens, st.vel_mps, rays,
                                               min_cover=1.0), np.ones((3, 3), np.uint8)))
    if len(images) < n:
        raise ValueError(f"only {len(images)} of {n} renders showed the ball")
    return images, masks, pures


def train_from_sim(cfg: RigConfig, n: int, seed: int = 0, bits: int = 5,
                   smooth_bins: float = 0.7, threshold: float | None = None) -> ColourLUT:
    """A LUT trained on ``n`` simulator renders labelled by coverage (empirical prior).
    ``threshold`` None: calibrated with ``calibrate_threshold`` on the same renders."""
    images, masks, pures = sim_training_set(cfg, n, seed)
    return train_lut(images, masks, seed, bits, smooth_bins, threshold,
                     f"simulator renders (n={n}, seed={seed}), coverage >= 0.5",
                     colour_masks=pures)


def train_lut(images: list[np.ndarray], masks: list[np.ndarray], seed: int, bits: int,
              smooth_bins: float, threshold: float | None, source: str,
              edge_band_px: int = 0, colour_masks: list[np.ndarray] | None = None
              ) -> ColourLUT:
    """The LUT of the labelled images; the ball's colour direction is measured on the
    pixels of ``colour_masks`` (fully covered ball pixels), by default on each mask's
    interior (COLOUR_ERODE_PX inside its edge)."""
    ball, bg = _pixels_near_balls(images, masks, seed, edge_band_px=edge_band_px)
    if colour_masks is None:
        colour_masks = [interior(m) for m in masks]
    colour = masked_pixels(images, colour_masks)

    def fit(th: float) -> ColourLUT:
        return ColourLUT.train_from_pixels(
            ball, bg, bits=bits, smooth_bins=smooth_bins, threshold=th, prior_ball=None,
            meta={"source": source}, colour_bgr=colour)

    if threshold is None:
        threshold, ratio = calibrate_threshold(fit, images, masks)
        lut = fit(threshold)
        lut.meta["calibrated_area_ratio"] = ratio
        return lut
    return fit(threshold)


def masked_pixels(images: list[np.ndarray], masks: list[np.ndarray]) -> np.ndarray:
    """(N, 3) BGR pixels of every image where its mask is non-zero."""
    return np.concatenate([img[m > 0] for img, m in zip(images, masks, strict=True)])


#: a hand-drawn mask's pixels this far inside its edge are taken as the ball's own colour
COLOUR_ERODE_PX = 2


def interior(mask: np.ndarray) -> np.ndarray:
    """The pixels of a ball mask at least COLOUR_ERODE_PX inside its edge (uint8 mask)."""
    k = np.ones((2 * COLOUR_ERODE_PX + 1,) * 2, np.uint8)
    return cv2.erode(np.where(mask > 0, 255, 0).astype(np.uint8), k)


#: likelihood-ratio factors tried by ``calibrate_threshold``
THRESHOLDS = (0.15, 0.25, 0.35, 0.5, 0.7, 1.0, 1.4)


def calibrate_threshold(fit, images: list[np.ndarray], masks: list[np.ndarray]
                        ) -> tuple[float, float]:
    """The decision threshold whose ball pixel count is unbiased on the labelled images:
    for each candidate, the median over images of (classified pixels inside the dilated
    mask) / (mask pixels); the one closest to 1 wins. Returns (threshold, that ratio)."""
    k = np.ones((7, 7), np.uint8)
    best = (1.0, math.inf, math.nan)
    for th in THRESHOLDS:
        lut = fit(th)
        ratios = []
        for img, m in zip(images, masks, strict=True):
            n_true = int((m > 0).sum())
            if n_true < 30:
                continue
            near = cv2.dilate(m, k) > 0
            ratios.append(float((lut.classify(img)[near] > 0).sum()) / n_true)
        if not ratios:
            continue
        r = float(np.median(ratios))
        if abs(r - 1) < best[1]:
            best = (th, abs(r - 1), r)
    return best[0], best[2]


def _pixels_near_balls(images: list[np.ndarray], masks: list[np.ndarray], seed: int,
                       far_per_image: int = 20_000, edge_band_px: int = 0
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Ball pixels; background: every pixel within 10 px of a ball (where the decision
    boundary is learned) plus a random sample of the rest of the frame. ``edge_band_px``
    > 0 leaves that band on both sides of the mask edge out (unsure hand labels)."""
    rng = np.random.default_rng(seed)
    balls, bgs = [], []
    k = np.ones((21, 21), np.uint8)
    for i, (img, m) in enumerate(zip(images, masks, strict=True)):
        if m.shape != img.shape[:2]:
            raise ValueError(f"mask {i} is {m.shape[1]}x{m.shape[0]}, its image "
                             f"{img.shape[1]}x{img.shape[0]}")
        m = np.where(m > 0, 255, 0).astype(np.uint8)
        on = m > 0
        excl = on
        if edge_band_px > 0:
            kb = np.ones((2 * edge_band_px + 1,) * 2, np.uint8)
            on = cv2.erode(m, kb) > 0
            excl = cv2.dilate(m, kb) > 0
        near = (cv2.dilate(m, k) > 0) & ~excl
        far = np.flatnonzero(~((cv2.dilate(m, k) > 0) | excl))
        pick = rng.choice(far, min(far_per_image, len(far)), replace=False)
        balls.append(img[on])
        bgs.append(img[near])
        bgs.append(img.reshape(-1, 3)[pick])
    return np.concatenate(balls), np.concatenate(bgs)


def _read(path: str, flags: int) -> np.ndarray:
    img = cv2.imread(path, flags)
    if img is None:
        raise ValueError(f"{path}: cannot read the image")
    return img


def run(args: argparse.Namespace) -> int:
    from core.io.atomic import check_writable

    cfg = load_config(args.config)
    check_writable(args.out, "--out")
    if args.images and len(args.images) != len(args.masks):
        raise ValueError(f"{len(args.images)} images but {len(args.masks)} --ball-mask files")
    if not args.images and args.from_sim <= 0:
        raise ValueError("nothing to train on: give IMAGES with --ball-mask, or --from-sim N")
    images: list[np.ndarray] = []
    masks: list[np.ndarray] = []
    colour: list[np.ndarray] = []
    if args.images:
        images += [_read(p, cv2.IMREAD_COLOR) for p in args.images]
        masks += [np.where(_read(p, cv2.IMREAD_GRAYSCALE) > 0, 255, 0).astype(np.uint8)
                  for p in args.masks]
    colour += [interior(m) for m in masks]
    if args.from_sim > 0:
        im, ma, pu = sim_training_set(cfg, args.from_sim, args.seed)
        images += im
        masks += ma
        colour += pu
    if args.table:
        old = load_classifier(args.table)
        pixels = masked_pixels(images, colour)
        d = colour_direction_meta(pixels)
        source = (f"train-colour --table: {len(args.images)} images, {args.from_sim} "
                  f"renders, {len(pixels)} pixels")
        lut = ColourLUT(old.lut, old.bits,
                        {**old.meta, "ball_colour_dir": d, "ball_colour_source": source})
        out = lut.save(Path(args.out))
        print(f"wrote {out}: the table of {args.table} with the ball's colour direction "
              f"(B, G, R) = ({d[0]:.4f}, {d[1]:.4f}, {d[2]:.4f}) from {len(pixels)} pixels")
        return 0
    band = 2 if (args.images and not args.keep_edges and not args.from_sim) else 0
    lut = train_lut(images, masks, args.seed, args.bits, args.smooth, args.threshold,
                    f"train-colour: {len(args.images)} images, {args.from_sim} renders",
                    edge_band_px=band, colour_masks=colour)
    out = lut.save(Path(args.out))
    print(f"wrote {out}: {lut.meta['ball_bins']} ball bins of {len(lut.lut)} "
          f"({lut.meta['n_ball']} ball / {lut.meta['n_background']} background pixels)")
    return 0
