"""Camera sources: the simulated delay line, the OpenCV backends on a real video file."""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.config import FileSource, OpenCVSource, RigConfig, StreamSource
from core.io.cameras import (
    Camera,
    CameraConnectionError,
    CameraDropoutError,
    CameraError,
    CameraFrameError,
    OpenCVCamera,
    SceneSource,
    SimCamera,
    StaticScene,
    open_camera,
    validate_image,
)
from core.sim.camera import project_point


class FlyingBall:
    """A ball moving toward the camera at constant velocity, a fixed lens."""

    lens = np.array([0.0, 0.0, 0.12])
    v = np.array([0.0, -4.0, 0.0])

    def ball_at(self, t_s: float):
        return np.array([0.0, 2.5, 0.12]) + self.v * t_s, self.v

    def lens_at(self, t_s: float) -> np.ndarray:
        return self.lens


def quiet(cfg: RigConfig) -> RigConfig:
    fx = cfg.sim.camera
    fx.noise_sigma = fx.flicker_amplitude = fx.occlusion_rate = fx.distractor_rate = 0.0
    fx.motion_blur = False
    fx.render_background = False
    return cfg


# ----------------------------------------------------------------------------- sim
def test_sim_camera_delivers_after_latency(rig: RigConfig) -> None:
    cam = SimCamera(quiet(rig), FlyingBall(), seed=0)
    assert isinstance(FlyingBall(), SceneSource)
    lat, period = rig.camera.latency_s, rig.camera.frame_period_s
    with cam:
        assert cam.poll(lat - 1e-3) == []  # nothing can arrive before one latency
        frames = cam.poll(lat + 2.5 * period)
        assert [f.seq for f in frames] == [0, 1, 2]
        for f in frames:
            assert f.t_capture_s == pytest.approx(f.seq * period)
            assert f.t_delivered_s - f.t_capture_s >= lat - 1e-12
            assert f.t_delivered_s <= lat + 2.5 * period
        assert cam.poll(lat + 2.6 * period) == []  # not returned twice
        assert [f.seq for f in cam.poll(lat + 3.0 * period)] == [3]


def test_sim_camera_renders_the_scene_at_capture_time(rig: RigConfig) -> None:
    scene = FlyingBall()
    cam = SimCamera(quiet(rig), scene, seed=0)
    with cam:
        f = cam.read(0.5)
    assert f is not None
    t = f.t_capture_s
    assert t == pytest.approx((0.5 - rig.camera.latency_s) // rig.camera.frame_period_s
                              * rig.camera.frame_period_s)
    col, row = project_point(scene.ball_at(t)[0] - scene.lens, rig.camera)
    hsv = cv2.cvtColor(f.image, cv2.COLOR_BGR2HSV)
    rows, cols = np.nonzero(cv2.inRange(hsv, (0, 150, 70), (25, 255, 255)))
    assert abs(cols.mean() - col) < 0.5 and abs(rows.mean() - row) < 0.5
    tr = cam.truth_for(f.seq)
    assert tr is not None and tr.visible


def test_sim_read_newest_frame_wins(rig: RigConfig) -> None:
    cam = SimCamera(quiet(rig), FlyingBall(), seed=0)
    cam.connect()
    f = cam.read(1.0)
    # newest deliverable at 1.0 s: capture (1.0 - 0.135) -> frame 43
    assert f.seq == 43
    assert cam.stats.dropped == 43
    assert cam.read(1.0) is None
    assert cam.read(1.01) is None  # frame 44 is delivered at 0.88 + 0.135 = 1.015 s
    assert cam.read(1.02).seq == 44
    assert cam.stats.delivered == 2
    cam.disconnect()


def test_sim_camera_deterministic(rig: RigConfig) -> None:
    rig.sim.camera.occlusion_rate = 0.3
    a = SimCamera(rig, FlyingBall(), seed=5)
    b = SimCamera(rig, FlyingBall(), seed=5)
    with a, b:
        fa = a.poll(0.4)
        fb = [b.read(t) for t in np.arange(0.135, 0.4001, 0.02)]
    fb = [f for f in fb if f is not None]
    assert [f.seq for f in fa] == [f.seq for f in fb]
    assert all(np.array_equal(x.image, y.image) for x, y in zip(fa, fb, strict=True))


def test_sim_dropout_raised_after_max_age(rig: RigConfig) -> None:
    cam = SimCamera(quiet(rig), FlyingBall(), seed=0)
    cam.inject_dropout(0.2, 5.0)
    with cam:
        last = cam.poll(0.2 + rig.camera.latency_s)[-1]
        assert last.t_capture_s < 0.2
        assert cam.read(last.t_delivered_s + 0.3) is None  # late, but not yet too old
        with pytest.raises(CameraDropoutError, match="max_frame_age_s"):
            cam.read(last.t_delivered_s + rig.camera.max_frame_age_s + 0.05)
        # frames flow again after the dropout window
        f = cam.read(5.0 + rig.camera.latency_s + 0.001)
        assert f is not None and f.t_capture_s >= 5.0


