"""The real-camera path of OpenCVCamera: backend errors, timeouts, settle after a
(re)connect, capture-time de-jitter, delivered rate, duplicates, size changes, grey/BGRA.

Most tests run the real capture thread on a scripted ``cv2.VideoCapture`` (``FakeCap``,
monkeypatched into cv2); the stream tests that need FFmpeg's own behaviour (its read
timeout, its hiding of a size change) run on a small in-process MJPEG-over-HTTP server.
"""

from __future__ import annotations

import http.server
import itertools
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np
import pytest

from core.config import FileSource, OpenCVSource, RigConfig, StreamSource
from core.io.cameras import (
    CameraDropoutError,
    CameraError,
    CaptureClock,
    DeliveryRate,
    OpenCVCamera,
    SimCamera,
    StaticScene,
)

H, W = 480, 640


BITS, BW = 16, 16


def image(i: int, shape=(H, W, 3)) -> np.ndarray:
    """A distinct image per i: its number as 16 x 16 px black/white blocks in the top
    rows (survives JPEG)."""
    img = np.full(shape, 60, np.uint8)
    for b in range(BITS):
        img[0:BW, b * BW:(b + 1) * BW] = 255 if (i >> b) & 1 else 0
    return img


def number(img: np.ndarray) -> int:
    g = img if img.ndim == 2 else img[..., 1]
    return sum(1 << b for b in range(BITS) if g[BW // 2, b * BW + BW // 2] > 127)


# ----------------------------------------------------------------------------- fake cv2
class FakeCap:
    """A scripted ``cv2.VideoCapture``. ``script(open_index, read_index)`` gives the next
    read: an image, an exception to raise, or None (the read fails); ``can_open(index,
    params)`` whether that open succeeds. ``period_s``: reads are paced on a camera clock
    (frame k of an open is due at open + k * period); ``delay(k)`` delays frame k more."""

    opens: ClassVar[list[tuple]] = []
    sets: ClassVar[list[tuple]] = []
    released_in_read: ClassVar[list[int]] = []
    caps: ClassVar[list[FakeCap]] = []
    script: Callable[[int, int], object] = staticmethod(lambda o, i: image(i))
    can_open: Callable[[int, list | None], bool] = staticmethod(lambda o, params: True)
    period_s = 0.0
    delay: Callable[[int], float] = staticmethod(lambda k: 0.0)
    fps = 0.0
    fourcc = 0.0
    raw_packet: Callable[[int], bytes] = staticmethod(lambda k: b"not a jpeg")

    def __init__(self, target, api=None, params=None) -> None:
        FakeCap.opens.append((target, api, None if params is None else list(params),
                              time.monotonic()))
        self.index = len(FakeCap.opens) - 1
        FakeCap.caps.append(self)
        self.opened = FakeCap.can_open(self.index, params)
        self.n = 0
        self.t0 = time.monotonic()
        self.raw = False

    def isOpened(self) -> bool:  # cv2's name
        return self.opened

    def read(self):
        k, self.n = self.n, self.n + 1
        self.in_read = True
        if FakeCap.period_s:
            due = self.t0 + k * FakeCap.period_s + FakeCap.delay(k)
            time.sleep(max(0.0, due - time.monotonic()))
        self.in_read = False
        if self.raw:
            return True, np.frombuffer(FakeCap.raw_packet(k), np.uint8)[None, :]
        item = FakeCap.script(self.index, k)
        if isinstance(item, BaseException):
            raise item
        if item is None:
            return False, None
        return True, item

    def get(self, prop) -> float:
        if prop == cv2.CAP_PROP_FOURCC:
            return FakeCap.fourcc
        return FakeCap.fps if prop == cv2.CAP_PROP_FPS else 0.0

    def set(self, prop, value) -> bool:
        FakeCap.sets.append((prop, value))
        if prop == cv2.CAP_PROP_FORMAT and value == -1:
            self.raw = True
        return True

    def release(self) -> None:
        if getattr(self, "in_read", False):
            FakeCap.released_in_read.append(self.index)
        self.opened = False


@pytest.fixture
def fake_cv2(monkeypatch):
    monkeypatch.setattr(FakeCap, "opens", [])
    monkeypatch.setattr(FakeCap, "sets", [])
    monkeypatch.setattr(FakeCap, "released_in_read", [])
    monkeypatch.setattr(FakeCap, "caps", [])
    monkeypatch.setattr(FakeCap, "script", staticmethod(lambda o, i: image(i)))
    monkeypatch.setattr(FakeCap, "can_open", staticmethod(lambda o, params: True))
    monkeypatch.setattr(FakeCap, "period_s", 0.005)
    monkeypatch.setattr(FakeCap, "delay", staticmethod(lambda k: 0.0))
    monkeypatch.setattr(FakeCap, "fps", 0.0)
    monkeypatch.setattr(FakeCap, "fourcc", 0.0)
    monkeypatch.setattr(FakeCap, "raw_packet", staticmethod(lambda k: b"not a jpeg"))
    monkeypatch.setattr(cv2, "VideoCapture", FakeCap)
    return FakeCap


def live_rig(rig: RigConfig, kind: str, tmp_path: Path) -> RigConfig:
    if kind == "stream":
        rig.camera.source = StreamSource(type="stream", url="http://camera.invalid/x.mjpg")
    elif kind == "device":
        rig.camera.source = OpenCVSource(type="opencv", device=0)
    else:
        path = tmp_path / "clip.avi"
        path.write_bytes(b"stand-in: FakeCap opens it")
        rig.camera.source = FileSource(type="file", path=str(path), loop=True)
    rig.camera.max_frame_age_s = 0.3
    return rig


def run_for(cam: OpenCVCamera, seconds: float, until: Callable[[], bool] = lambda: False,
            ) -> tuple[list, list[str]]:
    """Read every 2 ms for ``seconds`` (or until ``until()``): the frames and the errors."""
    frames, errors, t0 = [], [], time.monotonic()
    while time.monotonic() - t0 < seconds and not until():
        try:
            f = cam.read()
        except CameraError as err:
            errors.append(f"{type(err).__name__}: {err}")
        else:
            if f is not None:
                frames.append(f)
        time.sleep(0.002)
    return frames, errors


# ----------------------------------------------------------------------------- 1 backend error
@pytest.mark.parametrize("kind", ["stream", "device", "file"])
def test_backend_exception_reconnects_and_is_reported(rig, tmp_path, fake_cv2, kind) -> None:
    """cap.read() raising (a driver / decoder error) must not kill the capture thread: the
    source is reopened and frames flow again; the error is reported once."""
    fake_cv2.script = staticmethod(
        lambda o, i: cv2.error("cap_v4l.cpp: VIDIOC_DQBUF: No such device")
        if o == 0 and i == 8 else image(100 * o + i))
    cam = OpenCVCamera(live_rig(rig, kind, tmp_path))
    cam.SETTLE_S = 0.0
    with cam:
        frames, errors = run_for(cam, 3.0, until=lambda: cam.stats.reconnects >= 1
                                 and cam._slot is not None and number(cam._slot.image) > 100)
        frames += run_for(cam, 0.1)[0]
        assert cam.is_connected
        notices = cam.take_notices()
    assert not any("not connected" in e for e in errors), errors
    assert cam.stats.reconnects >= 1
    assert any(number(f.image) >= 100 for f in frames)  # frames of the reopened capture
    backend = [n for n in notices if "backend error" in n]
    assert len(backend) == 1 and "No such device" in backend[0] and "reconnecting" in backend[0]
    assert cam.take_notices() == []  # drained


def test_dropout_keeps_the_backend_error_as_reason(rig, tmp_path, fake_cv2) -> None:
    """While the reopen keeps failing, the dropout names the backend error (not "not
    connected"), once per read like before; the thread stays up."""
    fake_cv2.script = staticmethod(lambda o, i: RuntimeError("decoder exploded") if i == 3
                                   else image(i))
    fake_cv2.can_open = staticmethod(lambda o, params: o == 0)
    cam = OpenCVCamera(live_rig(rig, "stream", tmp_path))
    cam.SETTLE_S = 0.0
    with cam:
        _, errors = run_for(cam, 1.0, until=lambda: False)
        assert cam.is_connected
    dropouts = [e for e in errors if e.startswith("CameraDropoutError")]
    assert dropouts and len(dropouts) == len(errors)
    assert "backend error: RuntimeError: decoder exploded; reconnecting" in dropouts[-1]


def test_disconnect_never_releases_under_a_blocked_read(rig, tmp_path, fake_cv2) -> None:
    """A read blocked in the backend longer than disconnect waits: disconnect returns, and
    the capture is released by the thread once the read is back, never under it."""
    fake_cv2.delay = staticmethod(lambda k: 3.0 if k == 5 else 0.0)
    cam = OpenCVCamera(live_rig(rig, "stream", tmp_path))
    cam.DISCONNECT_JOIN_S = 0.1
    cam.connect()
    time.sleep(0.1)                                # frame 5 is due at 25 ms: now blocked
    t0 = time.monotonic()
    cam.disconnect()
    # well before the 3 s read is back (slack for a busy machine)
    assert time.monotonic() - t0 < 2.0 and not cam.is_connected
    end = t0 + 15.0
    while fake_cv2.caps[0].opened and time.monotonic() < end:  # the read comes back at 3 s
        time.sleep(0.05)
    assert fake_cv2.released_in_read == []
    assert not fake_cv2.caps[0].opened            # released all the same, by the thread
    assert time.monotonic() - t0 > 2.5            # ... once its read was back
    assert not any(t.name.startswith("camera-") and t.is_alive() for t in threading.enumerate())


# ----------------------------------------------------------------------------- 2 timeouts
def test_live_sources_open_with_timeouts_and_a_one_frame_queue(rig, tmp_path, fake_cv2) -> None:
    """A stream gets the open/read timeouts, a device CAP_PROP_BUFFERSIZE = 1, both through
    the params of the VideoCapture constructor."""
    for kind in ("stream", "device"):
        fake_cv2.opens.clear()
        cam = OpenCVCamera(live_rig(rig, kind, tmp_path))
        with cam:
            pass
        _, api, params, _ = fake_cv2.opens[0]
        assert api == cv2.CAP_ANY and params is not None
        got = dict(zip(params[::2], params[1::2], strict=True))
        if kind == "stream":
            assert 200 <= got[cv2.CAP_PROP_OPEN_TIMEOUT_MSEC] <= 2000
            assert 200 <= got[cv2.CAP_PROP_READ_TIMEOUT_MSEC] <= 2000
        else:
            assert got == {cv2.CAP_PROP_BUFFERSIZE: 1}


def test_backend_refusing_the_params_is_opened_without(rig, tmp_path, fake_cv2) -> None:
    """OpenCV fails an open whose params the backend does not take: open again without
    them and set what the backend takes."""
    fake_cv2.can_open = staticmethod(lambda o, params: not params)
    cam = OpenCVCamera(live_rig(rig, "device", tmp_path))
    with cam:
        assert cam.is_connected
    assert [p for _, _, p, _ in fake_cv2.opens[:2]] == [[cv2.CAP_PROP_BUFFERSIZE, 1], None]
    assert (cv2.CAP_PROP_BUFFERSIZE, 1) in fake_cv2.sets


class MJPEGServer:
    """MJPEG over HTTP on 127.0.0.1 (multipart/x-mixed-replace), 50 frames/s.
    ``frame(k)`` -> the image of frame k of a connection, or None to go silent (the
    connection is kept open, nothing more is sent)."""

    def __init__(self, frame: Callable[[int], np.ndarray | None]) -> None:
        self.frame = frame
        self.stop = threading.Event()
        self.connections = 0
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:
                pass

            def do_GET(self) -> None:  # http.server's name
                outer.connections += 1
                self.send_response(200)
                self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=fr")
                self.end_headers()
                k, t0 = 0, time.monotonic()
                while not outer.stop.is_set():
                    img = outer.frame(k)
                    if img is None:
                        outer.stop.wait(10.0)
                        return
                    jpg = cv2.imencode(".jpg", img)[1].tobytes()
                    try:
                        self.wfile.write(b"--fr\r\nContent-Type: image/jpeg\r\nContent-Length: "
                                         + str(len(jpg)).encode() + b"\r\n\r\n" + jpg + b"\r\n")
                        self.wfile.flush()
                    except OSError:
                        return
                    k += 1
                    outer.stop.wait(max(0.0, t0 + k * 0.02 - time.monotonic()))

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/cam.mjpg"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self) -> MJPEGServer:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.httpd.shutdown()
        self.httpd.server_close()


def test_silent_stream_is_given_up_within_the_read_timeout(rig: RigConfig) -> None:
    """A stream that goes silent with its connection open: the read returns after the
    read timeout (not FFmpeg's 30 s), the source reconnects and a dropout names it."""
    with MJPEGServer(lambda k: image(k) if k < 25 else None) as srv:
        rig.camera.source = StreamSource(type="stream", url=srv.url)
        cam = OpenCVCamera(rig)
        cam.SETTLE_S = 0.0
        with cam:
            t_silent = time.monotonic() + 0.5  # 25 frames at 50/s, roughly
            _, errors = run_for(cam, 20.0, until=lambda: cam.stats.reconnects >= 1)
            t_reconnect = time.monotonic()
    assert cam.stats.reconnects >= 1
    assert t_reconnect - t_silent < 15.0  # FFmpeg's own read timeout would be 30 s
    assert any("read failed; reconnecting" in e for e in errors), errors


# ----------------------------------------------------------------------------- 3 timing
def test_live_source_settles_after_each_connect(rig, tmp_path, fake_cv2) -> None:
    """The frames of SETTLE_S after a connect and after a reconnect never reach the
    loop (the backlog a backend buffers while opening)."""
    fake_cv2.script = staticmethod(lambda o, i: None if o == 0 and i == 150 else image(i))
    cam = OpenCVCamera(live_rig(rig, "stream", tmp_path))
    settle = cam.SETTLE_S
    assert 0.3 <= settle <= 0.5
    rig.camera.max_frame_age_s = 1.0
    t_connect = time.monotonic()                   # before: a lower bound under any load
    with cam:
        frames, errors = run_for(cam, 3.0, until=lambda: len(fake_cv2.opens) >= 2
                                 and time.monotonic() - fake_cv2.opens[1][3] > settle + 0.2)
    assert errors == []
    assert frames and frames[0].t_delivered_s >= t_connect + settle
    t_reopen = fake_cv2.opens[1][3]
    after = [f for f in frames if f.t_delivered_s > t_reopen]
    assert after and all(f.t_delivered_s >= t_reopen + settle for f in after)
    assert cam.stats.dropped >= 20  # the discarded backlog is counted


def synth(n: int, period: float, latency: float, delay, lost=()) -> tuple[list, list]:
    """(true capture times, arrival times) of frames k = 0..n-1 not in ``lost``; arrivals
    are kept FIFO (a frame cannot overtake the one before)."""
    caps, arrs, last = [], [], -np.inf
    for k in range(n):
        if k in lost:
            continue
        c = k * period
        a = max(c + latency + delay(k), last + 1e-4)
        caps.append(c)
        arrs.append(a)
        last = a
    return caps, arrs


def run_clock(caps, arrs, period, latency, **kw) -> np.ndarray:
    clock = CaptureClock(period, latency, **kw)
    est = np.array([clock.estimate(a) for a in arrs])
    arrs = np.asarray(arrs)
    assert np.all(np.diff(est) > 0), "capture times must strictly increase"
    assert np.all(est <= arrs - latency + 1e-12), "never later than arrival - latency"
    return est - np.asarray(caps)


T, LAT = 0.02, 0.135


def test_capture_clock_takes_out_arrival_jitter() -> None:
    """Delays of 2 ms + Exp(3 ms): the constant 2 ms cannot be told from the latency, the
    random part is mostly taken out; never early."""
    rng = np.random.default_rng(1)
    d = 0.002 + rng.exponential(0.003, 600)
    caps, arrs = synth(600, T, LAT, lambda k: d[k])
    err = run_clock(caps, arrs, T, LAT) - 0.002
    naive = np.asarray(arrs) - LAT - np.asarray(caps) - 0.002
    assert np.all(err >= -1e-9)                   # a camera on its period: never early
    assert np.median(err) < 0.4 * np.median(naive)
    assert np.percentile(err, 95) < 0.4 * np.percentile(naive, 95)


def test_capture_clock_with_dropped_frames() -> None:
    rng = np.random.default_rng(2)
    d = 0.002 + rng.exponential(0.003, 600)
    lost = set(rng.choice(600, 150, replace=False).tolist()) - {0}
    caps, arrs = synth(600, T, LAT, lambda k: d[k], lost)
    err = run_clock(caps, arrs, T, LAT) - 0.002
    naive = np.asarray(arrs) - LAT - np.asarray(caps) - 0.002
    assert np.all(err >= -1e-9)                   # a drop is never taken for a delay
    assert np.median(err) < 0.5 * np.median(naive)


def test_capture_clock_late_frames_and_a_burst() -> None:
    """Single frames up to 2/3 period late are put back on their capture; after a 0.3 s
    hold flushed at once (the frames captured meanwhile arrive 1 ms apart) the frames are
    on time again at once; no estimate ever comes out early."""
    def delay(k: int) -> float:
        if 50 <= k < 65:                          # held from frame 50 until 65's capture
            return (65 - k) * T + (k - 50) * 0.001
        return 0.012 if k % 10 == 3 else 0.001
    caps, arrs = synth(200, T, LAT, delay)
    err = run_clock(caps, arrs, T, LAT)
    naive = np.asarray(arrs) - LAT - np.asarray(caps)
    assert np.all(err >= -1e-9)
    late = [k for k in range(70, 200) if k % 10 == 3]
    assert np.all(err[late] < 0.003) and np.all(naive[late] > 0.0119)
    assert np.all(err[66:200] < 0.003)            # after the burst: on time again
    assert np.all(err[50:65] <= naive[50:65])     # the burst: never worse than its arrival


def test_capture_clock_tolerates_a_slightly_slow_camera() -> None:
    """A camera 0.8 % slower than its nominal period: still never early (SKEW)."""
    caps, arrs = synth(500, T * 1.008, LAT, lambda k: 0.001 + 0.004 * (k % 3 == 0))
    err = run_clock(caps, arrs, T, LAT)
    assert np.all(err >= -1e-9) and np.median(err) < 0.003


def test_opencv_capture_times_take_out_late_arrivals(rig, tmp_path, fake_cv2) -> None:
    """Through the capture thread: every 4th frame arrives 8 ms late; its capture time
    is not arrival - latency but (about) its true capture."""
    fake_cv2.period_s = 0.02
    fake_cv2.delay = staticmethod(lambda k: 0.008 if k % 4 == 2 else 0.0)
    rig.camera.rate_hz = 50.0
    cam = OpenCVCamera(live_rig(rig, "stream", tmp_path))
    cam.SETTLE_S = 0.0
    with cam:
        frames, _ = run_for(cam, 1.2)
    lat = rig.camera.latency_s
    late = [f.t_delivered_s - lat - f.t_capture_s for f in frames if number(f.image) % 4 == 2]
    assert all(f.t_capture_s <= f.t_delivered_s - lat + 1e-12 for f in frames)
    assert all(b.t_capture_s > a.t_capture_s for a, b in itertools.pairwise(frames))
    assert len(late) >= 5 and np.median(late) > 0.004


# ----------------------------------------------------------------------------- 4 rate, duplicates
def test_delivery_rate_windows() -> None:
    rng = np.random.default_rng(3)

    def rates(arrs) -> list:
        m = DeliveryRate(2.0)
        return [r for r in (m.add(t) for t in arrs) if r is not None]

    r30 = rates(np.arange(0, 5, 1 / 30))
    assert [w.delivered_hz for w in r30] == pytest.approx([30.0, 30.0], rel=1e-6)
    assert [w.camera_hz for w in r30] == pytest.approx([30.0, 30.0], rel=1e-6)
    jit = np.arange(0, 5, 0.02) + 0.002 + rng.exponential(0.003, 250)
    rj = rates(np.maximum.accumulate(jit))
    assert [w.delivered_hz for w in rj] == pytest.approx([50.0, 50.0], rel=0.01)
    t = np.arange(0, 5, 0.02)
    lossy = rates(t[rng.random(t.size) > 0.2])     # 20 % of the frames lost
    assert [w.camera_hz for w in lossy] == pytest.approx([50.0, 50.0], rel=0.01)
    assert all(35 < w.delivered_hz < 45 for w in lossy)
    stall = t[(t < 1.0) | (t > 1.3)]               # 0.3 s without frames
    assert len(rates(stall)) == 1                  # the window with the stall measures nothing


def test_rate_off_camera_rate_hz_is_reported_once(rig, tmp_path, fake_cv2, monkeypatch) -> None:
    monkeypatch.setattr(OpenCVCamera, "RATE_WINDOW_S", 0.5, raising=False)
    fake_cv2.period_s = 1 / 30
    rig.camera.rate_hz = 50.0
    cam = OpenCVCamera(live_rig(rig, "stream", tmp_path))
    cam.SETTLE_S = 0.0
    with cam:
        run_for(cam, 1.9)
        notices = cam.take_notices()
    rate = [n for n in notices if "frames/s" in n]
    assert len(rate) == 1, notices
    assert "camera.rate_hz = 50 Hz" in rate[0] and "delivers 3" in rate[0]
    assert cam.stats.measured_rate_hz == pytest.approx(30, rel=0.1)


def test_rate_on_camera_rate_hz_is_not_reported(rig, tmp_path, fake_cv2, monkeypatch) -> None:
    monkeypatch.setattr(OpenCVCamera, "RATE_WINDOW_S", 0.5, raising=False)
    fake_cv2.period_s = 0.02
    rig.camera.rate_hz = 50.0
    cam = OpenCVCamera(live_rig(rig, "stream", tmp_path))
    cam.SETTLE_S = 0.0
    with cam:
        run_for(cam, 1.3)
    assert cam.take_notices() == []
    assert cam.stats.measured_rate_hz == pytest.approx(50, rel=0.1)


def test_repeated_images_are_dropped_as_duplicates(rig, tmp_path, fake_cv2) -> None:
    """A sensor delivering each image twice: the repeat is a bad frame "duplicate frame",
    never delivered."""
    fake_cv2.script = staticmethod(lambda o, i: image(i // 2))
    cam = OpenCVCamera(live_rig(rig, "stream", tmp_path))
    cam.SETTLE_S = 0.0
    with cam:
        frames, errors = run_for(cam, 0.4)
    assert errors == []
    nums = [number(f.image) for f in frames]
    assert len(nums) >= 5 and len(set(nums)) == len(nums)
    assert cam.stats.duplicates >= 5 and cam.stats.bad_frames == cam.stats.duplicates
    assert "duplicate frame" in cam.stats.last_error


# ----------------------------------------------------------------------------- 5 size change
def test_mjpeg_stream_resolution_change_is_refused(rig: RigConfig) -> None:
    """FFmpeg's backend would convert 1280x720 pictures into its 640x480 buffer: the
    change must be refused, naming both sizes."""
    with MJPEGServer(lambda k: image(k) if k < 20 else image(k, (720, 1280, 3))) as srv:
        rig.camera.source = StreamSource(type="stream", url=srv.url)
        cam = OpenCVCamera(rig)
        cam.SETTLE_S = 0.0
        with cam:
            frames, _ = run_for(cam, 3.0, until=lambda: cam.stats.bad_frames >= 5)
    assert cam.stats.bad_frames >= 5
    assert "expected 480x640x3" in cam.stats.last_error
    assert "got 720x1280x3" in cam.stats.last_error
    assert all(number(f.image) < 20 for f in frames)  # nothing of the new size got through


@pytest.mark.parametrize("decodes", [True, False])
def test_mjpeg_stream_packets_decoded_here_or_by_the_backend(rig, tmp_path, fake_cv2,
                                                             decodes) -> None:
    """An MJPEG stream is read as JPEG packets when they decode here; a stream whose
    packets do not (e.g. no Huffman tables) is reopened for the backend's decoding."""
    fake_cv2.fourcc = float(cv2.VideoWriter_fourcc(*"MJPG"))
    if decodes:
        fake_cv2.raw_packet = staticmethod(
            lambda k: cv2.imencode(".jpg", image(k))[1].tobytes())
    cam = OpenCVCamera(live_rig(rig, "stream", tmp_path))
    cam.SETTLE_S = 0.0
    with cam:
        frames, errors = run_for(cam, 0.3)
    assert errors == [] and len(frames) >= 3 and cam.stats.bad_frames == 0
    assert len(fake_cv2.opens) == (1 if decodes else 2)
    assert cam._raw_jpeg is decodes
    assert all(f.image.shape == (H, W, 3) for f in frames)


def test_refused_frames_do_not_raise_and_end_as_a_named_dropout(rig, tmp_path, fake_cv2) -> None:
    """A live source whose frames turn wrong: counted as bad frames (the runtime reports
    them per status period), never raised per read; after max_frame_age_s a dropout names
    the refusal."""
    fake_cv2.script = staticmethod(lambda o, i: image(i) if i < 10 else image(i, (720, 1280, 3)))
    cam = OpenCVCamera(live_rig(rig, "stream", tmp_path))
    cam.SETTLE_S = 0.0
    with cam:
        _, errors = run_for(cam, 1.5, until=lambda: False)
    assert errors and all(e.startswith("CameraDropoutError") for e in errors), errors[:3]
    assert "frames refused" in errors[-1] and "got 720x1280x3" in errors[-1]
    assert cam.stats.bad_frames > 10


def test_file_bad_frames_are_paced(rig, tmp_path, fake_cv2) -> None:
    """Refused frames of a file are read at the file's rate, not as fast as they decode."""
    fake_cv2.period_s = 0.0
    fake_cv2.fps = 50.0
    fake_cv2.script = staticmethod(lambda o, i: image(i) if i == 0 else image(i, (240, 320, 3)))
    cam = OpenCVCamera(live_rig(rig, "file", tmp_path))
    with cam:
        run_for(cam, 0.5)
    assert 5 <= cam.stats.bad_frames <= 40


# ----------------------------------------------------------------------------- 6 messages
def test_file_end_is_the_dropout_reason(rig, tmp_path, fake_cv2) -> None:
    fake_cv2.script = staticmethod(lambda o, i: image(i) if i < 5 else None)
    fake_cv2.fps = 50.0
    rig = live_rig(rig, "file", tmp_path)
    rig.camera.source.loop = False
    cam = OpenCVCamera(rig)
    with cam:
        _, errors = run_for(cam, 1.0, until=lambda: False)
    assert errors and "end of file" in errors[-1]


def test_dropout_keeps_last_error_and_recovery_is_reported(rig: RigConfig) -> None:
    """The dropout does not overwrite the newest refusal's reason (the runtime's bad-frame
    line quotes it), and frames flowing again after a dropout give one "recovered" line."""
    cam = SimCamera(rig, StaticScene(np.array([0.0, 0.0, 0.12])), seed=0)
    cam.inject_dropout(0.2, 1.0)
    cam.stats.last_error = "camera frame: a refusal"
    lat = rig.camera.latency_s
    with cam:
        assert cam.read(0.19 + lat) is not None
        with pytest.raises(CameraDropoutError):
            cam.read(0.2 + lat + rig.camera.max_frame_age_s + 0.05)
        assert cam.take_notices() == []
        with pytest.raises(CameraDropoutError):
            cam.read(0.9 + lat)
        assert cam.read(1.0 + lat + 0.001) is not None
        notices = cam.take_notices()
        assert cam.read(1.1 + lat) is not None
        assert cam.take_notices() == []
    assert cam.stats.last_error == "camera frame: a refusal"
    assert len(notices) == 1 and "recovered" in notices[0] and "0.8" in notices[0]


def test_image_sequence_as_a_file_source(rig: RigConfig, tmp_path: Path) -> None:
    """``type = "file"`` takes an image sequence pattern (it is no file of its own); BGRA
    PNGs arrive as BGR; it loops."""
    for i in range(4):
        img = np.dstack([image(i), np.full((H, W), 255, np.uint8)])
        cv2.imwrite(str(tmp_path / f"f{i:03d}.png"), img)
    rig.camera.source = FileSource(type="file", path=str(tmp_path / "f%03d.png"), loop=True)
    cam = OpenCVCamera(rig)
    with cam:
        frames, errors = run_for(cam, 0.45)
    assert errors == [] and cam.stats.bad_frames == 0
    nums = [number(f.image) for f in frames]
    assert nums[:4] == [0, 1, 2, 3] and 0 in nums[4:]  # and round again


# ----------------------------------------------------------------------------- 7 grey / BGRA
@pytest.mark.parametrize("fmt", ["grey", "grey1", "bgra"])
@pytest.mark.parametrize("kind", ["stream", "device"])
def test_grey_and_bgra_frames_are_converted(rig, tmp_path, fake_cv2, kind, fmt) -> None:
    def frame(o: int, i: int) -> np.ndarray:
        g = np.full((H, W), 90 + i % 100, np.uint8)
        if fmt == "grey":
            return g
        if fmt == "grey1":
            return g[..., None]
        bgra = np.dstack([g, g // 2, g // 3, np.full_like(g, 255)])
        return bgra
    fake_cv2.script = staticmethod(frame)
    cam = OpenCVCamera(live_rig(rig, kind, tmp_path))
    cam.SETTLE_S = 0.0
    with cam:
        frames, errors = run_for(cam, 0.3)
    assert errors == [] and frames and cam.stats.bad_frames == 0
    f = frames[-1]
    assert f.image.shape == (H, W, 3) and f.image.dtype == np.uint8
    v = int(f.image[5, 5, 0])
    want = (v, v, v) if fmt != "bgra" else (v, v // 2, v // 3)
    assert tuple(int(x) for x in f.image[5, 5]) == want


def test_a_device_path_and_a_pixel_format(rig, tmp_path, fake_cv2) -> None:
    """``device`` may be a stable path (/dev/v4l/by-id/...), ``fourcc`` the pixel format
    asked for before the size (UVC: MJPG for more than 30 fps); anything else is refused."""
    from pydantic import ValidationError

    path = "/dev/v4l/by-id/usb-cam-video-index0"
    rig.camera.source = OpenCVSource(type="opencv", device=path, fourcc="MJPG")
    with OpenCVCamera(rig):
        pass
    assert fake_cv2.opens[0][0] == path
    props = [p for p, _ in fake_cv2.sets]
    assert props.index(cv2.CAP_PROP_FOURCC) < props.index(cv2.CAP_PROP_FRAME_WIDTH)
    assert (cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"MJPG")) in fake_cv2.sets
    for bad in ({"device": "video0"}, {"device": -1}, {"fourcc": "MJPEG"}):
        with pytest.raises(ValidationError):
            OpenCVSource(type="opencv", **bad)


def test_a_reconnected_camera_does_not_hand_out_the_old_connections_frame(
        rig, tmp_path, fake_cv2) -> None:
    """A camera object disconnected with a frame still unread and connected again (the
    settle period holds the new connection's first frames back) returns nothing until the
    new connection delivers, not the frame from before the disconnect as the newest one; and
    the age of the frames counts from the new connection."""
    cam = OpenCVCamera(live_rig(rig, "device", tmp_path))
    rig.camera.max_frame_age_s = 1.0
    with cam:
        run_for(cam, cam.SETTLE_S + 0.2)
        time.sleep(0.05)                          # frames arrive; none is read
    t_reconnect = time.monotonic()
    time.sleep(0.05)
    cam.connect()
    try:
        f = cam.read()
        assert f is None or f.t_delivered_s >= t_reconnect
        assert cam._last_fresh_s is None
        frames, errors = run_for(cam, cam.SETTLE_S + 0.3, until=lambda: False)
        assert errors == [] and frames
        assert all(f.t_delivered_s >= t_reconnect + cam.SETTLE_S for f in frames)
    finally:
        cam.disconnect()
