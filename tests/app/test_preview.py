"""app/preview.py: the shared-memory frame ring and the MJPEG encoder."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.preview import WRITING, FrameRing, MjpegEncoder, mjpeg_part


@pytest.fixture
def ring():
    r = FrameRing.create(48, 64, n_slots=3)
    yield r
    r.close()


def frame(v: int, h=48, w=64):
    return np.full((h, w, 3), v, np.uint8)


def test_empty_ring_reads_none(ring):
    assert ring.read_latest() is None


def test_newest_frame_wins(ring):
    for v in range(10):
        seq = ring.write(frame(v), t_s=v)
    got = ring.read_latest()
    assert got[0] == seq == 9 and got[1] == 9.0 and int(got[2][0, 0, 0]) == 9


def test_a_raw_frame_is_read_only_as_the_newest_and_not_before_its_time(ring):
    ring.write(frame(1), t_s=1.0)
    assert ring.read_raw(0.0) is None  # an overlaid preview frame is not a snapshot
    ring.write(frame(2), t_s=2.0, raw=True)
    got = ring.read_raw(1.5)
    assert got is not None and got[1] == 2.0 and int(got[2][0, 0, 0]) == 2
    assert ring.read_raw(2.5) is None  # older than the request
    ring.write(frame(3), t_s=3.0)
    assert ring.read_raw(1.5) is None  # no longer the newest
    assert int(ring.read_latest()[2][0, 0, 0]) == 3


def test_attach_by_name_sees_the_writers_frames(ring):
    other = FrameRing.attach(ring.name)
    try:
        other.write(frame(77))
        assert int(ring.read_latest()[2][5, 5, 1]) == 77
    finally:
        other.close()
    assert ring.read_latest() is not None  # closing the attached view keeps the block


def test_large_frames_are_downscaled_and_bad_ones_refused(ring):
    ring.write(frame(5, 96, 128))
    assert ring.read_latest()[2].shape == (48, 64, 3)
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        ring.write(np.zeros((48, 64), np.uint8))


def test_torn_slot_is_not_returned(ring):
    ring.write(frame(1))
    seq = ring.write(frame(2))
    ring._slot_hdr(seq % ring.n_slots)["seq"] = WRITING  # the writer "in the middle" of it
    assert ring.read_latest() is None  # never a half-written frame


def test_attach_refuses_foreign_memory():
    from multiprocessing import shared_memory

    shm = shared_memory.SharedMemory(create=True, size=4096)
    try:
        with pytest.raises(ValueError, match="not a pongbot frame ring"):
            FrameRing.attach(shm.name)
    finally:
        shm.close()
        shm.unlink()


def test_mjpeg_encodes_once_per_new_frame(ring):
    enc = MjpegEncoder(ring)
    assert enc.latest() is None
    ring.write(frame(100))
    s1, j1 = enc.latest()
    s2, j2 = enc.latest()
    assert (s1, j1) == (s2, j2) and enc.encoded == 1
    img = cv2.imdecode(np.frombuffer(j1, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (48, 64, 3) and abs(int(img[10, 10, 0]) - 100) < 5
    ring.write(frame(50))
    assert enc.latest()[0] == s1 + 1 and enc.encoded == 2
    part = mjpeg_part(j1)
    assert part.startswith(b"--frame\r\nContent-Type: image/jpeg\r\n")
    assert f"Content-Length: {len(j1)}".encode() in part