def test_sim_refuses_reads_when_disconnected_and_needs_sim_time(rig: RigConfig) -> None:
    cam = SimCamera(rig, FlyingBall())
    with pytest.raises(CameraConnectionError, match="not connected"):
        cam.read(0.5)
    cam.connect()
    with pytest.raises(CameraError, match="now_s"):
        cam.read()
    cam.read(0.5)
    with pytest.raises(CameraError, match="backwards"):
        cam.read(0.4)
    cam.disconnect()
    assert not cam.is_connected


def test_sim_start_time_and_static_scene(rig: RigConfig) -> None:
    cam = SimCamera(quiet(rig), StaticScene(np.array([0, 0, 0.12]), None), t_start_s=10.0)
    with cam:
        assert cam.poll(10.0) == []
        fr = cam.poll(10.0 + rig.camera.latency_s + 0.001)
        assert [f.seq for f in fr] == [500]


def test_open_camera_factory(rig: RigConfig, tmp_path: Path) -> None:
    with pytest.raises(CameraConnectionError, match="SceneSource"):
        open_camera(rig)
    assert isinstance(open_camera(rig, FlyingBall()), SimCamera)
    rig.camera.source = FileSource(type="file", path=str(tmp_path / "x.avi"))
    cam = open_camera(rig)
    assert isinstance(cam, OpenCVCamera) and isinstance(cam, Camera)


def test_validate_image_names_the_problem() -> None:
    with pytest.raises(CameraFrameError, match=r"expected 480x640x3 uint8 BGR.*got 240x320x3"):
        validate_image(np.zeros((240, 320, 3), np.uint8), 480, 640)
    with pytest.raises(CameraFrameError, match="float64"):
        validate_image(np.zeros((480, 640, 3)), 480, 640)
    with pytest.raises(CameraFrameError, match="numpy array"):
        validate_image(None, 480, 640)


# ----------------------------------------------------------------------------- OpenCV
def write_video(path: Path, n: int, fps: float = 50.0, size=(640, 480)) -> None:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert w.isOpened()
    for i in range(n):
        img = np.full((size[1], size[0], 3), 30, np.uint8)
        cv2.circle(img, (40 + 10 * i, 200), 20, (20, 110, 240), -1)
        w.write(img)
    w.release()


def file_rig(rig: RigConfig, path: Path, loop: bool) -> RigConfig:
    rig.camera.source = FileSource(type="file", path=str(path), loop=loop)
    rig.camera.max_frame_age_s = 0.3
    return rig


def test_opencv_file_frames_paced_and_newest(rig: RigConfig, tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    write_video(path, 10, fps=50.0)
    cam = OpenCVCamera(file_rig(rig, path, loop=True))
    with cam:
        assert cam.is_connected
        seqs, caps, t0 = [], [], time.monotonic()
        while time.monotonic() - t0 < 0.5:
            f = cam.read()
            if f is not None:
                assert f.image.shape == (480, 640, 3) and f.image.dtype == np.uint8
                # capture = arrival - latency, or earlier (CaptureClock takes the jitter out)
                assert f.t_delivered_s - f.t_capture_s >= rig.camera.latency_s - 1e-9
                seqs.append(f.seq)
                caps.append(f.t_capture_s)
            time.sleep(0.005)
    assert not cam.is_connected
    assert seqs == sorted(set(seqs))  # strictly newer each time
    assert all(b > a for a, b in itertools.pairwise(caps))  # capture times increase
    # paced at the file's 50 fps (looping): ~25 frames in 0.5 s, not hundreds
    assert 10 <= seqs[-1] <= 40


def test_opencv_file_without_loop_drops_out(rig: RigConfig, tmp_path: Path) -> None:
    path = tmp_path / "short.avi"
    write_video(path, 5, fps=50.0)
    cam = OpenCVCamera(file_rig(rig, path, loop=False))
    cam.connect()
    try:
        got, t0 = 0, time.monotonic()
        with pytest.raises(CameraDropoutError, match=r"no fresh frame.*end of file"):
            while time.monotonic() - t0 < 3.0:
                if cam.read() is not None:
                    got += 1
                time.sleep(0.01)
        assert cam.ended
        assert 1 <= got <= 5
        assert time.monotonic() - t0 >= rig.camera.max_frame_age_s
    finally:
        cam.disconnect()


def test_opencv_wrong_size_file_refused(rig: RigConfig, tmp_path: Path) -> None:
    path = tmp_path / "small.avi"
    write_video(path, 3, size=(320, 240))
    cam = OpenCVCamera(file_rig(rig, path, loop=True))
    with pytest.raises(CameraFrameError, match=r"expected 480x640x3.*got 240x320x3"):
        cam.connect()
    assert not cam.is_connected


def test_opencv_bad_sources_refused_clearly(rig: RigConfig, tmp_path: Path) -> None:
    rig.camera.source = FileSource(type="file", path=str(tmp_path / "missing.avi"))
    with pytest.raises(CameraConnectionError, match="no such video file"):
        OpenCVCamera(rig).connect()
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"this is not a video")
    rig.camera.source = FileSource(type="file", path=str(junk))
    with pytest.raises(CameraConnectionError, match=r"junk\.avi"):
        OpenCVCamera(rig).connect()
    rig.camera.source = StreamSource(type="stream", url=str(tmp_path / "nope.mjpg"))
    with pytest.raises(CameraConnectionError, match="stream"):
        OpenCVCamera(rig).connect()
    rig.camera.source = OpenCVSource(type="opencv", device=57)
    with pytest.raises(CameraConnectionError, match="device 57"):
        OpenCVCamera(rig).connect()
    cam = OpenCVCamera(rig)
    with pytest.raises(CameraConnectionError, match="not connected"):
        cam.read()


