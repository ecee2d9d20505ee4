"""Camera sources behind one small interface (lerobot-style lifecycle).

``Camera`` owns the policy once for every backend (python-can's ``BusABC.recv`` pattern):
refuse reads while disconnected, validate the image (HxWx3 uint8 BGR as configured), and
raise ``CameraDropoutError`` when no fresh frame arrived within ``camera.max_frame_age_s``
(naming why frames stopped when the backend knows: end of file, reconnecting, backend
error, frames refused). One-off operator messages (frames flow again after a dropout, the
delivered frame rate is not ``camera.rate_hz``, a backend error) are queued for
``take_notices()``. Backends only do the I/O (``_read_newest``):

* ``SimCamera``   renders the eye-in-hand camera (core.sim.camera) on *simulated* time:
  frame k is captured at ``t = k / rate_hz`` (rendered from the scene at that instant) and
  delivered at ``t + latency_s`` (a delay line). ``poll(now_s)`` returns every frame
  delivered since the last call; ``read(now_s)`` only the newest (older ones are dropped:
  "newest frame wins"). Deterministic from the seed.
* ``OpenCVCamera`` ``cv2.VideoCapture`` on a device index, a video file (paced at its FPS,
  optionally looping) or a stream URL; a capture thread keeps only the newest frame in a
  latest-frame slot and reconnects a device/stream that fails (also when the backend
  raises). Capture times come from the arrival times through ``CaptureClock`` (lower
  envelope on the frame period); ``DeliveryRate`` checks the delivered rate. Time =
  ``time.monotonic``.

``open_camera(cfg, scene)`` picks the backend from the discriminated ``camera.source``.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np

from core.config import FileSource, OpenCVSource, RigConfig, SimSource, StreamSource
from core.frames import Frame

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- errors
class CameraError(Exception):
    """Base class of every camera problem."""


class CameraConnectionError(CameraError):
    """The camera cannot be opened / is not connected."""


class CameraDropoutError(CameraError):
    """No fresh frame within ``camera.max_frame_age_s``."""


class CameraFrameError(CameraError):
    """A frame of the wrong shape or dtype arrived."""


F = TypeVar("F", bound=Callable[..., Any])


def requires_connection(fn: F) -> F:
    """Refuse the call on a camera that is not connected."""

    @functools.wraps(fn)
    def guarded(self: Camera, *args: Any, **kwargs: Any) -> Any:
        if not self.is_connected:
            raise CameraConnectionError(f"{self}: not connected (call connect() first)")
        return fn(self, *args, **kwargs)

    return guarded  # type: ignore[return-value]


def validate_image(image: Any, height_px: int, width_px: int) -> np.ndarray:
    """The image as configured (H x W x 3 uint8 BGR) or CameraFrameError naming both."""
    if not isinstance(image, np.ndarray):
        raise CameraFrameError(f"camera frame: expected a numpy array, got {type(image).__name__}")
    want = (height_px, width_px, 3)
    if image.shape != want or image.dtype != np.uint8:
        got = "x".join(str(n) for n in image.shape)
        raise CameraFrameError(
            f"camera frame: expected {height_px}x{width_px}x3 uint8 BGR "
            f"(camera.height_px x camera.width_px), got {got} {image.dtype}")
    return image


def to_bgr(image: Any) -> Any:
    """Grey (H x W or H x W x 1) and BGRA uint8 images as H x W x 3 BGR; anything else as
    it came (``validate_image`` then refuses what is still wrong, e.g. 16-bit frames)."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        return image
    import cv2

    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image


