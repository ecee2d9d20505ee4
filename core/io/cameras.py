"""Camera sources behind one small interface (lerobot-style lifecycle).

``Camera`` owns the policy once for every backend (python-can's ``BusABC.recv`` pattern):
refuse reads while disconnected, validate the image (HxWx3 uint8 BGR as configured), and
raise ``CameraDropoutError`` when no fresh frame arrived within ``camera.max_frame_age_s``.
Backends only do the I/O (``_read_newest``):

* ``SimCamera``   renders the eye-in-hand camera (core.sim.camera) on *simulated* time:
  frame k is captured at ``t = k / rate_hz`` (rendered from the scene at that instant) and
  delivered at ``t + latency_s`` (a delay line). ``poll(now_s)`` returns every frame
  delivered since the last call; ``read(now_s)`` only the newest (older ones are dropped:
  "newest frame wins"). Deterministic from the seed.
* ``OpenCVCamera`` ``cv2.VideoCapture`` on a device index, a video file (paced at its FPS,
  optionally looping) or a stream URL; a capture thread keeps only the newest frame in a
  latest-frame slot and reconnects a device/stream that fails. Time = ``time.monotonic``.

``open_camera(cfg, scene)`` picks the backend from the discriminated ``camera.source``.
"""

from __future__ import annotations

import functools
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


@dataclass
class CameraStats:
    """Counters for the status page. dropped: frames overwritten before anyone read them
    (newest frame wins) or lost in a dropout; bad_frames: refused by validation."""

    delivered: int = 0
    dropped: int = 0
    bad_frames: int = 0
    reconnects: int = 0
    last_error: str | None = None


# --------------------------------------------------------------------------- base
class Camera(ABC):
    """Lifecycle: ``connect()`` / ``read()`` / ``disconnect()``, also as a context manager."""

    def __init__(self, cfg: RigConfig) -> None:
        self.cfg = cfg
        self.stats = CameraStats()
        self._last_fresh_s: float | None = None  # delivery time of the newest frame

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
            self._last_fresh_s = frame.t_delivered_s if frame.t_delivered_s is not None else now
            self.stats.delivered += 1
            return frame
        self._check_age(now)
        return None

    def _check_age(self, now: float) -> None:
        ref = self._last_fresh_s if self._last_fresh_s is not None else self._connected_at()
        if ref is None:
            return
        age = now - ref
        max_age = self.cfg.camera.max_frame_age_s
        if age > max_age:
            what = "last frame" if self._last_fresh_s is not None else "connecting"
            msg = (f"{self}: no fresh frame for {age:.3f} s since {what} "
                   f"(camera.max_frame_age_s = {max_age} s)")
            self.stats.last_error = msg
            raise CameraDropoutError(msg)

    # ---- backend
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
            self._last_fresh_s = f.t_delivered_s
            self.stats.delivered += 1
            out.append(f)
        self._k_next = max(self._k_next, k_new + 1)
        if not out:
            self._check_age(now)
            if bad is not None:
                raise bad
        return out


