"""8-connected blobs with known moments."""

from __future__ import annotations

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
