"""The renderer's speed paths give the very same images: the background cache (display-list
keys), the fused flicker, the ball composited in its own region, all blur sub-positions at
once — pinned against the renderer before that work and against the uncached path."""

from __future__ import annotations

import hashlib

import cv2
import numpy as np
import pytest

from core.config import RigConfig
from core.sim.camera import CameraRenderer

#: sha256 of the frames of ``_scenario`` rendered by the renderer before the speed work
#: (commit 582e72e, every drawing call executed per frame), with these OpenCV / numpy
#: versions (their rasteriser and float paths make the bytes). A deliberate change of the
#: picture updates these digests; a speed change must not. Updated twice since: the ball is
#: composited rounded to the nearest level, not truncated (every frame with a ball); the
#: flicker is averaged over the exposure (every frame; with the flicker sampled at the
#: instant again, the frames equal the previous digests, checked when they were updated).
PINNED_WITH = ("5.1.0", "2.4.6")
PINNED = [
    "9bf95f4601e0d60d5e593d795538ea43c11587f64f264df7c929526884dc69f9",
    "b01b3ed8f57de5b201acdb9737cc1fb92c46500f3c16be66fcd1ce15088c6302",
    "4eeb12ef7f72b726baea7cb454e7d210acef273733c9a75616cea22107600dcc",
    "adb419e001f351841d434c575bb0109e2c1d53dcce7289eaff92f305f31d03bc",
    "fc9dad1a9d3aa248a758bdb3d4f7d6904277cfd5ad9594840153b0435ab3c497",
    "4c2f878ecf2d1b7d482041aa8b9e28831f2a5f9d311ef5e0b2b93798bd1b006e",
    "ba2f979585874287c98fe0a85370947e68b2c89d7d44e7ba74e2e18399ccf642",
    "3706dfdc29fd66d9d41870ac3e69d0d5e1ad1ebd4579abc0fa03d073507b64ad",
    "daea37d40acb7cc26b02cb8ec9ba3577b78727ba132d261c7a8d9c879c02c75e",
    "a4d6f2edf84fff0ea7ad50779e5b6bfcad6edee92b696326385215f2f03b89b0",
    "cade68b687ccab18a77e50cc73286a728b02e31bb41775cacfcfd3606c8d67dd",
    "c98da73764873ccd03c3ff331bb549a0e41714e30fd8346d29714c5d590a5064",
    "bd62027695fd90f072b3967751a18965c2f0c9963bc4cdf85a4598a476682318",
    "64c1c17d194d3092e6ee55aa32ed1ed0419ea029c21587fd815f6010342b3385",
    "fba5a72ad85bdf80785c4a4f889b52ef38d5d56826b2e257eb2c70bfb325015d",
    "965a69489363857cdcfef23d24d813a39c4779be434430389b166f6351869dfe",
    "1b3100319d2b483aef8534e9e691c523c164407466692a0728a14c31ef83fb57",
    "f504c43d7188ac37fca3f5fbb1247a5cb9041e9ec74d7fd879f3890dcac06416",
    "13bef48433d6c9d952b25437a3417013cc312e5fbdc531cb168502ea43a1c63c",
    "5e0cf551e87d44ddc890a5ab27668407436c92a7082fb3df36de41e82480fb24",
    "ff40df96b1ef84069733a975c41a005d872d79420b4f8c99fdbaafb59b2148d0",
    "e4f705f09c0b3997f4786fc9e73234c0d3a2f9b2ca3471716f9eace8dd09db5b",
    "0431710c47d419db6f496862c81ff44dc0454fa2ccc86fa18da2a3394d59d10a",
    "62d3860582413493ec3f0271c25b1e36ddf9a0bf6ac109bf2a4a48ec96f8c6d4",
]


