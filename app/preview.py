"""Preview frames from the loop process to the web side: a shared-memory ring + MJPEG.

``FrameRing`` is a ``multiprocessing.shared_memory`` block holding ``n_slots`` raw BGR frames
(uint8, at most ``max_h x max_w x 3``). The loop process is the only writer; it never waits
for a reader ("newest frame wins"): frame k goes to slot k mod n, and a reader copies the
newest slot, checking the slot's sequence number before and after the copy (a seqlock) so a
torn frame is detected and retried instead of shown. Encoding to JPEG happens on the reader
side (``MjpegEncoder``), once per new frame, only while somebody is watching - so the loop
pays one memcpy per preview frame, whatever the browsers do.

Layout (little-endian):
    header  (32 bytes): magic u32 | n_slots u32 | max_h u32 | max_w u32 | newest_seq i64 | pad
    slot i  (32 bytes + max_h*max_w*3): seq i64 | h u32 | w u32 | t_s f64 | raw u64 | pixels
            (raw: 1 = the camera's image without overlays, ``write(raw=True)``)
"""

from __future__ import annotations

import contextlib
import threading
import time
from multiprocessing import shared_memory

import cv2
import numpy as np

MAGIC = 0x50425052  # "PBPR"
HEADER = np.dtype([("magic", "<u4"), ("n_slots", "<u4"), ("max_h", "<u4"), ("max_w", "<u4"),
                   ("newest", "<i8"), ("pad", "<u8")])
SLOT = np.dtype([("seq", "<i8"), ("h", "<u4"), ("w", "<u4"), ("t_s", "<f8"), ("raw", "<u8")])
WRITING = -1


class FrameRing:
    """Shared-memory ring of raw BGR frames. ``create`` in the supervisor, ``attach`` in the
    loop process (by ``name``); ``write`` from the loop, ``read_latest`` from the web side."""

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool):
        self._shm = shm
        self._owner = owner
        self._hdr = np.ndarray((1,), HEADER, buffer=shm.buf, offset=0)
        if owner:
            pass
        elif int(self._hdr["magic"][0]) != MAGIC:
            raise ValueError(f"shared memory {shm.name!r} is not a pongbot frame ring")
        self.n_slots = int(self._hdr["n_slots"][0])
        self.max_h = int(self._hdr["max_h"][0])
        self.max_w = int(self._hdr["max_w"][0])
        self._slot_bytes = SLOT.itemsize + self.max_h * self.max_w * 3
        self._count = 0

    @classmethod
    def create(cls, max_h: int, max_w: int, n_slots: int = 3) -> FrameRing:
        if n_slots < 2:
            raise ValueError("n_slots must be at least 2")
        size = HEADER.itemsize + n_slots * (SLOT.itemsize + max_h * max_w * 3)
        shm = shared_memory.SharedMemory(create=True, size=size)
        hdr = np.ndarray((1,), HEADER, buffer=shm.buf, offset=0)
        hdr[0] = (MAGIC, n_slots, max_h, max_w, -1, 0)
        ring = cls(shm, owner=True)
        for i in range(n_slots):
            ring._slot_hdr(i)[0] = (-1, 0, 0, 0.0, 0)
        return ring

    @classmethod
    def attach(cls, name: str) -> FrameRing:
        return cls(shared_memory.SharedMemory(name=name), owner=False)

    @property
    def name(self) -> str:
        return self._shm.name

    def _slot_offset(self, i: int) -> int:
        return HEADER.itemsize + i * self._slot_bytes

    def _slot_hdr(self, i: int) -> np.ndarray:
        return np.ndarray((1,), SLOT, buffer=self._shm.buf, offset=self._slot_offset(i))

    def _slot_pixels(self, i: int) -> np.ndarray:
        off = self._slot_offset(i) + SLOT.itemsize
        return np.ndarray((self.max_h * self.max_w * 3,), np.uint8, buffer=self._shm.buf,
                          offset=off)

    # ------------------------------------------------------------------ writer (loop side)
    def write(self, image: np.ndarray, t_s: float = 0.0, raw: bool = False) -> int:
        """Copy one BGR frame in (downscaled if larger than the ring); returns its seq.
        ``raw``: the camera's image as it came, without the vision overlays (a snapshot for
        calibration, ``read_raw``)."""
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"preview frame must be HxWx3 uint8, got {image.shape} {image.dtype}")
        h, w = image.shape[:2]
        if h > self.max_h or w > self.max_w:
            s = min(self.max_h / h, self.max_w / w)
            image = cv2.resize(image, (max(1, int(w * s)), max(1, int(h * s))))
            h, w = image.shape[:2]
        seq = int(self._hdr["newest"][0]) + 1
        i = seq % self.n_slots
        sh = self._slot_hdr(i)
        sh["seq"] = WRITING
        self._slot_pixels(i)[: h * w * 3] = np.ascontiguousarray(image).reshape(-1)
        sh["h"], sh["w"], sh["t_s"], sh["raw"] = h, w, t_s, int(raw)
        sh["seq"] = seq
        self._hdr["newest"] = seq
        return seq

    # ------------------------------------------------------------------ reader (web side)
    def newest_seq(self) -> int:
        return int(self._hdr["newest"][0])

    def read_latest(self, retries: int = 5) -> tuple[int, float, np.ndarray] | None:
        """(seq, t_s, copy of the newest frame), or None if nothing was written yet."""
        got = self._read_newest(retries)
        return None if got is None else got[:3]

    def read_raw(self, not_before_s: float, retries: int = 5
                 ) -> tuple[int, float, np.ndarray] | None:
        """The newest frame when it is a raw one (``write(raw=True)``) written at or after
        ``not_before_s``, else None."""
        got = self._read_newest(retries)
        if got is None or not got[3] or got[1] < not_before_s:
            return None
        return got[:3]

    def _read_newest(self, retries: int) -> tuple[int, float, np.ndarray, bool] | None:
        """(seq, t_s, copy, raw) of the newest slot, torn copies retried (seqlock)."""
        for _ in range(retries):
            seq = self.newest_seq()
            if seq < 0:
                return None
            i = seq % self.n_slots
            sh = self._slot_hdr(i)
            if int(sh["seq"][0]) != seq:
                continue  # overwritten meanwhile; take the newer one
            h, w, t_s = int(sh["h"][0]), int(sh["w"][0]), float(sh["t_s"][0])
            raw = bool(sh["raw"][0])
            img = self._slot_pixels(i)[: h * w * 3].copy().reshape(h, w, 3)
            if int(sh["seq"][0]) == seq:
                return seq, t_s, img, raw
        return None

    def close(self) -> None:
        for attr in ("_hdr",):
            setattr(self, attr, None)
        with contextlib.suppress(BufferError):
            self._shm.close()
        if self._owner:
            with contextlib.suppress(FileNotFoundError):
                self._shm.unlink()