def same_image(a: np.ndarray, b: np.ndarray) -> bool:
    """Byte-identical images (a coarse subsample first: different frames differ there)."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    return bool(np.array_equal(a[::8, ::8], b[::8, ::8]) and np.array_equal(a, b))


@dataclass
class CameraStats:
    """Counters for the status page. dropped: frames overwritten before anyone read them
    (newest frame wins), lost in a dropout or discarded while a (re)connected source
    settles; bad_frames: refused (validation, or a duplicate of the previous image, also
    counted in ``duplicates``); last_error: the newest refusal's reason (what the runtime's
    bad-frame line quotes); loss_reason: why frames stopped last (end of file, read failed,
    backend error, frames refused), kept in the dropout message; measured_rate_hz: the
    delivered frame rate over the last complete ``DeliveryRate`` window."""

    delivered: int = 0
    dropped: int = 0
    bad_frames: int = 0
    duplicates: int = 0
    reconnects: int = 0
    last_error: str | None = None
    loss_reason: str | None = None
    measured_rate_hz: float | None = None


# --------------------------------------------------------------------------- timing
class CaptureClock:
    """Capture times from arrival times on the nominal frame period T (de-jitter).

    A frame captured at c_i reaches the capture thread at a_i = c_i + L + d_i, L =
    ``camera.latency_s`` and d_i >= 0 (buffering, decoding, scheduling): arrivals are late,
    never early. On a steady camera c_i = c_0 + k_i T, so a_j + (k_i - k_j) T = c_i + L + d_j
    for every recent frame j: each is an upper bound of c_i + L, the least delayed the
    tightest. The frame index k counts periods on that envelope (dropped frames skip
    indices; a frame can only be late, so up to 1 - TOL periods late is read as late):

        k_0 = 0,   k_i = k_{i-1} + max(1, floor((a_i - c_{i-1} - L) / T + TOL))
        c_i = min_{j in the last N frames, j <= i} [ a_j + (k_i - k_j) T (1 + s) ] - L

    (the lower envelope of a_j - k_j T, projected to frame i; s = SKEW lets the camera's
    true period be up to s longer than T without any estimate coming out before the true
    capture). The j = i term bounds c_i <= a_i - L (never later than arrival - latency),
    and for strictly increasing arrivals c_i > c_{i-1} (every other term grows with k_i; a
    frame's own term a_i exceeds a_{i-1} >= c_{i-1} + L). A frame more than 1 - TOL
    periods late (the head of a burst after a hold) is counted as if frames had been
    dropped before it and keeps about its own arrival stamp: nothing causal tells it from
    a fresh frame after a drop, and taking a drop for a delay would stamp the frames that
    follow too early. No driver timestamps are used."""

    SKEW = 0.01
    TOL = 1.0 / 3.0

    def __init__(self, period_s: float, latency_s: float, window: int = 25) -> None:
        if not period_s > 0:
            raise ValueError(f"CaptureClock: period must be > 0 s, got {period_s}")
        self.period_s = float(period_s)
        self.latency_s = float(latency_s)
        self._hist: deque[tuple[int, float]] = deque(maxlen=max(2, int(window)))
        self.reset()

    def reset(self) -> None:
        """Forget the history (after a (re)connect the camera's phase is new)."""
        self._hist.clear()
        self._k = 0
        self._a_last: float | None = None
        self._c_last: float | None = None

    def estimate(self, arrival_s: float) -> float:
        """The capture time of the frame that arrived at ``arrival_s`` (see the class)."""
        a, T, L = float(arrival_s), self.period_s, self.latency_s
        if self._a_last is not None and a < self._a_last:
            self.reset()  # a clock that went backwards: start over
        if self._c_last is None:
            k = 0
        else:
            k = self._k + max(1, math.floor((a - self._c_last - L) / T + self.TOL))
        self._k, self._a_last = k, a
        self._hist.append((k, a))
        slope = T * (1.0 + self.SKEW)
        c = min(a_j + (k - k_j) * slope for k_j, a_j in self._hist) - L
        if self._c_last is not None and c <= self._c_last:  # only for equal arrival stamps
            c = self._c_last + max(min(T, a - L - self._c_last), 1e-6)
        self._c_last = c
        return c


@dataclass(frozen=True)
class RateWindow:
    """One ``DeliveryRate`` window: delivered_hz = frames delivered per second;
    camera_hz = 1 / the camera's frame period (a gap of n median gaps counts n periods, so
    frames the camera or the link lost do not lower it)."""

    delivered_hz: float
    camera_hz: float


class DeliveryRate:
    """The delivered frame rate over consecutive windows of ``window_s``.

    ``add(t)`` per delivered frame; when a window is complete it returns its RateWindow,
    or None. A window with a gap longer than six times its median gap (a stall, a burst
    after a hold: a dropout is reported on its own) or with fewer than 4 frames measures
    nothing (None)."""

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = float(window_s)
        self._t: list[float] = []

    def reset(self) -> None:
        self._t = []

    def add(self, t_s: float) -> RateWindow | None:
        self._t.append(float(t_s))
        if self._t[-1] - self._t[0] < self.window_s:
            return None
        t, self._t = np.asarray(self._t), [self._t[-1]]  # the last frame opens the next
        gaps = np.diff(t)
        med = float(np.median(gaps)) if gaps.size else 0.0
        if gaps.size < 3 or not med > 0 or gaps.max() > 6.0 * med:
            return None
        span = float(t[-1] - t[0])
        periods = float(np.maximum(1, np.floor(gaps / med + 0.5)).sum())
        return RateWindow(delivered_hz=gaps.size / span, camera_hz=periods / span)


# --------------------------------------------------------------------------- base
class Camera(ABC):
    """Lifecycle: ``connect()`` / ``read()`` / ``disconnect()``, also as a context manager."""

    NOTICES_MAX = 32

    def __init__(self, cfg: RigConfig) -> None:
        self.cfg = cfg
        self.stats = CameraStats()
        self._last_fresh_s: float | None = None  # delivery time of the newest frame
        self._notices: deque[str] = deque(maxlen=self.NOTICES_MAX)
        self._dropout_from: float | None = None  # start of the dropout raised, if any
        self._dropout_reason: str | None = None

    # ---- lifecycle
    @property
    @abstractmethod
    def is_connected(self) -> bool: ...

    @abstractmethod
    def connect(self) -> None: ...

    @abstractmethod
    def disconnect(self) -> None: ...

    def __enter__(self) -> Camera:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.is_connected:
            self.disconnect()

    # ---- operator messages
    def take_notices(self) -> list[str]:
        """One-off messages for the operator since the last call (oldest first): frames
        flow again after a dropout, the delivered rate differs from ``camera.rate_hz``, a
        backend error. Each names this camera. Thread-safe; never raises."""
        out = []
        while True:
            try:
                out.append(self._notices.popleft())
            except IndexError:
                return out

    def _notify(self, msg: str) -> None:
        log.warning("%s", msg)
        self._notices.append(msg)

    # ---- policy
    @requires_connection
    def read(self, now_s: float | None = None) -> Frame | None:
        """The newest frame not returned before, or None when nothing new has arrived yet.

        Raises CameraDropoutError when the newest frame delivered is older than
        ``camera.max_frame_age_s`` (or none came that long after connecting), and
        CameraFrameError for a malformed image."""
        now = self._now(now_s)
        frame = self._read_newest(now)
        if frame is not None:
            validate_image(frame.image, self.cfg.camera.height_px, self.cfg.camera.width_px)
            self._fresh(frame.t_delivered_s if frame.t_delivered_s is not None else now, now)
            self.stats.delivered += 1
            return frame
        self._check_age(now)
        return None

    def _fresh(self, t_delivered: float, now: float) -> None:
        """A fresh frame was delivered: note it, and end a dropout that was raised."""
        self._last_fresh_s = t_delivered
        if self._dropout_from is not None:
            why = f" ({self._dropout_reason})" if self._dropout_reason else ""
            self._notify(f"{self}: recovered: frames flow again after "
                         f"{now - self._dropout_from:.3f} s without a fresh frame{why}")
            self._dropout_from = self._dropout_reason = None

    def _check_age(self, now: float) -> None:
        ref = self._last_fresh_s if self._last_fresh_s is not None else self._connected_at()
        if ref is None:
            return
        age = now - ref
        max_age = self.cfg.camera.max_frame_age_s
        if age > max_age:
            what = "last frame" if self._last_fresh_s is not None else "connecting"
            reason = self._loss_reason()
            msg = (f"{self}: no fresh frame for {age:.3f} s since {what} "
                   f"(camera.max_frame_age_s = {max_age} s)")
            if reason:
                msg += f": {reason}"
            if self._dropout_from is None:
                self._dropout_from = ref
            self._dropout_reason = reason
            raise CameraDropoutError(msg)

    # ---- backend
    def _loss_reason(self) -> str | None:
        """Why frames stopped, when the backend knows (kept in the dropout message)."""
        return None

    @abstractmethod
    def _now(self, now_s: float | None) -> float: ...

    @abstractmethod
    def _read_newest(self, now_s: float) -> Frame | None: ...

    @abstractmethod
    def _connected_at(self) -> float | None: ...


# --------------------------------------------------------------------------- sim
@runtime_checkable
class SceneSource(Protocol):
    """What the simulated camera looks at, on simulated time (robot frame, SI).

    ``ball_at(t)`` -> (position, velocity) of the ball centre, or None when no ball is in
    play; ``lens_at(t)`` -> true lens position (including the rod vibration). A scene may
    also offer ``lens_vel_at(t)`` (used for the relative motion blur)."""

    def ball_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray] | None: ...

    def lens_at(self, t_s: float) -> np.ndarray: ...


@dataclass
class StaticScene:
    """A scene that does not move: a ball held still (or none) and a fixed lens."""

    lens_xyz_robot: np.ndarray
    ball_xyz_robot: np.ndarray | None = None

    def ball_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        if self.ball_xyz_robot is None:
            return None
        return np.asarray(self.ball_xyz_robot, float), np.zeros(3)

    def lens_at(self, t_s: float) -> np.ndarray:
        return np.asarray(self.lens_xyz_robot, float)


class SimCamera(Camera):
    """The rendered camera on simulated time (see module docstring).

    t_start_s: the camera is switched on then (the first frame is the first capture
    instant k / rate_hz >= t_start_s). Frames whose delivery is more than
    ``max_frame_age_s`` before a ``poll`` are dropped unrendered (a real driver's buffer is
    finite too). ``inject_dropout(t0, t1)`` loses the frames captured in [t0, t1).
    """

    TRUTH_HISTORY = 64

    def __init__(self, cfg: RigConfig, scene: SceneSource, seed: int = 0,
                 t_start_s: float = 0.0) -> None:
        super().__init__(cfg)
        self.scene = scene
        self.seed = int(seed)
        self.t_start_s = float(t_start_s)
        self._renderer = None
        self._k_next = math.ceil(self.t_start_s * cfg.camera.rate_hz - 1e-9)
        self._dropouts: list[tuple[float, float]] = []
        self._truth: deque = deque(maxlen=self.TRUTH_HISTORY)
        self._now_last = -math.inf
        self._target: Callable[[float, np.ndarray], np.ndarray] | None = None

    def __repr__(self) -> str:
        return f"SimCamera(rate={self.cfg.camera.rate_hz} Hz, seed={self.seed})"

    @property
    def is_connected(self) -> bool:
        return self._renderer is not None

    def connect(self) -> None:
        if self._renderer is None:
            from core.sim.camera import CameraRenderer

            self._renderer = CameraRenderer(self.cfg, seed=self.seed)

    def disconnect(self) -> None:
        self._renderer = None

    @property
    def renderer(self):
        """The CameraRenderer (None until connected)."""
        return self._renderer

    def inject_dropout(self, t0_s: float, t1_s: float) -> None:
        """Frames captured in [t0_s, t1_s) are lost (cable pulled, driver hiccup)."""
        if not t1_s > t0_s:
            raise ValueError(f"dropout window must have t1 > t0 (got {t0_s}, {t1_s})")
        self._dropouts.append((float(t0_s), float(t1_s)))

    def set_target(self, render_fn: Callable[[float, np.ndarray], np.ndarray] | None) -> None:
        """Show a calibration object instead of the rally scene: while set, each frame is
        ``render_fn(t_capture_s, lens_xyz_robot)`` (an HxWx3 uint8 image, e.g. from
        core.sim.scene_objects); None returns to the normal scene."""
        self._target = render_fn

    def truth_for(self, seq: int):
        """RenderTruth of a recent frame (tests/benchmarks only), or None."""
        for s, tr in self._truth:
            if s == seq:
                return tr
        return None

    # ---- timing
    def capture_time(self, k: int) -> float:
        return k / self.cfg.camera.rate_hz

    def _newest_deliverable(self, now_s: float) -> int:
        # k / rate + latency <= now  (tiny tolerance for float round-off)
        return math.floor((now_s - self.cfg.camera.latency_s) * self.cfg.camera.rate_hz + 1e-6)

    def _lost(self, t_cap: float) -> bool:
        return any(a <= t_cap < b for a, b in self._dropouts)

    def _now(self, now_s: float | None) -> float:
        if now_s is None:
            raise CameraError("SimCamera runs on simulated time: pass now_s")
        if now_s < self._now_last:
            raise CameraError(f"SimCamera: time went backwards ({now_s} < {self._now_last})")
        self._now_last = now_s
        return float(now_s)

    def _connected_at(self) -> float | None:
        # the first frame can only arrive one latency after switching on
        return self.t_start_s + self.cfg.camera.latency_s

    def _render(self, k: int) -> Frame:
        t_cap = self.capture_time(k)
        ball = self.scene.ball_at(t_cap)
        lens = np.asarray(self.scene.lens_at(t_cap), float)
        lens_vel = None
        if hasattr(self.scene, "lens_vel_at"):
            lens_vel = self.scene.lens_vel_at(t_cap)
        if self._target is not None:
            img = self._target(t_cap, lens)
            return Frame(image=img, t_capture_s=t_cap, seq=k,
                         t_delivered_s=t_cap + self.cfg.camera.latency_s)
        if ball is None:
            img, truth = self._renderer.render(None, lens, t_cap)
        else:
            pos, vel = ball
            img, truth = self._renderer.render(pos, lens, t_cap, vel, lens_vel)
        self._truth.append((k, truth))
        return Frame(image=img, t_capture_s=t_cap, seq=k,
                     t_delivered_s=t_cap + self.cfg.camera.latency_s)

    def _read_newest(self, now_s: float) -> Frame | None:
        k_new = self._newest_deliverable(now_s)
        k = k_new
        while k >= self._k_next and self._lost(self.capture_time(k)):
            k -= 1
        if k < self._k_next:
            self.stats.dropped += max(0, k_new - self._k_next + 1)
            self._k_next = max(self._k_next, k_new + 1)
            return None
        self.stats.dropped += k_new - self._k_next  # older frames: newest wins (+ lost ones)
        self._k_next = k_new + 1
        return self._render(k)

    @requires_connection
    def poll(self, now_s: float) -> list[Frame]:
        """Every frame delivered up to ``now_s`` and not returned before, oldest first.

        A malformed image is refused (counted in ``stats.bad_frames``, its reason in
        ``stats.last_error``) and the good ones are returned all the same; CameraFrameError
        is raised only when no good frame came with it."""
        now = self._now(now_s)
        k_new = self._newest_deliverable(now)
        # frames delivered longer than max_frame_age_s ago are gone from the buffer
        k_old = math.ceil((now - self.cfg.camera.max_frame_age_s - self.cfg.camera.latency_s)
                          * self.cfg.camera.rate_hz - 1e-6)
        if k_old > self._k_next:
            self.stats.dropped += min(k_old, k_new + 1) - self._k_next
            self._k_next = min(k_old, k_new + 1)
        out = []
        bad: CameraFrameError | None = None
        for k in range(self._k_next, k_new + 1):
            if self._lost(self.capture_time(k)):
                self.stats.dropped += 1
                continue
            f = self._render(k)
            try:
                validate_image(f.image, self.cfg.camera.height_px, self.cfg.camera.width_px)
            except CameraFrameError as err:  # this frame is refused, the others still count
                bad = err
                self.stats.bad_frames += 1
                self.stats.last_error = str(err)
                continue
            self._fresh(f.t_delivered_s, now)
            self.stats.delivered += 1
            out.append(f)
        self._k_next = max(self._k_next, k_new + 1)
        if not out:
            self._check_age(now)
            if bad is not None:
                raise bad
        return out


# --------------------------------------------------------------------------- OpenCV
# cv2.VideoCapture timeouts for a stream (FFmpeg: the interrupt callback; its default is
# 30 s for both): opening may take a TCP connect and the format probe; a stream that goes
# silent with its connection open is given up after the read timeout and reopened with
# back-off, so a dropout is reported (camera.max_frame_age_s) and the source reconnects
# promptly. A few frame periods of a slow camera still fit.
STREAM_OPEN_TIMEOUT_MS = 2000
STREAM_READ_TIMEOUT_MS = 1000


class OpenCVCamera(Camera):
    """``cv2.VideoCapture`` on ``camera.source`` = opencv (device) | file | stream.

    A capture thread reads continuously and keeps only the newest frame. Each frame is
    stamped with ``time.monotonic()`` on arrival (``t_delivered_s``); ``t_capture_s`` comes
    from the arrival times through ``CaptureClock`` (the lower envelope on the nominal frame
    period: the file's FPS, else ``camera.rate_hz``; <= arrival - ``latency_s``, strictly
    increasing). Grey and BGRA images are converted to BGR; an image of the wrong size or
    type is refused (``stats.bad_frames``, its reason in ``stats.last_error``), which
    ``read`` does not raise: frames that keep being refused end as a dropout naming why.

    A file (or an image sequence such as ``frames/%03d.png``) is paced at its FPS (else
    ``camera.rate_hz``) and rewinds when ``loop``; without loop it ends and ``read``
    raises CameraDropoutError ("end of file") once the last frame is older than
    ``max_frame_age_s``. A live source (device, stream):

    * is opened with ``CAP_PROP_BUFFERSIZE`` = 1 (device) or open/read timeouts (stream,
      ``STREAM_*_TIMEOUT_MS``) in the constructor's params, where the backend takes them;
    * after each (re)connect discards the frames of ``SETTLE_S`` (the backlog a backend
      buffers while opening arrives 0.1-0.2 s late and must not reach the loop);
    * drops a frame byte-identical to the previous one (a sensor repeating images: a bad
      frame, reason "duplicate frame");
    * an MJPEG stream is read as its JPEG packets and decoded here, so a resolution
      change mid-run is seen (and refused: OpenCV's FFmpeg backend converts every decoded
      picture into a buffer of the size it opened with, in ``retrieveFrame``).

    A failing read, a backend exception (``cv2.error`` from the driver or decoder) or any
    error in the capture thread releases the capture and reopens it with back-off (a file
    without loop ends); the thread itself never dies before ``disconnect()``. A delivered
    rate more than ``RATE_TOLERANCE`` off ``camera.rate_hz`` over a ``RATE_WINDOW_S``
    window is reported once (``take_notices``). ``now_s`` passed to ``read`` must be on the
    ``time.monotonic`` clock."""

    RECONNECT_BACKOFF_S = (0.1, 0.2, 0.5, 1.0, 2.0)
    SETTLE_S = 0.4             # frames discarded after each (re)connect of a live source
    RATE_WINDOW_S = 2.0        # delivered rate measured over this
    RATE_TOLERANCE = 0.10      # reported beyond this fraction off camera.rate_hz ...
    RATE_CLEAR = 0.05          # ... and re-armed once back within this
    RETUNE = 0.01              # CaptureClock takes the measured period beyond this
    DEJITTER_WINDOW_S = 0.5    # CaptureClock's history
    DISCONNECT_JOIN_S = 3.0    # disconnect() waits this long for the capture thread

    def __init__(self, cfg: RigConfig) -> None:
        super().__init__(cfg)
        self.source = cfg.camera.source
        if isinstance(self.source, SimSource):
            raise CameraConnectionError("OpenCVCamera: camera.source.type is 'sim'; "
                                        "use SimCamera / open_camera")
        self._live = not isinstance(self.source, FileSource)
        self._cap = None
        self._raw_jpeg = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._slot: Frame | None = None
        self._seq = 0
        self._returned_seq = -1
        self._t_connect: float | None = None
        self._period_s = cfg.camera.frame_period_s
        self._clock = self._new_clock(self._period_s)
        self._rate = DeliveryRate(self.RATE_WINDOW_S)
        self._rate_off = False
        self._settle_until = -math.inf
        self._prev_img: np.ndarray | None = None
        self._due = 0.0
        self._failures = 0
        self._rewound = False
        self._loss: str | None = None
        self._error_told = False
        self.ended = False

    def __repr__(self) -> str:
        return f"OpenCVCamera({self._describe()})"

    def _describe(self) -> str:
        s = self.source
        if isinstance(s, OpenCVSource):
            return f"device {s.device}"
        if isinstance(s, FileSource):
            return f"file '{s.path}'"
        assert isinstance(s, StreamSource)
        return f"stream '{s.url}'"

    @property
    def is_connected(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ---- opening
    def _new_clock(self, period_s: float) -> CaptureClock:
        n = max(4, round(self.DEJITTER_WINDOW_S / period_s))
        return CaptureClock(period_s, self.cfg.camera.latency_s, window=n)

    def _open(self):
        """A ``cv2.VideoCapture`` that is open, or None. A live source gets its params
        (``_capture_params``) in the constructor; a backend that refuses them (OpenCV then
        fails the open) is opened without and given what it takes through ``set``."""
        import cv2

        s = self.source
        self._raw_jpeg = False
        if isinstance(s, FileSource):
            cap = cv2.VideoCapture(s.path)
        else:
            target = s.device if isinstance(s, OpenCVSource) else s.url
            params = self._capture_params()
            cap = cv2.VideoCapture(target, cv2.CAP_ANY, params)
            if not cap.isOpened():
                cap.release()
                cap = cv2.VideoCapture(target, cv2.CAP_ANY)
                if cap.isOpened():
                    for prop, value in zip(params[::2], params[1::2], strict=True):
                        cap.set(prop, value)
        if not cap.isOpened():
            cap.release()
            return None
        if isinstance(s, OpenCVSource):
            cam = self.cfg.camera
            if s.fourcc is not None:  # before the size: the format decides what sizes exist
                cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*s.fourcc))
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, cam.width_px)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cam.height_px)
            cap.set(cv2.CAP_PROP_FPS, cam.rate_hz)
        elif isinstance(s, StreamSource) and _fourcc(cap.get(cv2.CAP_PROP_FOURCC)) == "MJPG":
            cap = self._raw_jpeg_capture(cap)
        return cap

    def _raw_jpeg_capture(self, cap):
        """An MJPEG stream read as its JPEG packets, decoded by ``_grab`` (the backend
        would convert a picture of another size into its buffer of the opened size: the
        change would go unseen). Kept only when the first packet decodes; otherwise the
        stream is reopened for the backend's own decoding."""
        import cv2

        if cap.set(cv2.CAP_PROP_FORMAT, -1):
            ok, pkt = cap.read()
            if ok and pkt is not None and cv2.imdecode(
                    np.asarray(pkt).reshape(-1), cv2.IMREAD_UNCHANGED) is not None:
                self._raw_jpeg = True
                return cap
        cap.release()
        cap = cv2.VideoCapture(self.source.url, cv2.CAP_ANY, self._capture_params())
        return cap if cap.isOpened() else None

    def _capture_params(self) -> list[int]:
        """The ``cv2.VideoCapture(target, apiPreference, params)`` pairs of a live source:
        a one-frame driver queue (a device: V4L2 takes it), or the open/read timeouts (a
        stream: FFmpeg takes them; its default is 30 s)."""
        import cv2

        if isinstance(self.source, OpenCVSource):
            return [cv2.CAP_PROP_BUFFERSIZE, 1]
        return [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, STREAM_OPEN_TIMEOUT_MS,
                cv2.CAP_PROP_READ_TIMEOUT_MSEC, STREAM_READ_TIMEOUT_MS]

    def _grab(self, cap) -> tuple[bool, Any]:
        """(ok, image) of the next frame; an MJPEG packet that does not decode is an
        image of None (refused as a bad frame)."""
        ok, img = cap.read()
        if ok and img is not None and self._raw_jpeg:
            import cv2

            img = cv2.imdecode(np.asarray(img).reshape(-1), cv2.IMREAD_UNCHANGED)
        return bool(ok), img

    def _opened(self, t: float) -> None:
        """Per (re)connect: a new phase and rate window, the settle period."""
        self._clock.reset()
        self._rate.reset()
        self._prev_img = None
        self._rewound = False
        self._settle_until = t + self.SETTLE_S if self._live else -math.inf
        self._due = t + self._period_s

    def connect(self) -> None:
        if self.is_connected:
            return
        import cv2

        src = self.source
        if isinstance(src, FileSource) and "%" not in src.path and not Path(src.path).is_file():
            raise CameraConnectionError(
                f"camera.source.path: no such video file: '{self.source.path}'")
        try:
            cap = self._open()
        except Exception as err:
            raise CameraConnectionError(f"camera.source: cannot open {self._describe()}: "
                                        f"{type(err).__name__}: {err}") from None
        if cap is None:
            raise CameraConnectionError(f"camera.source: cannot open {self._describe()}")
        try:
            ok, img = self._grab(cap)
        except Exception as err:
            cap.release()
            raise CameraConnectionError(f"camera.source: {self._describe()} opened but "
                                        f"reading failed: {type(err).__name__}: {err}") from None
        if not ok or img is None:
            cap.release()
            raise CameraConnectionError(
                f"camera.source: {self._describe()} opened but delivered no frame")
        img = to_bgr(img)
        try:
            validate_image(img, self.cfg.camera.height_px, self.cfg.camera.width_px)
        except CameraFrameError as err:
            cap.release()
            raise CameraFrameError(f"{self._describe()}: {err}") from None
        fps = cap.get(cv2.CAP_PROP_FPS) if isinstance(self.source, FileSource) else 0.0
        period = 1.0 / fps if fps and fps > 0 else self.cfg.camera.frame_period_s
        if period != self._period_s:
            self._period_s, self._clock = period, self._new_clock(period)
        self._cap = cap
        self._stop = stop = threading.Event()  # per connection: a stale thread keeps its own
        # the last connection's unread frame is not news, and the age counts from this one
        with self._lock:
            self._slot = None
        self._last_fresh_s = None
        self.ended = False
        self._loss = None
        self._failures = 0
        self._t_connect = t = time.monotonic()
        self._opened(t)
        self._accept(img, t)  # a live source's first frame only primes the duplicate check
        self._thread = threading.Thread(target=self._run, args=(stop,),
                                        name=f"camera-{self._describe()}", daemon=True)
        self._thread.start()

    def disconnect(self) -> None:
        """Stop the capture thread and release the capture. A thread still blocked in
        the backend after ``DISCONNECT_JOIN_S`` releases it itself when that read returns
        (releasing it under the read crashes the process)."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=self.DISCONNECT_JOIN_S)
            if thread.is_alive():
                log.warning("%s: the capture thread is blocked in the backend; it releases "
                            "the capture when the read returns", self)
                self._cap = None
                return
        cap, self._cap = self._cap, None
        if cap is not None:
            with contextlib.suppress(Exception):
                cap.release()

    # ---- the capture thread
    def _run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                self._step(stop)
            except Exception as err:  # never let the thread die: it would never come back
                if stop.is_set():
                    break
                try:
                    self._lose(f"capture thread error: {type(err).__name__}: {err}")
                except Exception:  # last resort, keep the thread alive
                    self._cap = None
                stop.wait(0.05)

    def _step(self, stop: threading.Event) -> None:
        """One turn of the capture thread: reopen, or read one frame and deliver it."""
        if self.ended:
            stop.wait(0.05)
            return
        cap = self._cap
        if cap is None:
            self._reopen(stop)
            return
        try:
            ok, img = self._grab(cap)
        except Exception as err:  # cv2.error from the driver / decoder
            if not self._abandoned(stop, cap):
                self._lose(f"backend error: {type(err).__name__}: {err}")
            return
        if self._abandoned(stop, cap):
            return
        if not ok:
            if isinstance(self.source, FileSource):
                if self.source.loop and not self._rewound:
                    import cv2

                    cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    self._rewound = True
                    return
                self.ended = True
                self._set_loss("end of file")
                return
            self._lose("read failed")
            return
        self._rewound = False
        if isinstance(self.source, FileSource):  # pace at the file's frame rate (bad too)
            if stop.wait(max(0.0, self._due - time.monotonic())):
                return
            self._due = max(self._due + self._period_s, time.monotonic() - self._period_s)
        self._accept(img, time.monotonic())

    def _set_loss(self, reason: str) -> None:
        self._loss = reason
        self.stats.loss_reason = f"{self._describe()}: {reason}"

    def _lose(self, cause: str) -> None:
        """The capture failed: release it and reopen with back-off (a file without loop
        ends). A backend error is reported once per episode (``take_notices``)."""
        cap, self._cap = self._cap, None
        if cap is not None:
            with contextlib.suppress(Exception):  # a broken capture may refuse even this
                cap.release()
        if isinstance(self.source, FileSource) and not self.source.loop:
            self.ended = True
            self._set_loss(f"{cause}; the file ends here")
        else:
            self._set_loss(f"{cause}; reconnecting")
        if not self._error_told and not cause.startswith("read failed"):
            self._error_told = True  # until frames flow again
            self._notify(f"{self}: {self._loss}")

    def _abandoned(self, stop: threading.Event, cap) -> bool:
        """Disconnected while this thread was in the backend: release the capture it
        was reading (``disconnect`` leaves that to the thread when it timed out waiting)
        and stop touching the camera, which may be connected again meanwhile."""
        if not stop.is_set():
            return False
        with contextlib.suppress(Exception):
            cap.release()
        if self._cap is cap:
            self._cap = None
        return True

    def _reopen(self, stop: threading.Event) -> None:
        delay = self.RECONNECT_BACKOFF_S[min(self._failures, len(self.RECONNECT_BACKOFF_S) - 1)]
        self._failures += 1
        if stop.wait(delay):
            return
        cap = self._open()
        if cap is None:
            return
        if stop.is_set():  # disconnected while opening
            cap.release()
            return
        self._cap = cap
        self.stats.reconnects += 1
        self._opened(time.monotonic())

    # ---- per frame (capture thread)
    def _accept(self, img: Any, t: float) -> bool:
        """Convert, check and deliver one image that arrived at ``t``; False when it was
        refused (bad, duplicate) or discarded (settling)."""
        cam = self.cfg.camera
        img = to_bgr(img)
        try:
            if img is None:
                raise CameraFrameError("camera frame: the image does not decode")
            validate_image(img, cam.height_px, cam.width_px)
        except CameraFrameError as err:
            self._refuse(str(err))
            return False
        self._failures = 0
        if t < self._settle_until:  # the backlog of a (re)connect
            self._prev_img = img
            self.stats.dropped += 1
            return False
        if self._live:
            if self._prev_img is not None and same_image(img, self._prev_img):
                self.stats.duplicates += 1
                self._refuse("duplicate frame (byte-identical to the previous one)")
                return False
            self._prev_img = img
        rate = self._rate.add(t)
        if rate is not None:
            self._check_rate(rate)
        t_cap = self._clock.estimate(t)
        self._loss = None
        self._error_told = False
        with self._lock:
            if self._slot is not None and self._slot.seq > self._returned_seq:
                self.stats.dropped += 1  # overwritten unread: newest frame wins
            self._slot = Frame(image=img, t_capture_s=t_cap, seq=self._seq, t_delivered_s=t)
            self._seq += 1
        return True

    def _refuse(self, reason: str) -> None:
        self.stats.bad_frames += 1
        self.stats.last_error = f"{self._describe()}: {reason}"
        self._set_loss(f"frames refused: {reason}")

    def _check_rate(self, rate: RateWindow) -> None:
        """A measured window: report a delivered rate off ``camera.rate_hz`` once per
        episode; retune the CaptureClock to a camera period measured off its own."""
        self.stats.measured_rate_hz = rate.delivered_hz
        want = self.cfg.camera.rate_hz
        off = rate.delivered_hz / want - 1.0
        if abs(off) > self.RATE_TOLERANCE and not self._rate_off:
            self._rate_off = True
            head = (f"{self}: delivers {rate.delivered_hz:.1f} frames/s over "
                    f"{self.RATE_WINDOW_S:g} s but camera.rate_hz = {want:g} Hz "
                    f"({off * 100:+.0f} %)")
            dup = (f"; {self.stats.duplicates} duplicate frames dropped so far"
                   if self.stats.duplicates else "")
            if abs(rate.camera_hz / want - 1.0) <= self.RATE_TOLERANCE:
                lost = 1.0 - rate.delivered_hz / rate.camera_hz
                self._notify(f"{head}: the camera runs at {rate.camera_hz:.1f} Hz but "
                             f"{lost * 100:.0f} % of its frames are lost{dup}")
            else:
                self._notify(f"{head}{dup}: set camera.rate_hz to the camera's real rate "
                             f"(tracking, prediction and hit timing use it)")
        elif abs(off) < self.RATE_CLEAR:
            self._rate_off = False
        if abs(rate.camera_hz * self._clock.period_s - 1.0) > self.RETUNE:
            self._clock = self._new_clock(1.0 / rate.camera_hz)

    # ---- reading (caller's thread)
    def _now(self, now_s: float | None) -> float:
        return time.monotonic() if now_s is None else float(now_s)

    def _connected_at(self) -> float | None:
        if self._t_connect is None:
            return None
        return self._t_connect + (self.SETTLE_S if self._live else 0.0)

    def _loss_reason(self) -> str | None:
        return self._loss

    def _read_newest(self, now_s: float) -> Frame | None:
        with self._lock:
            slot = self._slot
        if slot is None or slot.seq <= self._returned_seq:
            return None
        self._returned_seq = slot.seq
        return slot


def _fourcc(value: float) -> str:
    v = int(value)
    return "".join(chr((v >> (8 * i)) & 0xFF) for i in range(4))


# --------------------------------------------------------------------------- factory
def open_camera(cfg: RigConfig, scene: SceneSource | None = None) -> Camera:
    """The camera ``cfg.camera.source`` names (not yet connected). The simulated camera
    needs the scene it looks at; its seed is ``sim.seed``."""
    src = cfg.camera.source
    if isinstance(src, SimSource):
        if scene is None:
            raise CameraConnectionError("camera.source.type = 'sim' needs a SceneSource "
                                        "(the simulated ball and robot)")
        return SimCamera(cfg, scene, seed=cfg.sim.seed)
    return OpenCVCamera(cfg)