def _scenario(rig: RigConfig) -> list[tuple]:
    """render() arguments: a lens parked, settling by micrometres, then moving; a blurred
    ball approaching along a shot, close, at the border and absent; distractors and
    occlusions frequent."""
    fx = rig.sim.camera
    fx.distractor_rate = 1.0
    fx.occlusion_rate = 0.5
    calls = []
    park = np.array([0.0, 0.0, 0.12])
    for i in range(24):
        t = 0.02 * i + (1.0 if i >= 12 else 0.0)   # two distractor windows
        if i < 6:
            lens = park.copy()
        elif i < 12:
            lens = park + np.array([1e-7, 0.0, -2e-7]) * (12 - i)
        else:
            lens = park + np.array([0.004, 0.0, 0.003]) * (i - 11)
        f = (i % 12) / 11.0
        ball = np.array([0.25 - 0.2 * f, 2.8 - 2.4 * f, 0.05 + 0.2 * np.sin(np.pi * f)])
        if i == 11:
            ball = np.array([0.02, 0.18, 0.1])          # close: the coarse grid
        if i == 17:
            ball = np.array([0.27, 0.9, 0.12])          # cut by the right border
        if i == 20:
            ball = None
        vel = np.array([-0.9, -10.0, 0.5]) if i % 5 else None
        lens_vel = np.array([0.2, 0.0, 0.1]) if i >= 12 else np.zeros(3)
        calls.append((ball, lens, t, vel, lens_vel))
    return calls


def _digests(ren: CameraRenderer, calls: list[tuple]) -> list[str]:
    return [hashlib.sha256(ren.render(*c)[0].tobytes()).hexdigest() for c in calls]


def test_frames_equal_the_renderer_before_the_speed_work(rig: RigConfig) -> None:
    if (cv2.__version__, np.__version__) != PINNED_WITH:
        pytest.skip(f"digests recorded with OpenCV/numpy {PINNED_WITH}, this is "
                    f"{cv2.__version__}/{np.__version__} (the cache and flicker tests below "
                    "still compare the fast paths with the plain ones)")
    calls = _scenario(rig)
    ren = CameraRenderer(rig, seed=5)
    assert _digests(ren, calls) == PINNED
    assert ren.background_reuses > 0 and ren.background_draws > 0


def test_background_cache_gives_the_uncached_images_and_truth(rig: RigConfig) -> None:
    calls = _scenario(rig)
    cached, fresh = CameraRenderer(rig, seed=3), CameraRenderer(rig, seed=3)
    fresh.cache_background = False
    for c in calls + calls[::-1]:   # revisits: entries evicted, the same lens again
        a, ta = cached.render(*c)
        b, tb = fresh.render(*c)
        assert np.array_equal(a, b)
        assert ta == tb
    # the parked and the micrometre-settling lens draw one background per distractor
    # window; the moving lens draws one per frame
    assert cached.background_reuses >= 10
    assert fresh.background_reuses == 0


def test_a_moved_lens_draws_a_new_background(rig: RigConfig) -> None:
    ren = CameraRenderer(rig, seed=1)
    lens = np.array([0.0, 0.0, 0.12])
    a, _ = ren.render(None, lens, 0.0)
    b, _ = ren.render(None, lens + np.array([0.01, 0.0, 0.0]), 0.02)
    assert ren.background_draws == 2
    assert float(np.abs(a.astype(int) - b).mean()) > 1.0  # the scene shifted


def test_cached_background_is_not_written_by_a_frame(rig: RigConfig) -> None:
    ren = CameraRenderer(rig, seed=1)
    lens = np.array([0.0, 0.0, 0.12])
    a, _ = ren.render(np.array([0.0, 1.0, 0.1]), lens, 0.0)
    a[:] = 0   # the consumer owns its frame
    b, _ = ren.render(None, lens, 0.0)
    assert b.mean() > 50