def test_sim_calibration_target_replaces_the_scene(rig: RigConfig) -> None:
    from core.sim.camera import optical_axis_pixel
    from core.sim.scene_objects import render_markers

    scene = FlyingBall()
    cam = SimCamera(rig, scene)
    marker = scene.lens + np.array([0.0, 2.0, 0.0])  # straight ahead of the lens
    cam.set_target(lambda t, lens: render_markers(rig, marker[None, :], lens)[0])
    with cam:
        f = cam.read(0.3)
        g = np.maximum(f.image[..., 0].astype(float) - 40, 0)
        rows, cols = np.indices(g.shape)
        col, row = optical_axis_pixel(rig.camera)
        assert (g * cols).sum() / g.sum() == pytest.approx(col, abs=0.2)
        assert (g * rows).sum() / g.sum() == pytest.approx(row, abs=0.2)
        cam.set_target(None)
        f2 = cam.read(0.4)
        assert f2.image.std() > 10  # the room is back


def test_sim_poll_refuses_one_bad_frame_and_keeps_the_rest(rig: RigConfig) -> None:
    """One malformed image (here from the calibration-target hook) is refused on its own:
    the good frames of the same poll are returned and the next poll is not blocked."""
    quiet(rig)
    cam = SimCamera(rig, FlyingBall())
    good = np.zeros((rig.camera.height_px, rig.camera.width_px, 3), np.uint8)
    bad_k = 10
    cam.set_target(lambda t, _lens: good[..., 0] if round(t * rig.camera.rate_hz) == bad_k
                   else good)
    with cam:
        t = rig.camera.latency_s + 8 * rig.camera.frame_period_s + 1e-6
        first = cam.poll(t)
        t += 4 * rig.camera.frame_period_s        # one poll spans frames 9 .. 12
        frames = cam.poll(t)
        seqs = [f.seq for f in frames]
        assert bad_k not in seqs and seqs == [9, 11, 12]
        assert cam.stats.bad_frames == 1 and "expected 480x640x3" in cam.stats.last_error
        t += rig.camera.frame_period_s
        assert [f.seq for f in cam.poll(t)] == [13]
    assert [f.seq for f in first][-1] == 8
    assert cam.stats.delivered == len(first) + 4


def test_sim_poll_with_only_a_bad_frame_raises_it(rig: RigConfig) -> None:
    quiet(rig)
    cam = SimCamera(rig, FlyingBall())
    cam.set_target(lambda t, _lens: np.zeros((4, 4), np.uint8))
    with cam, pytest.raises(CameraFrameError, match="expected 480x640x3"):
        cam.poll(rig.camera.latency_s + 1e-6)


def test_opencv_stream_that_fails_is_reopened(rig: RigConfig, tmp_path: Path) -> None:
    """A stream whose reads fail (here: a file opened as a stream URL reaching its end) is
    released and reopened with back-off; frames flow again."""
    path = tmp_path / "stream.avi"
    write_video(path, 3)
    rig.camera.source = StreamSource(type="stream", url=str(path))
    cam = OpenCVCamera(rig)
    cam.SETTLE_S = 0.0  # the 3 frames of each reopen come at once: none would be left
    with cam:
        t0, seqs = time.monotonic(), []
        while time.monotonic() - t0 < 2.0 and cam.stats.reconnects < 2:
            f = cam.read()
            if f is not None:
                seqs.append(f.seq)
            time.sleep(0.005)
        assert cam.stats.reconnects >= 2
        assert "read failed; reconnecting" in (cam.stats.loss_reason or "")
    assert len(seqs) >= 2 and seqs == sorted(set(seqs))
