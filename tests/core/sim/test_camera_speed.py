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
#: picture updates these digests; a speed change must not. Updated once since: the ball is
#: composited rounded to the nearest level, not truncated (every frame with a ball).
PINNED_WITH = ("5.1.0", "2.4.6")
PINNED = [
    "8dfb1bb4e748416909563fe54c7a4813c3f64a87fb3e8a6effaed17b91fee609",
    "37a9983b4e77d47a9e3a8531c52c5616e7ab7727cdb518f0e72a083c690ecab9",
    "ca9365a53d7379c2817c1ad58f19847f52d14a5cd48c92de75e4e85716c52b03",
    "aa41ab1390f43c9729d13f93d44e80936d60ab5c50f3b1386c95113a5336062b",
    "9e020a7f092c11a85709660c95b112e6e4f485b99dad27d956040cadb4b9a0f8",
    "529a71f546792f388a28cf09d3d8517eeb1cb1a3ec337c97a421b46d0408c486",
    "b0e9d32420477531dfd2ebe98ff4e92700534ada6901ef10573493265bed190b",
    "6a032fbaa58b4efee1e19dc3dbdcfa9752451540817af7ce98777482832149fb",
    "06f3b1534065e0ccfa0f200b7be21be7819ce43199e952d3e40817e47f02a830",
    "2fc1be7f7bb6a36e3af1f14132917da3bada4252179599018e52ea8866d75fa5",
    "1fe58c4cd3b2e08440d96fe4a9f375191608717dc410b0975a71f802c7dda224",
    "e4f5aafe83ee5d2b9f76992297bce31ab7633179537efc6c693177faf88e5263",
    "87b4c303779586cdb2d70cad6e72b2be60ce2f40f8b77ea0790af62e3d8a8858",
    "8141256d4b9bee3a6f2f1845a92a4818552238ec8a1873ce7bf5312176b9edd6",
    "a1f94231b9dc3cb70b0ac50f5d2ae16953867fbd0e4686eff48be832e85391f3",
    "9c1bf740a664af72823bbadfe7bb93527b47f38bb817499ecd35aeef655038da",
    "848cddae7da93557e7cac3f6752a56e0e7e48748898e898a0c55d2714fb97815",
    "d7a7e9908e4ef53d2f24044dbfbb9fa51d6af48882622d0e78e3ee38197cc86b",
    "c2401982947eabe10ccb9619a89dadc0577c834d159362b9a5d9e190d4345a10",
    "203915898d9a7de4b6c6ece53de82d6522b56d91799e5a7a55e05e7608659ea5",
    "d07d1c6fab1652b7d0e9b01186ffc89ce1973574104f1be25419af86652556f5",
    "d0b728608651fb46757e041962c7f16b7c1d4df67c41a56b22626e8303dcca8f",
    "08d54e40c46243c4342a665542ad98b9c3ea15269fef9538aa760a0246873bec",
    "879ed79a14f382e1066da3c2780293a49d2a3e676932229fb627023ee19806ca",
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