class MjpegEncoder:
    """JPEG-encodes the ring's newest frame at most once per new frame (shared by all
    viewers). ``latest()`` is thread-safe."""

    def __init__(self, ring: FrameRing | None, quality: int = 75):
        self.ring = ring
        self.quality = int(quality)
        self._lock = threading.Lock()
        self._seq = -1
        self._jpeg: bytes | None = None
        self.encoded = 0

    def latest(self) -> tuple[int, bytes] | None:
        if self.ring is None:
            return None
        with self._lock:
            if self.ring.newest_seq() != self._seq:
                got = self.ring.read_latest()
                if got is not None:
                    seq, _t, img = got
                    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
                    if ok:
                        self._seq, self._jpeg = seq, buf.tobytes()
                        self.encoded += 1
            if self._jpeg is None:
                return None
            return self._seq, self._jpeg


def mjpeg_part(jpeg: bytes) -> bytes:
    """One part of a ``multipart/x-mixed-replace; boundary=frame`` stream."""
    return (b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: "
            + str(len(jpeg)).encode() + b"\r\n\r\n" + jpeg + b"\r\n")


def placeholder_jpeg(text: str, w: int = 640, h: int = 480) -> bytes:
    """A grey frame with a message (before the first frame, or while the loop restarts)."""
    img = np.full((h, w, 3), 40, np.uint8)
    cv2.putText(img, text, (20, h // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.9, (200, 200, 200), 2)
    cv2.putText(img, time.strftime("%H:%M:%S"), (20, h // 2 + 40), cv2.FONT_HERSHEY_SIMPLEX,
                0.7, (160, 160, 160), 1)
    return cv2.imencode(".jpg", img)[1].tobytes()


class StillFrames:
    """The camera images handed out for the operator to click on (``GET /api/frame.png``,
    its ``X-Frame-Id``), kept so that a procedure trains on the very image clicked, not on
    whatever the camera shows when "train" is pressed (a ball in flight is gone by then).
    The ``KEEP`` newest are kept; thread-safe."""

    KEEP = 4

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._frames: dict[str, np.ndarray] = {}

    def keep(self, image: np.ndarray) -> str:
        """Keep ``image``; its id (8 hex digits)."""
        import secrets

        frame_id = secrets.token_hex(4)
        with self._lock:
            self._frames[frame_id] = image
            while len(self._frames) > self.KEEP:
                self._frames.pop(next(iter(self._frames)))
        return frame_id

    def get(self, frame_id: str) -> np.ndarray | None:
        """The image kept as ``frame_id``; None when it is not (any more)."""
        with self._lock:
            return self._frames.get(frame_id)