# --------------------------------------------------------------------------- OpenCV
class OpenCVCamera(Camera):
    """``cv2.VideoCapture`` on ``camera.source`` = opencv (device) | file | stream.

    A capture thread reads continuously and keeps only the newest frame (stamped with
    ``time.monotonic()`` on arrival; t_capture_s = arrival - latency_s, the configured
    capture-to-software delay). A file is paced at its FPS and rewinds when ``loop``;
    without loop it ends and ``read`` raises CameraDropoutError once the last frame is older
    than ``max_frame_age_s``. A device or stream that fails is reopened with back-off.
    ``now_s`` passed to ``read`` must be on the ``time.monotonic`` clock."""

    RECONNECT_BACKOFF_S = (0.1, 0.2, 0.5, 1.0, 2.0)

    def __init__(self, cfg: RigConfig) -> None:
        super().__init__(cfg)
        self.source = cfg.camera.source
        if isinstance(self.source, SimSource):
            raise CameraConnectionError("OpenCVCamera: camera.source.type is 'sim'; "
                                        "use SimCamera / open_camera")
        self._cap = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._slot: Frame | None = None
        self._seq = 0
        self._returned_seq = -1
        self._t_connect: float | None = None
        self._frame_error: str | None = None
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

    def _open(self):
        import cv2

        s = self.source
        if isinstance(s, OpenCVSource):
            cap = cv2.VideoCapture(s.device)
        elif isinstance(s, FileSource):
            cap = cv2.VideoCapture(s.path)
        else:
            cap = cv2.VideoCapture(s.url)
        if not cap.isOpened():
            cap.release()
            return None
        if isinstance(s, OpenCVSource):
            cam = self.cfg.camera
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, cam.width_px)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cam.height_px)
            cap.set(cv2.CAP_PROP_FPS, cam.rate_hz)
        return cap

    def connect(self) -> None:
        if self.is_connected:
            return
        import cv2

        if isinstance(self.source, FileSource) and not Path(self.source.path).is_file():
            raise CameraConnectionError(
                f"camera.source.path: no such video file: '{self.source.path}'")
        cap = self._open()
        if cap is None:
            raise CameraConnectionError(f"camera.source: cannot open {self._describe()}")
        ok, img = cap.read()
        if not ok or img is None:
            cap.release()
            raise CameraConnectionError(
                f"camera.source: {self._describe()} opened but delivered no frame")
        try:
            validate_image(img, self.cfg.camera.height_px, self.cfg.camera.width_px)
        except CameraFrameError as err:
            cap.release()
            raise CameraFrameError(f"{self._describe()}: {err}") from None
        fps = cap.get(cv2.CAP_PROP_FPS) if isinstance(self.source, FileSource) else 0.0
        self._period_s = 1.0 / fps if fps and fps > 0 else 1.0 / self.cfg.camera.rate_hz
        self._cap = cap
        self._stop.clear()
        self.ended = False
        self._t_connect = time.monotonic()
        self._put(img)
        self._thread = threading.Thread(target=self._run, name=f"camera-{self._describe()}",
                                        daemon=True)
        self._thread.start()

    def disconnect(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
        self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def _put(self, img: np.ndarray) -> None:
        t = time.monotonic()
        with self._lock:
            if self._slot is not None and self._slot.seq > self._returned_seq:
                self.stats.dropped += 1  # overwritten unread: newest frame wins
            self._slot = Frame(image=img, t_capture_s=t - self.cfg.camera.latency_s,
                               seq=self._seq, t_delivered_s=t)
            self._seq += 1

    def _run(self) -> None:
        import cv2

        is_file = isinstance(self.source, FileSource)
        due = time.monotonic() + self._period_s
        failures = 0
        cam = self.cfg.camera
        while not self._stop.is_set():
            if self.ended:
                self._stop.wait(0.05)
                continue
            cap = self._cap
            ok, img = (False, None) if cap is None else cap.read()
            if ok and img is not None:
                failures = 0
                try:
                    validate_image(img, cam.height_px, cam.width_px)
                except CameraFrameError as err:
                    with self._lock:
                        self._frame_error = str(err)
                        self.stats.bad_frames += 1
                        self.stats.last_error = str(err)
                else:
                    if is_file:  # pace at the file's frame rate
                        self._stop.wait(max(0.0, due - time.monotonic()))
                        due = max(due + self._period_s, time.monotonic() - self._period_s)
                    self._put(img)
                continue
            if is_file:
                if self.source.loop and failures == 0 and cap is not None:
                    cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    failures += 1
                    continue
                self.ended = True
                self.stats.last_error = f"{self._describe()}: end of file"
                continue
            # device / stream failed: reopen with back-off
            if cap is not None:
                cap.release()
                self._cap = None
            delay = self.RECONNECT_BACKOFF_S[min(failures, len(self.RECONNECT_BACKOFF_S) - 1)]
            failures += 1
            self.stats.last_error = f"{self._describe()}: read failed, reconnecting"
            if self._stop.wait(delay):
                break
            self._cap = self._open()
            if self._cap is not None:
                self.stats.reconnects += 1

    def _now(self, now_s: float | None) -> float:
        return time.monotonic() if now_s is None else float(now_s)

    def _connected_at(self) -> float | None:
        return self._t_connect

    def _read_newest(self, now_s: float) -> Frame | None:
        with self._lock:
            err, self._frame_error = self._frame_error, None
            slot = self._slot
        if err is not None:
            raise CameraFrameError(err)
        if slot is None or slot.seq <= self._returned_seq:
            return None
        self._returned_seq = slot.seq
        return slot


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
