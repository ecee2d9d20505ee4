"""``pongbot train-colour``: from image/mask files and from simulator renders."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from app.cli import main
from app.cmd_train_colour import ball_truth_mask, sim_training_set
from core.config import load_config
from core.sim.camera import pixel_rays
from core.vision.classify import load_classifier

ORANGE = (20, 110, 240)


def _scene(tmp_path, i):
    rng = np.random.default_rng(i)
    img = np.clip(rng.normal(100, 20, (120, 160, 3)), 0, 255).astype(np.uint8)
    mask = np.zeros((120, 160), np.uint8)
    cv2.circle(mask, (40 + 20 * i, 60), 15, 255, -1)
    img[mask > 0] = ORANGE
    ip, mp = tmp_path / f"img{i}.png", tmp_path / f"mask{i}.png"
    cv2.imwrite(str(ip), img)
    cv2.imwrite(str(mp), mask)
    return str(ip), str(mp), img


def test_train_from_images_and_masks(tmp_path):
    a, ma, img = _scene(tmp_path, 0)
    b, mb, _ = _scene(tmp_path, 1)
    out = tmp_path / "lut.npz"
    assert main(["train-colour", a, b, "--ball-mask", ma, mb, "--out", str(out)]) == 0
    lut = load_classifier(out)
    m = lut.classify(img)
    assert m[60, 40] == 255 and (m[:, 100:] == 0).mean() > 0.99


def test_bad_arguments_are_clear_errors(tmp_path, capsys):
    a, ma, _ = _scene(tmp_path, 0)
    assert main(["train-colour", a, "--out", str(tmp_path / "x.npz")]) == 1
    assert "1 images but 0 --ball-mask" in capsys.readouterr().err
    assert main(["train-colour", "--out", str(tmp_path / "x.npz")]) == 1
    assert "nothing to train on" in capsys.readouterr().err
    assert main(["train-colour", str(tmp_path / "no.png"), "--ball-mask", ma,
                 "--out", str(tmp_path / "x.npz")]) == 1
    assert "cannot read" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()
    assert main(["train-colour", "--from-sim", "5", "--out", "/proc/x.npz"]) == 1
    assert "--out /proc/x.npz: cannot be written" in capsys.readouterr().err


def test_truth_mask_is_the_ball_disc():
    cfg = load_config()
    cols, rows = np.meshgrid(np.arange(640), np.arange(480))
    rays = pixel_rays(cols, rows, cfg.camera)
    m = ball_truth_mask(cfg, np.array([0.0, 1.0, 0.0]), None, rays)
    r_px = cfg.camera.image_distance_px * 0.02 / math.sqrt(1 - 0.02**2)
    assert (m > 0).sum() == pytest.approx(math.pi * r_px**2, rel=0.03)
    # blur along X widens the mask but keeps it near the same area (coverage >= 1/2)
    mb = ball_truth_mask(cfg, np.array([0.0, 1.0, 0.0]), np.array([5.0, 0, 0]), rays)
    w = np.nonzero(mb.any(axis=0))[0]
    assert np.ptp(w) > np.ptp(np.nonzero(m.any(axis=0))[0])


def test_from_sim_trains_a_lut_that_finds_the_ball(tmp_path):
    out = tmp_path / "sim.npz"
    assert main(["train-colour", "--from-sim", "6", "--out", str(out)]) == 0
    lut = load_classifier(out)
    assert lut.meta["threshold"] > 0 and 0.8 < lut.meta["calibrated_area_ratio"] < 1.2
    imgs, masks, _pure = sim_training_set(load_config(), 2, seed=5)
    for img, m in zip(imgs, masks, strict=True):
        got = lut.classify(img) > 0
        inside = got[m > 0].mean()
        assert inside > 0.8


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    c = float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))
    return math.degrees(math.acos(min(1.0, c)))


def test_table_option_keeps_the_table_and_measures_the_ball_colour(tmp_path):
    a, ma, _ = _scene(tmp_path, 0)
    first = tmp_path / "first.npz"
    assert main(["train-colour", a, "--ball-mask", ma, "--out", str(first)]) == 0
    old = load_classifier(first)
    assert _angle_deg(old.ball_colour_dir, ORANGE) < 0.1  # trained tables carry it
    stripped = tmp_path / "stripped.npz"
    type(old)(old.lut, old.bits, {k: v for k, v in old.meta.items()
                                  if k != "ball_colour_dir"}).save(stripped)
    out = tmp_path / "with_colour.npz"
    assert main(["train-colour", a, "--ball-mask", ma, "--table", str(stripped),
                 "--out", str(out)]) == 0
    new = load_classifier(out)
    assert np.array_equal(new.lut, old.lut) and new.bits == old.bits
    assert _angle_deg(new.ball_colour_dir, ORANGE) < 0.1
    assert main(["train-colour", a, "--ball-mask", ma, "--table", str(tmp_path / "no.npz"),
                 "--out", str(out)]) == 1


def test_from_sim_measures_the_renderers_ball_colour(tmp_path):
    """The renders' fully covered pixels give the colour the renderer draws the ball with
    (read here from the simulator: the product only gets it through training)."""
    from core.sim.camera import BALL_BGR

    out = tmp_path / "sim.npz"
    assert main(["train-colour", "--from-sim", "6", "--out", str(out)]) == 0
    assert _angle_deg(load_classifier(out).ball_colour_dir, BALL_BGR) < 0.15
