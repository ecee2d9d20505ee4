"""The Viser 3-D scene of the rig, fed from loop telemetry (the only module that uses viser).

Nodes (robot frame = viser world; X right, Y toward the opponent, Z up) are created once in
``__init__`` and kept as handles; a scene thread applies the newest telemetry at most
``rate_hz`` inside ``server.atomic()`` (viser also coalesces: only the newest state of a
node reaches the browser):

    /table, /table/lines, /net        the table with its lines and the net
    /workspace                         where the paddle centre may go (wireframe)
    /reference/i                       the fixed reference markers (with reference.enabled)
    /paddle                            the paddle, at the measured robot position
    /setpoint                          the commanded paddle position (small marker)
    /camera                            the camera frustum at the lens (eye-in-hand)
    /ball                              the newest ball estimate
    /trace                             ball measurements of the current trace
    /prediction/path, /prediction/impact(+label), /prediction/bounces
    /marks/k                           hit (green) / miss (red) markers at the crossing,
                                       a fixed pool, fading over ``fade_s``

Viser has no authentication, so this scene has no controls: it is read-only; everything
that changes state goes through the authenticated FastAPI side.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from typing import Any

import numpy as np
import viser
import viser.transforms as vtf

from core.config import RigConfig
from core.telemetry import HitEvent, Telemetry

MAX_TRACE_POINTS = 200
MAX_PATH_POINTS = 120
N_MARKS = 12


def _pts(points: list | None, n_min: int = 1) -> np.ndarray:
    a = np.asarray(points if points else [(0.0, 0.0, -10.0)] * n_min, dtype=np.float32)
    return a.reshape(-1, 3)


def _segments(points: list) -> np.ndarray:
    a = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    return np.stack([a[:-1], a[1:]], axis=1)


class Scene:
    """Owns the viser server. ``on_message(kind, raw, record)`` is the supervisor callback
    (cheap: stores the newest record); the scene thread does the viser updates."""

    def __init__(self, cfg: RigConfig, *, host: str = "127.0.0.1", port: int = 8080,
                 rate_hz: float = 30.0, fade_s: float = 6.0):
        self.cfg = cfg
        self.rate_hz = rate_hz
        self.fade_s = fade_s
        self.server = viser.ViserServer(host=host, port=port, label="pongbot", verbose=False)
        # the page embeds the scene in a card: viser's own panel (scene tree, view
        # settings) starts folded to a rail at the right edge instead of floating over the
        # table, in the page's dark colours
        self.server.gui.configure_theme(control_width="small", dark_mode=True,
                                        show_share_button=False)
        panel = self.server.gui.main_panel
        panel.dock_right()
        panel.minimize()
        self.port = self.server.get_port()
        self._latest: Telemetry | None = None
        self._hits: collections.deque = collections.deque(maxlen=64)
        self._lock = threading.Lock()
        self._trace_id: int | None = None
        self._trace: collections.deque = collections.deque(maxlen=MAX_TRACE_POINTS)
        self._marks: list[tuple[Any, Any, float]] = []
        self._mark_next = 0
        self.updates = 0
        self._build()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="scene", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ nodes, once
    def _build(self) -> None:
        cfg, s = self.cfg, self.server.scene
        t = cfg.table
        s.set_up_direction("+z")
        with self.server.atomic():
            yc = t.near_edge_y_m + t.length_m / 2
            s.add_box("/table", color=(20, 60, 140), dimensions=(t.width_m, t.length_m, 0.02),
                      position=(0.0, yc, t.z_surface_m - 0.01))
            hw, y0, y1, z = t.width_m / 2, t.near_edge_y_m, t.far_edge_y_m, t.z_surface_m + 1e-3
            lines = [((-hw, y0, z), (hw, y0, z)), ((hw, y0, z), (hw, y1, z)),
                     ((hw, y1, z), (-hw, y1, z)), ((-hw, y1, z), (-hw, y0, z)),
                     ((0, y0, z), (0, y1, z))]
            s.add_line_segments("/table/lines", np.asarray(lines, np.float32), (240, 240, 240),
                                thickness=0.01)
            s.add_box("/net", color=(230, 230, 230), opacity=0.5,
                      dimensions=(t.width_m + 0.3, 0.005, t.net_height_m),
                      position=(0.0, t.net_y_m, t.z_surface_m + t.net_height_m / 2))
            w = cfg.workspace
            s.add_box("/workspace", color=(120, 120, 120), wireframe=True,
                      dimensions=(w.x_max_m - w.x_min_m, w.y_max_m - w.y_min_m,
                                  w.z_max_m - w.z_min_m),
                      position=((w.x_max_m + w.x_min_m) / 2, (w.y_max_m + w.y_min_m) / 2,
                                (w.z_max_m + w.z_min_m) / 2))
            ref = cfg.reference  # the fixed reference markers the lens is placed by
            self.reference_markers = [
                s.add_icosphere(f"/reference/{i}", radius=ref.radius_m, color=(200, 0, 220),
                                position=tuple(p))
                for i, p in enumerate(ref.markers_xyz_m if ref.enabled else ())]
            park = w.park_xyz_m
            ps = cfg.paddle.size_m
            self.paddle = s.add_box("/paddle", color=(200, 30, 30), opacity=0.85,
                                    dimensions=(ps, 0.012, ps), position=park)
            self.setpoint = s.add_icosphere("/setpoint", radius=0.015, color=(255, 200, 0),
                                            position=park)
            cam = cfg.camera
            # viser cameras: +Z forward, +X right, +Y down. Ours looks along +Y, Z up.
            r_world_cam = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
            fov_v = 2 * math.atan(cam.height_px / 2 / cam.image_distance_px)
            lens = tuple(np.add(park, cam.lens_offset_m))
            self.camera = s.add_camera_frustum(
                "/camera", fov=fov_v, aspect=cam.width_px / cam.height_px, scale=0.15,
                color=(40, 40, 40), wxyz=vtf.SO3.from_matrix(r_world_cam).wxyz, position=lens)
            self.ball = s.add_icosphere("/ball", radius=cfg.ball.radius_m, color=(255, 140, 0),
                                        position=(0, 0, -10), visible=False)
            self.trace = s.add_point_cloud("/trace", _pts(None), (255, 170, 60),
                                           point_size=0.02, visible=False)
            self.path = s.add_line_segments("/prediction/path", _segments([(0, 0, -10)] * 2),
                                            (0, 200, 255), thickness=0.008, visible=False)
            self.impact = s.add_icosphere("/prediction/impact", radius=0.03,
                                          color=(0, 220, 255), opacity=0.7,
                                          position=(0, 0, -10), visible=False)
            self.impact_label = s.add_label("/prediction/impact/label", "", position=(0, 0, 0.06))
            self.bounces = s.add_point_cloud("/prediction/bounces", _pts(None),
                                             (255, 255, 255), point_size=0.03, visible=False)
            for k in range(N_MARKS):
                h = s.add_icosphere(f"/marks/{k}", radius=0.035, color=(0, 200, 0),
                                    opacity=1.0, position=(0, 0, -10), visible=False)
                lbl = s.add_label(f"/marks/{k}/label", "", position=(0, 0, 0.06),
                                  visible=False)
                self._marks.append((h, lbl, -1e9))

    # ------------------------------------------------------------------ input
    def on_message(self, kind: str, _raw: str, rec: Any) -> None:
        if kind == "telemetry":
            with self._lock:
                self._latest = rec
                if rec.ball_xyz_robot is not None:
                    if rec.trace_id != self._trace_id:
                        self._trace_id = rec.trace_id
                        self._trace.clear()
                    # a new focus brings the images that built its trace first
                    self._trace.extend(getattr(rec, "backlog_xyz_robot", None) or ())
                    self._trace.append(rec.ball_xyz_robot)
        elif kind == "hit":
            self._hits.append(rec)

    # ------------------------------------------------------------------ updates
    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        while not self._stop.wait(period):
            try:
                self.update()
            except Exception:  # never take the appliance down for a drawing problem
                time.sleep(0.5)

    def update(self) -> None:
        with self._lock:
            tel = self._latest
            self._latest = None
            trace = list(self._trace)
        hits: list[HitEvent] = []
        while self._hits:
            hits.append(self._hits.popleft())
        now = time.monotonic()
        with self.server.atomic():
            if tel is not None:
                self._apply(tel, trace)
            for ev in hits:
                self._mark(ev, now)
            for h, lbl, t0 in self._marks:
                age = now - t0
                if h.visible and age > self.fade_s:
                    h.visible = False
                    lbl.visible = False
                elif h.visible:
                    h.opacity = max(0.05, 1.0 - age / self.fade_s)
        self.updates += 1

    def _apply(self, tel: Telemetry, trace: list) -> None:
        if tel.robot_xyz is not None:
            self.paddle.position = tel.robot_xyz
        if tel.setpoint_xyz is not None:
            self.setpoint.position = tel.setpoint_xyz
        if tel.lens_xyz is not None:
            self.camera.position = tel.lens_xyz
        elif tel.robot_xyz is not None:
            self.camera.position = tuple(np.add(tel.robot_xyz, self.cfg.calibration.lens_offset_m))
        if tel.ball_xyz_robot is not None:
            self.ball.position = tel.ball_xyz_robot
            self.ball.visible = True
        else:
            self.ball.visible = False
        if trace:
            self.trace.points = _pts(trace)
            self.trace.colors = np.tile(np.array([[255, 170, 60]], np.uint8), (len(trace), 1))
            self.trace.visible = True
        else:
            self.trace.visible = False
        path = tel.predicted_path[-MAX_PATH_POINTS:]
        if len(path) >= 2:
            self.path.points = _segments(path)
            self.path.colors = np.tile(np.array([[[0, 200, 255]]], np.uint8), (len(path) - 1, 2, 1))
            self.path.visible = True
        else:
            self.path.visible = False
        if tel.impact is not None:
            self.impact.position = (tel.impact.x_m, 0.0, tel.impact.z_m)
            dt = tel.impact.t_s - tel.t_s
            # a prediction the loop still holds after its time ("in -4935 ms" before)
            self.impact_label.text = (f"impact in {dt * 1000:.0f} ms" if dt >= 0 else
                                      f"last impact, {-dt:.1f} s ago")
            self.impact.visible = True
        else:
            self.impact.visible = False
        if tel.bounces:
            self.bounces.points = _pts(tel.bounces)
            self.bounces.colors = np.tile(np.array([[255, 255, 255]], np.uint8),
                                          (len(tel.bounces), 1))
            self.bounces.visible = True
        else:
            self.bounces.visible = False

    def _mark(self, ev: HitEvent, now: float) -> None:
        k = self._mark_next
        self._mark_next = (k + 1) % N_MARKS
        h, lbl, _ = self._marks[k]
        # the crossing point: the paddle position plus the miss distance (SPEC section 2)
        base = self._latest_paddle()
        h.position = (base[0] + ev.dx_m, 0.0, base[2] + ev.dz_m)
        h.color = (0, 200, 0) if ev.hit else (220, 0, 0)
        h.opacity = 1.0
        h.visible = True
        lbl.text = "hit" if ev.hit else f"miss {math.hypot(ev.dx_m, ev.dz_m) * 100:.0f} cm"
        lbl.visible = True
        self._marks[k] = (h, lbl, now)

    def _latest_paddle(self) -> tuple[float, float, float]:
        p = self.paddle.position
        return float(p[0]), float(p[1]), float(p[2])

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.server.stop()
