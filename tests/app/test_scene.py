"""app/scene.py: nodes created once, updated from telemetry, hit/miss markers fade."""

from __future__ import annotations

import time

import numpy as np
import pytest
from app_helpers import free_port

from app.scene import N_MARKS, Scene
from core.config import load_config
from core.telemetry import HitEvent, ImpactRec, Mode, Telemetry


@pytest.fixture
def scene():
    s = Scene(load_config(), port=free_port(), rate_hz=1000.0, fade_s=0.3)
    s._stop.set()  # drive update() by hand
    yield s
    s.close()


def test_telemetry_moves_the_paddle_and_draws_the_prediction(scene):
    tel = Telemetry(seq=1, t_s=10.0, mode=Mode.KALMAN, trace_id=3,
                    ball_xyz_robot=(0.1, 1.5, 0.2), robot_xyz=(0.2, 0.0, 0.3),
                    setpoint_xyz=(0.25, 0.0, 0.3), lens_xyz=(0.2, 0.0, 0.42),
                    impact=ImpactRec(x_m=0.3, z_m=0.25, t_s=10.2),
                    predicted_path=[(0.1, 1.5, 0.2), (0.2, 0.7, 0.25), (0.3, 0.0, 0.25)],
                    bounces=[(0.15, 1.0, -0.13)])
    scene.on_message("telemetry", "", tel)
    scene.on_message("telemetry", "", tel.model_copy(update={"seq": 2,
                                                             "ball_xyz_robot": (0.1, 1.4, 0.2)}))
    scene.update()
    assert np.allclose(scene.paddle.position, (0.2, 0.0, 0.3))
    assert np.allclose(scene.camera.position, (0.2, 0.0, 0.42))
    assert scene.ball.visible and np.allclose(scene.ball.position, (0.1, 1.4, 0.2))
    assert scene.trace.visible and len(scene.trace.points) == 2  # both measurements
    assert scene.path.visible and scene.path.points.shape == (2, 2, 3)
    assert scene.impact.visible and np.allclose(scene.impact.position, (0.3, 0.0, 0.25))
    assert scene.impact_label.text == "impact in 200 ms"
    assert scene.bounces.visible
    # the loop still holding that prediction 5 s on: said as past, not "in -4800 ms"
    scene.on_message("telemetry", "", tel.model_copy(update={"seq": 5, "t_s": 15.0}))
    scene.update()
    assert scene.impact_label.text == "last impact, 4.8 s ago"
    # a new trace starts a new set of measurements, with the images that built it first
    scene.on_message("telemetry", "", tel.model_copy(update={
        "seq": 3, "trace_id": 4, "backlog_xyz_robot": [(0.0, 2.0, 0.1), (0.05, 1.8, 0.15)]}))
    scene.update()
    assert len(scene.trace.points) == 3
    assert np.allclose(scene.trace.points[0], (0.0, 2.0, 0.1), atol=1e-3)
    # no ball, no impact: hidden
    scene.on_message("telemetry", "", Telemetry(seq=4, t_s=11.0, mode=Mode.IDLE))
    scene.update()
    assert not scene.ball.visible and not scene.impact.visible and not scene.path.visible


def test_hit_and_miss_markers_fade_out(scene, monkeypatch):
    from types import SimpleNamespace

    import app.scene

    clock = [100.0]  # the scene's monotonic clock, stepped by hand (fade_s = 0.3)
    monkeypatch.setattr(app.scene, "time",
                        SimpleNamespace(monotonic=lambda: clock[0], sleep=time.sleep))
    scene.on_message("hit", "", HitEvent(ball_id=1, t_cross_s=1.0, hit=True, dx_m=0.01,
                                         dz_m=0.02, mode=Mode.KALMAN))
    scene.on_message("hit", "", HitEvent(ball_id=2, t_cross_s=2.0, hit=False, dx_m=0.3,
                                         dz_m=0.0, mode=Mode.KALMAN))
    scene.update()
    (h0, l0, _), (h1, l1, _) = scene._marks[0], scene._marks[1]
    assert h0.visible and l0.text == "hit" and tuple(h0.color) == (0, 200, 0)
    assert h1.visible and l1.text == "miss 30 cm" and tuple(h1.color) == (220, 0, 0)
    clock[0] += 0.15
    scene.update()
    assert h0.opacity == pytest.approx(0.5) and h0.visible
    clock[0] += 0.25
    scene.update()
    assert not h0.visible and not h1.visible
    assert len(scene._marks) == N_MARKS  # a fixed pool, reused


def test_scene_is_read_only():
    # viser has no authentication: the scene must offer no GUI controls
    import inspect

    import app.scene as mod

    assert "add_gui_" not in inspect.getsource(mod)


def test_the_reference_markers_are_shown_when_the_product_uses_them():
    cfg = load_config()
    s = Scene(cfg, port=free_port(), rate_hz=1000.0)
    s._stop.set()
    assert s.reference_markers == []
    s.close()
    cfg.reference.enabled = True
    s = Scene(cfg, port=free_port(), rate_hz=1000.0)
    s._stop.set()
    try:
        assert [tuple(m.position) for m in s.reference_markers] == \
            [pytest.approx(p) for p in cfg.reference.markers_xyz_m]
    finally:
        s.close()
