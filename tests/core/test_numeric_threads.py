"""``core.numeric_threads``: the numeric libraries' thread pools, limited and restored."""

from __future__ import annotations

import cv2
import scipy.linalg  # noqa: F401  (loads scipy's own OpenBLAS)

from core.numeric_threads import one_core, one_thread, openblas_libs


def _counts() -> list[int]:
    return [get() for get, _ in openblas_libs()]


def test_every_loaded_openblas_is_found():
    """numpy's and scipy's wheels each bring a copy (OpenCV's a third)."""
    assert len(openblas_libs()) >= 2


def test_one_thread_sets_one_and_restores_what_was_there():
    libs = openblas_libs()
    prev = _counts()
    try:
        for _, put in libs:
            put(2)  # as on a 2-core machine, whatever an earlier test left
        restore = one_thread()
        assert _counts() == [1] * len(libs)
        restore()
        assert _counts() == [2] * len(libs)
    finally:
        for (_, put), n in zip(libs, prev, strict=True):
            put(n)


def test_one_thread_leaves_opencv_unless_asked():
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(2)
        restore = one_thread()
        assert cv2.getNumThreads() == 2
        restore()
        restore = one_thread(opencv=True)
        assert cv2.getNumThreads() == 1
        restore()
        assert cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(before)


def test_one_core_sets_one_thread_and_restores():
    before = cv2.getNumThreads()
    counts = _counts()
    with one_core():
        assert cv2.getNumThreads() == 1
        assert all(n == 1 for n in _counts())
    assert cv2.getNumThreads() == before
    assert _counts() == counts
