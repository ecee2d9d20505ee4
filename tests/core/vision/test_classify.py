"""Colour classification: LUT training/apply/persist, HSV fallback, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from core.vision.classify import ColourLUT, HsvThreshold, check_image, load_classifier

ORANGE = (20, 110, 240)
GREY = (120, 120, 120)
BLUE = (200, 80, 30)


def _pixels(colour, n, rng, sigma=6):
    return np.clip(np.array(colour) + rng.normal(0, sigma, (n, 3)), 0, 255).astype(np.uint8)


@pytest.fixture
def lut() -> ColourLUT:
    rng = np.random.default_rng(0)
    bg = np.concatenate([_pixels(GREY, 3000, rng), _pixels(BLUE, 3000, rng)])
    return ColourLUT.train_from_pixels(_pixels(ORANGE, 2000, rng), bg)


def test_lut_separates_trained_colours(lut):
    img = np.zeros((4, 6, 3), np.uint8)
    img[:2] = ORANGE
    img[2:, :3] = GREY
    img[2:, 3:] = BLUE
    m = lut.classify(img)
    assert m.dtype == np.uint8 and m.shape == (4, 6)
    assert (m[:2] == 255).all() and (m[2:] == 0).all()


def test_unseen_colour_is_background(lut):
    img = np.full((2, 2, 3), (0, 255, 0), np.uint8)  # pure green: never labelled
    assert (lut.classify(img) == 0).all()


def test_lut_matches_per_pixel_lookup(lut):
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
    m = lut.classify(img)
    q = img.astype(int) >> lut.shift
    idx = (q[..., 0] << 10) | (q[..., 1] << 5) | q[..., 2]
    assert np.array_equal(m, lut.lut[idx])


def test_six_bit_table_indexes_without_overflow():
    rng = np.random.default_rng(2)
    lut6 = ColourLUT.train_from_pixels(_pixels((250, 250, 250), 500, rng),
                                       _pixels(GREY, 500, rng), bits=6)
    img = np.full((2, 2, 3), 250, np.uint8)
    assert (lut6.classify(img) == 255).all()


def test_train_from_images_and_masks():
    img = np.full((40, 40, 3), GREY, np.uint8)
    img[10:20, 10:20] = ORANGE
    mask = np.zeros((40, 40), np.uint8)
    mask[10:20, 10:20] = 255
    lut = ColourLUT.train_from_images([img], [mask])
    out = lut.classify(img)
    assert out[15, 15] == 255 and out[30, 30] == 0
    with pytest.raises(ValueError, match="mask 0 has shape"):
        ColourLUT.train_from_images([img], [mask[:10]])


def test_save_load_roundtrip_atomic(tmp_path, lut):
    p = lut.save(tmp_path / "sub" / "lut.npz")
    back = load_classifier(p)
    assert np.array_equal(back.lut, lut.lut) and back.bits == lut.bits
    assert back.meta["n_ball"] == 2000
    assert [f.name for f in p.parent.iterdir()] == ["lut.npz"]  # no temp file left


def test_load_refuses_garbage(tmp_path):
    p = tmp_path / "bad.npz"
    p.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a colour classifier"):
        load_classifier(p)
    with pytest.raises(ValueError, match="no such classifier"):
        load_classifier(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a colour classifier"):
        load_classifier(tmp_path / "other.npz")
    # a name longer than the file system takes: an OSError from is_file() before
    with pytest.raises(ValueError, match=r"cannot be a classifier file \(File name too long"):
        load_classifier(tmp_path / ("a" * 300))


def test_load_names_every_kind_of_broken_table(tmp_path, lut):
    """Corruption of any kind is a ValueError naming the file (not a zipfile / EOF /
    tokenizer traceback), and a table that can never see the ball is refused."""
    import json as _json

    good = lut.save(tmp_path / "good.npz")
    raw = good.read_bytes()
    cases = {"truncated.npz": raw[: len(raw) // 2], "empty.npz": b""}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
    meta = _json.dumps(lut.meta)
    np.savez(tmp_path / "meta_list.npz", lut=lut.lut, bits=np.int64(lut.bits),
             meta=np.array("[1, 2]"))
    np.savez(tmp_path / "bits_arr.npz", lut=lut.lut, bits=np.array([6, 6]),
             meta=np.array(meta))
    np.savez(tmp_path / "allzero.npz", lut=np.zeros_like(lut.lut), bits=np.int64(lut.bits),
             meta=np.array(meta))
    np.save(tmp_path / "plain.npy", lut.lut)
    want = {"truncated.npz": "not a colour classifier", "empty.npz": "not a colour classifier",
            "meta_list.npz": "format 'list'", "bits_arr.npz": "'bits' must be one integer",
            "allzero.npz": "no ball colour", "plain.npy": "not an .npz archive"}
    for name, why in want.items():
        with pytest.raises(ValueError, match=why) as err:
            load_classifier(tmp_path / name)
        assert name in str(err.value)


def test_training_input_validated():
    good = np.zeros((20, 3), np.uint8)
    for kw, why in (({"bits": 9}, "3..7"), ({"bits": 2}, "3..7"),
                    ({"smooth_bins": -1.0}, "smoothing"), ({"threshold": -1.0}, "threshold"),
                    ({"threshold": float("nan")}, "threshold")):
        with pytest.raises(ValueError, match=why):
            ColourLUT.train_from_pixels(good, good + 100, **kw)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        ColourLUT.train_from_pixels(np.zeros((20, 2)), good)
    with pytest.raises(ValueError, match="at least 10 ball"):
        ColourLUT.train_from_pixels(good[:3], good)
    with pytest.raises(ValueError, match=r"0\.\.255"):
        ColourLUT.train_from_pixels(np.full((20, 3), 300), good)
    with pytest.raises(ValueError, match="NaN"):
        ColourLUT.train_from_pixels(np.full((20, 3), np.nan), good)


def test_hsv_threshold_fallback():
    hsv = HsvThreshold((3, 110, 70), (24, 255, 255))
    img = np.zeros((2, 2, 3), np.uint8)
    img[0] = ORANGE
    img[1] = GREY
    m = hsv.classify(img)
    assert (m[0] == 255).all() and (m[1] == 0).all()
    with pytest.raises(ValueError, match="lo <= hi"):
        HsvThreshold((30, 0, 0), (10, 255, 255))


def test_check_image_refuses_wrong_input():
    with pytest.raises(ValueError, match="uint8"):
        check_image(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match="HxWx3"):
        check_image(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="numpy array"):
        check_image([[1, 2, 3]])


def test_coarsened_table_is_a_liberal_superset():
    rng = np.random.default_rng(3)
    fine = ColourLUT.train_from_pixels(_pixels(ORANGE, 800, rng), _pixels(GREY, 800, rng),
                                       bits=6)
    coarse = fine.coarsened(5)
    img = rng.integers(0, 256, (60, 60, 3), dtype=np.uint8)
    img[:20] = ORANGE
    f, c = fine.classify(img) > 0, coarse.classify(img) > 0
    assert coarse.bits == 5 and f.any() and (c | ~f).all()  # fine ball => coarse ball
    with pytest.raises(ValueError, match="coarsen"):
        fine.coarsened(7)


def test_module_level_training_helpers():
    from core.vision.classify import train_from_image, train_from_pixels

    rng = np.random.default_rng(4)
    # a handful of clicked pixels is enough for clearly different colours
    lut = train_from_pixels(_pixels(ORANGE, 15, rng), _pixels(GREY, 25, rng))
    assert lut.classify(np.full((1, 1, 3), ORANGE, np.uint8))[0, 0] == 255
    img = np.full((30, 30, 3), GREY, np.uint8)
    img[5:15, 5:15] = ORANGE
    m = np.zeros((30, 30), np.uint8)
    m[5:15, 5:15] = 1
    assert train_from_image(img, m).classify(img)[10, 10] == 255


def test_screened_lookup_equals_the_plain_table_lookup():
    # the inRange screen around the ball bins' box may never change an answer
    rng = np.random.default_rng(4)
    ball = rng.integers((0, 60, 150), (60, 140, 256), (2000, 3)).astype(np.uint8)
    bg = rng.integers(0, 256, (20000, 3)).astype(np.uint8)
    lut = ColourLUT.train_from_pixels(ball, bg, bits=5)
    img = rng.integers(0, 256, (120, 160, 3)).astype(np.uint8)
    img[40:60, 40:80] = ball[:800].reshape(20, 40, 3)
    for view in (img, img[10:90, 30:130], img[::2, ::2]):
        m = lut.classify(view)
        assert m.shape == view.shape[:2] and m.dtype == np.uint8
        assert (m == lut._lookup(view)).all()
    assert lut.classify(img)[40:60, 40:80].mean() > 200
    empty = ColourLUT(np.zeros(1 << 15, np.uint8), 5)
    assert not empty.classify(img).any()


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def test_colour_direction_ignores_shading_and_a_minority_of_edge_pixels():
    from core.vision.classify import colour_direction

    rng = np.random.default_rng(3)
    shade = rng.uniform(0.62, 1.0, (500, 1))
    pure = np.clip(shade * np.array(ORANGE) + rng.normal(0, 3, (500, 3)), 0, 255)
    a = rng.uniform(0.5, 0.9, (100, 1))  # edge pixels mixed with the grey background
    edge = a * np.array(ORANGE) + (1 - a) * np.array(GREY)
    d = colour_direction(np.concatenate([pure, edge]))
    assert np.degrees(np.arccos(min(1.0, float(d @ _unit(ORANGE))))) < 0.5
    # the plain mean is turned toward the background by those edge pixels
    m = _unit(np.concatenate([pure, edge]).mean(axis=0))
    assert np.degrees(np.arccos(min(1.0, float(m @ _unit(ORANGE))))) > 1.0
    with pytest.raises(ValueError, match="at least 10 ball pixels"):
        colour_direction(np.zeros((50, 3)))


def test_trained_table_keeps_the_ball_colour_direction(tmp_path, lut):
    assert lut.ball_colour_dir is not None
    assert float(lut.ball_colour_dir @ _unit(ORANGE)) > 0.9999
    back = load_classifier(lut.save(tmp_path / "lut.npz"))
    assert np.allclose(back.ball_colour_dir, lut.ball_colour_dir)
    # a table without it (trained before) loads, with no direction
    old = ColourLUT(lut.lut, lut.bits, {k: v for k, v in lut.meta.items()
                                        if k != "ball_colour_dir"})
    assert load_classifier(old.save(tmp_path / "old.npz")).ball_colour_dir is None


@pytest.mark.parametrize("bad", [[1, 2], [0, 0, 0], ["a", 1, 2], [1, float("nan"), 2]])
def test_a_malformed_ball_colour_direction_is_refused_naming_the_file(tmp_path, lut, bad):
    p = tmp_path / "bad_dir.npz"
    np.savez(p, lut=(lut.lut > 0).astype(np.uint8), bits=np.int64(lut.bits),
             meta=np.array(json.dumps({**lut.meta, "ball_colour_dir": bad})))
    with pytest.raises(ValueError, match=r"bad_dir\.npz: ball_colour_dir"):
        load_classifier(p)


def test_a_table_of_dark_ball_pixels_trains_without_a_colour_direction():
    rng = np.random.default_rng(1)
    dark = _pixels((5, 12, 25), 200, rng, sigma=2)  # |c| < 40: no colour to measure
    lut = ColourLUT.train_from_pixels(dark, _pixels(GREY, 500, rng))
    assert lut.ball_colour_dir is None and "ball_colour_dir" not in lut.meta