@pytest.mark.parametrize("seed", range(3))
def test_fused_flicker_equals_the_table(rig: RigConfig, seed: int) -> None:
    ren = CameraRenderer(rig)
    src = (np.arange(480 * 640 * 3) % 251).astype(np.uint8).reshape(480, 640, 3)
    src.reshape(-1)[:256] = np.arange(256)     # every value
    gains = np.random.default_rng(seed).uniform(0.9, 1.1, 60).tolist()
    gains += [1.03125, 0.96875, 1.0]   # x g = n + 1/2 exactly for some x: the table's case
    # the map is chosen once per gain: repeats and returns to an earlier gain as well
    gains += [1.0, 1.0, gains[0], 1.03125, gains[0], 1.03125]
    for g in gains:
        lut = np.clip(np.arange(256, dtype=np.float32) * np.float32(g) + 0.5, 0,
                      255).astype(np.uint8)
        want = cv2.LUT(src, lut)
        got = np.empty_like(src)
        ren._flicker(src, got, g)
        assert np.array_equal(got, want), g


def _ball_reference(ren: CameraRenderer, c_cam: np.ndarray, travel: np.ndarray,
                    box: tuple[int, int, int, int], step: int, n: int):
    """The coverage/shade loop as it was: one blur sub-position at a time."""
    from core.sim.camera import LIGHT_DIR

    r = ren.cfg.ball.radius_m
    c0, c1, r0, r1 = box
    centres = [c_cam] if n == 1 else [c_cam + travel * (i / (n - 1) - 0.5) for i in range(n)]
    sl = (slice(r0, r1, step), slice(c0, c1, step))
    dx, dy, dz = ren._rx[sl], ren._ry[sl], ren._rz[sl]
    acc_a = np.zeros(dx.shape, np.float32)
    acc_s = np.zeros(dx.shape, np.float32)
    lx, ly, lz = (float(v) for v in LIGHT_DIR)
    dl = dx * np.float32(lx) + dy * np.float32(ly) + dz * np.float32(lz)
    r2 = np.float32(r * r)
    for cc in centres:
        cx, cy, cz = (np.float32(v) for v in cc)
        dn2 = float(cc @ cc)
        tc = dx * cx + dy * cy + dz * cz
        perp2 = np.maximum(np.float32(dn2) - tc * tc, 0)
        edge_m = np.sqrt(max(dn2 - r * r, 1e-12)) * ren._rad_per_px * step
        a = np.clip((r - np.sqrt(perp2)) * np.float32(1.0 / edge_m) + 0.5, 0, 1)
        a[tc <= 0] = 0
        th = tc - np.sqrt(np.maximum(r2 - perp2, 0))
        lam = (th * dl - np.float32(cx * lx + cy * ly + cz * lz)) * np.float32(1.0 / r)
        acc_a += a
        acc_s += a * (0.62 + 0.38 * np.maximum(lam, 0))
    alpha = acc_a / np.float32(len(centres))
    shade = np.where(acc_a > 1e-6, acc_s / np.maximum(acc_a, 1e-6), 0).astype(np.float32)
    return alpha, shade


@pytest.mark.parametrize("ball, vel", [
    ((0.1, 1.5, 0.2), (0.0, -9.0, 1.0)),     # blurred: 8 sub-positions
    ((-0.2, 3.0, 0.0), (1.0, -12.0, 0.0)),
    ((0.05, 0.9, 0.15), None),               # sharp: one
])
def test_blur_sub_positions_at_once_equal_one_at_a_time(rig: RigConfig, ball, vel) -> None:
    from core.sim.camera import RenderTruth

    ren = CameraRenderer(rig, seed=2)
    c_cam = np.asarray(ball) - np.array([0.0, 0.0, 0.12])
    v = None if vel is None else np.asarray(vel, dtype=np.float64)
    layer = ren._ball(c_cam, v, 5, RenderTruth())
    travel = np.zeros(3) if v is None else v * rig.sim.camera.exposure_s
    c0, c1, r0, r1 = layer.box
    tr = RenderTruth()
    ren._ball(c_cam, v, 5, tr)
    n = min(ren.MAX_BLUR_SAMPLES, max(1, int(np.ceil(tr.blur_px / 2.0))))
    alpha, shade = _ball_reference(ren, c_cam, travel, layer.box, 1, n)
    assert (c1 - c0) * (r1 - r0) * n <= ren.PIXEL_SAMPLE_BUDGET   # the full-resolution case
    assert np.array_equal(layer.alpha, alpha)
    assert np.array_equal(layer.shade, shade)
