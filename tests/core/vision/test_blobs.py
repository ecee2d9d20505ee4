"""8-connected blobs with known moments."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.vision.blobs import find_blobs


def test_square_has_known_moments():
    m = np.zeros((50, 60), np.uint8)
    m[10:20, 30:35] = 255  # rows 10..19, cols 30..34
    (b,) = find_blobs(m)
    assert b.m00 == 50
    assert b.col_c == pytest.approx(32.0) and b.row_c == pytest.approx(14.5)
    assert (b.col_min, b.col_max, b.row_min, b.row_max) == (30, 34, 10, 19)
    assert b.w_bb_px == 4 and b.h_bb_px == 9  # seed eqs. 3-4: |Umax - Umin|


def test_diagonal_pixels_are_one_8_connected_set():
    m = np.zeros((10, 10), np.uint8)
    for i in range(5):
        m[i, i] = 1
    assert len(find_blobs(m)) == 1


def test_offset_and_largest_first():
    m = np.zeros((20, 20), np.uint8)
    m[0:2, 0:2] = 1
    m[10:15, 10:15] = 1
    bs = find_blobs(m, offset=(100, 200))
    assert [b.m00 for b in bs] == [25, 4]
    assert bs[0].col_c == pytest.approx(112) and bs[0].row_c == pytest.approx(212)


def test_decimated_mask_maps_back_to_image_pixels():
    img = np.zeros((40, 40), np.uint8)
    img[10:20, 6:16] = 1  # 10x10 square, centre (10.5, 14.5) col/row
    (b,) = find_blobs(np.ascontiguousarray(img[::2, ::2]), step=2)
    assert b.m00 == 100
    assert b.col_c == pytest.approx(10.5) and b.row_c == pytest.approx(14.5)
    assert (b.col_min, b.col_max) == (6, 15)


def test_empty_and_bad_masks():
    assert find_blobs(np.zeros((5, 5), np.uint8)) == []
    with pytest.raises(ValueError, match="2-D uint8"):
        find_blobs(np.zeros((5, 5), np.float64))


def test_border_touch():
    m = np.zeros((10, 10), np.uint8)
    m[0:3, 4:6] = 1
    (b,) = find_blobs(m)
    assert b.touches_border(10, 10)


def test_coarse_boxes_extent_and_pick_estimate():
    from core.vision.blobs import coarse_boxes

    m = np.zeros((60, 80), np.uint8)
    cv2.circle(m, (30, 30), 6, 255, -1)  # a disc: 113 pixels
    m[5:8, 5:20] = 255  # a 3 x 15 bar: 45 pixels
    m[50, 50] = 255  # a speck
    boxes = coarse_boxes(m, offset=(100, 200), step=2, min_pixels=2)
    assert len(boxes) == 2  # the speck is under min_pixels
    disc, bar = boxes  # largest first
    assert disc.m00_est == pytest.approx(4 * 113, rel=0.02)  # step^2 x pixel count
    assert bar.m00_est == pytest.approx(4 * 45, rel=0.02)
    assert (disc.col_min, disc.col_max) == (100 + 2 * 24, 100 + 2 * 37 - 1)
    assert (bar.row_min, bar.row_max) == (200 + 10, 200 + 2 * 8 - 1)
    small = coarse_boxes(m, max_pixels=100)  # mask pixels: the disc (113) is refused
    assert [b.m00_est for b in small] == [pytest.approx(45, rel=0.02), 1.0]
    assert coarse_boxes(np.zeros((5, 5), np.uint8)) == []
    with pytest.raises(ValueError):
        coarse_boxes(np.zeros((5, 5), np.float64))
