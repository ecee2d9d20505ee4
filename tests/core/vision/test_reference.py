"""Marker-coloured solid discs in an image (core.vision.reference)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.vision.reference import MarkerSets

MAGENTA = (200, 0, 220)


def _image(*discs, bg=(160, 170, 175)):
    img = np.empty((480, 640, 3), np.uint8)
    img[:] = bg
    for (col, row, rad) in discs:
        cv2.circle(img, (round(col * 16), round(row * 16)), round(rad * 16), MAGENTA, -1,
                   cv2.LINE_AA, 4)
    return img


@pytest.fixture
def sets(rig):
    return MarkerSets(rig.reference)


def test_two_discs_are_found_at_their_centres(sets):
    found = sets.find(_image((200.3, 300.6, 15), (400.0, 150.2, 12)), 100, 3000)
    assert len(found) == 2
    (a, b) = found  # largest first
    assert abs(a.col_c - 200.3) < 0.2 and abs(a.row_c - 300.6) < 0.2
    assert abs(b.col_c - 400.0) < 0.2 and abs(b.row_c - 150.2) < 0.2
    assert a.m00 == pytest.approx(np.pi * 15**2, rel=0.1)


def test_cut_bitten_and_wrongly_sized_discs_are_not_sightings(sets):
    img = _image((5, 300, 15), (300, 200, 15), (500, 100, 4), (500, 350, 40))
    # a bite out of the middle disc (a ball in front of the marker)
    cv2.circle(img, (310, 200), 9, (20, 110, 240), -1)
    assert sets.find(img, 100, 3000) == []


def test_the_orange_ball_and_the_scene_are_not_markers(rig, sets):
    from core.sim.camera import CameraRenderer

    img, _ = CameraRenderer(rig, seed=0).render(np.array([0.1, 1.2, 0.3]),
                                                np.array([0.0, 0.0, 0.32]), 0.0)
    assert sets.find(img, 20, 20000) == []


def test_windows_limit_the_search_and_a_window_cut_disc_is_left_out(sets):
    img = _image((200, 300, 15), (400, 150, 12))
    found = sets.find(img, 100, 3000, windows=[(150, 250, 250, 350)])
    assert [round(s.col_c) for s in found] == [200]
    assert sets.find(img, 100, 3000, windows=[(150, 205, 250, 350)]) == []  # cuts the disc
