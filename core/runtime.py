"""Assemble and run a rig: camera, robot link (+ the simulated robot node), the loop.

``RigRuntime(cfg)`` builds what ``cfg`` describes:

* camera: ``core.io.cameras.open_camera(cfg, scene)``; on the simulated rig a
  ``SimCamera`` seeded with the runtime's seed, whose scene is a
  ``core.sim.world.World`` (balls from the launcher every few seconds, or given tracks)
  whose camera pose comes from the simulated robot;
* robot: ``core.io.can_link.RobotLink`` over python-can. When ``can.interface`` is
  ``virtual`` the robot is ``core.sim.robot_node.SimRobotNode`` on the same virtual bus —
  the real CAN node of the simulated rig, not a shortcut;
* the loop: ``core.loop.ControlLoop`` (a pure step function).

Two ways to run it:

* simulated time (``realtime=False``): the clock is a ``SimClock``; ``advance(t)`` moves it
  over the camera-delivery grid and calls ``tick()`` at each delivery, stepping the robot
  node to the same instant first — deterministic for a given seed, as fast as the CPU goes;
* real time (``run(stop, on_record)``): ``tick()`` on absolute deadlines
  (``due += period``, never drifting with the work done), the robot node in its own thread.

``tick()`` does what is due now: robot state in, newest frames through the loop, setpoint and
hit command out over CAN, heartbeat, truth scoring of passed balls (simulated rig), and a
``LoopStatus`` about once a second. It returns the records (Telemetry, HitEvent, LoopStatus).
"""

from __future__ import annotations

import contextlib
import gc
import importlib
import itertools
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np
from pydantic import BaseModel, ValidationError

from core.clock import MonotonicClock, SimClock
from core.config import RigConfig, TracerConfig, format_validation_error
from core.frames import Frame, RobotState, RobotStatus, Setpoint
from core.io.cameras import CameraDropoutError
from core.io.can_protocol import FaultCode, fault_name
from core.live_experiment import robot_fault_reason
from core.loop import STAGES, ControlLoop
from core.numeric_threads import one_thread
from core.predict.bounce_learning import table_priors
from core.sim.world import World
from core.telemetry import (
    COMMAND_ADAPTER,
    ApplyConfig,
    EStop,
    ExperimentRecord,
    HitEvent,
    LoopStatus,
    Mode,
    ResetFault,
    SetMode,
    SetTracer,
    Shutdown,
    StageStats,
    StartIdentification,
    StartMarkerSweep,
    StartPoseSurvey,
    StartTableWatch,
    StopExperiment,
    TableBounce,
    Telemetry,
)

_channel_ids = itertools.count()
#: a robot watchdog fault lasts this long before the host resets it (and then retries)
AUTO_RESET_AFTER_S = 0.5
#: real-time tick while an identification runs: its setpoints go out on the robot's 14 ms
#: cycle, within this of their time
IDENT_TICK_S = 0.002


def rss_mb() -> float | None:
    """Resident set size of this process (Linux /proc/self/statm), MiB; None elsewhere."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


class _Stats:
    """Rolling per-stage timings (last, mean, p95, worst over the last n frames)."""

    def __init__(self, n: int = 500) -> None:
        self.n = n
        self._d: dict[str, deque[float]] = {}

    def add(self, timings: dict[str, float]) -> None:
        for k, v in timings.items():
            self._d.setdefault(k, deque(maxlen=self.n)).append(float(v))

    def snapshot(self) -> dict[str, StageStats]:
        """The worst is the window's too (an all-time maximum stuck after one hiccup for
        the rest of a booth day)."""
        out = {}
        for k, d in self._d.items():
            a = np.fromiter(d, dtype=np.float64)
            out[k] = StageStats(last_ms=float(a[-1]), mean_ms=float(a.mean()),
                                p95_ms=float(np.percentile(a, 95)), worst_ms=float(a.max()))
        return out


#: The real-time launcher's feeder keeps this much of shots ahead of the clock (s).
FEED_AHEAD_S = 8.0

#: Real time: ``stop`` keeps the robot's watchdogs fed until it reports itself this near
#: the park position (m), for at most PARK_WAIT_S (s; a move across the workspace settles
#: in ~0.5 s) ...
PARK_TOL_M = 0.005
PARK_WAIT_S = 2.0
#: ... and has stayed there this long (s): a robot overshooting at speed passes through
#: the tolerance in ~10 ms, and braked then by its watchdog it stops centimetres past.
PARK_SETTLE_S = 0.1

#: The modules the tick imports at first use: the predictors at the first switch to a
#: predicting mode, a procedure's at its start. ``RigRuntime.start`` imports them, before
#: the robot's watchdogs are armed. Imported in the tick, the predictors' (filterpy and
#: scipy.stats with them) stopped the real-time loop for 300-400 ms of CPU: the first
#: switch to kalman after start faulted the robot with HEARTBEAT_LOSS (its watchdogs are
#: at ``robot.watchdog_s``, 0.1 s), a controlled stop until the automatic reset.
TICK_IMPORTS = (
    "core.predict.base", "core.predict.kalman", "core.predict.polyfit", "core.predict.ekf",
    "core.calib.marker_sweep", "core.calib.pose_survey", "core.calib.table_watch",
    "core.ident.experiment", "core.ident.live", "core.ident.still_ball",
    "core.vision.overlay",
)


def launcher_feed(cfg: RigConfig, seed: int) -> Callable[[int], list]:
    """feed(n) -> n new launcher tracks (an endless, seeded stream of shots)."""
    from core.sim.launcher import Launcher

    launcher = Launcher(cfg, seed)

    def feed(n: int) -> list:
        return list(launcher.tracks(n))

    return feed


class RigRuntime:
    """One rig: camera + robot link (+ sim node) + loop; see the module docstring."""

    def __init__(self, cfg: RigConfig, *, realtime: bool = True, seed: int = 0, clock=None,
                 world: World | None = None, mode: Mode = Mode.IDLE,
                 status_period_s: float = 1.0, renderer=None, robot: str = "can",
                 vision=None, path_samples: int = 30, bounce_learning=None) -> None:
        if robot not in ("can", "direct"):
            raise ValueError(f"robot must be 'can' or 'direct', got {robot!r}")
        self.robot_backend = robot
        self.cfg = cfg
        self.realtime = bool(realtime)
        self.seed = int(seed)
        self.clock = clock if clock is not None else (
            MonotonicClock() if realtime else SimClock())
        self.world = world
        self.renderer = renderer
        self.status_period_s = float(status_period_s)
        self.loop = ControlLoop(cfg, mode=mode, vision=vision, path_samples=path_samples,
                                bounce_learning=bounce_learning)
        self._path_samples = int(path_samples)
        self.camera = None
        self.link = None
        self.node = None
        self.sim_robot = cfg.can.interface == "virtual"
        self._buses: list = []
        self._started = False
        self._stats = _Stats()
        self._frames = 0
        self._overruns = 0
        self._fps_t: deque[float] = deque(maxlen=100)
        self._last_status_s = -math.inf
        self._last_heartbeat_s = -math.inf
        self._held: Setpoint | None = None  # the newest setpoint asked of the link
        self._last_sent_s = -math.inf       # when a setpoint last went out
        self.holds = 0                       # setpoints re-sent by _hold_setpoint
        self._faults: deque[str] = deque(maxlen=20)
        self._fault_seen: dict[str, float] = {}  # message -> when last appended
        self._fault_lock = threading.Lock()
        self._state: RobotState | None = None
        self._e2e_ms: float | None = None
        self._balls = 0
        self._hits = 0
        self._last_frame: Frame | None = None
        self._last_tel = None
        self._estopped = False
        self._estop_pending = False  # an e-stop the link could not send yet
        self._camera_state = "unknown"
        self._feedback_state = "unknown"  # ok | lost (no fresh robot feedback)
        self._watchdog_fault_since: float | None = None  # a robot watchdog fault seen since
        self._last_auto_reset_s = -math.inf
        self.auto_resets = 0
        self._bad_seen = {"can": 0, "camera": 0, "robot": 0}  # bad frames already reported
        self.shutdown_requested = False
        self.hit_events: list[HitEvent] = []
        self.sent_hits: list = []
        # a running live experiment (core.live_experiment: the identification, the pose
        # survey, the table watch; one at a time)
        self._exp = None
        self._exp_run_id = 0
        self._exp_reported_s = -math.inf
        #: after ``stop``: why the robot was not parked (None: it was, or not stopped yet)
        self.park_failure: str | None = None
        # the real-time launcher's feeder (``_launcher_world``)
        self._feeder_stop: threading.Event | None = None
        self._feeder_lock = threading.Lock()
        self._shot_feed = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Import what the tick would import at first use (``TICK_IMPORTS``), then connect
        the camera and the robot link (+ the simulated robot node). In real time, every
        OpenBLAS loaded by then is set to one thread for the rest of the process
        (``core.numeric_threads``: a worker the kernel had not scheduled stalled a tick
        70-130 ms in the rod filter's ``expm``)."""
        if self._started:
            return
        for name in TICK_IMPORTS:
            importlib.import_module(name)
        if self.realtime:
            one_thread()
        cfg = self.cfg
        if self.sim_robot:
            self.link, self.node = self._sim_robot()
            if self.world is None and cfg.camera.source.type == "sim":
                self.world = self._launcher_world()
            if self.world is not None:
                self.world.attach_robot(self.node.model)
            if self.realtime and hasattr(self.node, "start"):
                self.node.start()
        else:
            from core.io.can_link import RobotLink

            self.link = RobotLink(cfg, bus=None, clock=self.clock)
        self.link.connect()
        try:
            self.camera = self._open_camera()
            if hasattr(self.camera, "connect") and not getattr(self.camera, "is_connected",
                                                               True):
                self.camera.connect()
        except BaseException:  # no half-started runtime: the bus (a real adapter) is closed
            self._stop_feeder()
            self._disconnect_all(report=False)
            raise
        self._started = True

    def _launcher_world(self) -> World:
        """The booth's world: a launcher shot every few seconds, forever. On simulated time
        the world asks the launcher itself (deterministic). In real time the first shots are
        solved here, before the robot's watchdogs are armed, and a feeder thread keeps a few
        shots ahead through ``core.sim.shot_feed.ShotFeed``: the solving runs in a helper
        process, because in this one it held the interpreter lock against the tick for
        40-130 ms per batch (past the robot's setpoint watchdog). Should the helper fail,
        that is a fault line and the feeder solves the shots in this process from then on
        (from where the helper took over: those shots come again)."""
        if not self.realtime:
            return World(self.cfg, feed=launcher_feed(self.cfg, self.seed))
        from core.sim.launcher import Launcher
        from core.sim.shot_feed import ShotFeed, ShotFeedError

        launcher = Launcher(self.cfg, self.seed)
        world = World(self.cfg)
        for tr in launcher.tracks(4):
            world.add_track(tr, not_before_s=self.clock.now() + 1.0)
        self._feeder_stop = threading.Event()
        in_process = ("; the shots are solved in the loop process from now on (the loop "
                      "may stall for ~50 ms per batch)")

        def keep_serving() -> None:
            feed = launcher.tracks
            try:
                shots = ShotFeed(launcher)
            except ShotFeedError as err:
                self._fault(f"launcher: {err}{in_process}")
            else:
                with self._feeder_lock:  # a _stop_feeder meanwhile would leave it over
                    if self._feeder_stop.is_set():
                        shots.close()
                        return
                    self._shot_feed, feed = shots, shots.feed
            while not self._feeder_stop.wait(0.5):
                if world.balls and world.balls[-1].t_end_s > self.clock.now() + FEED_AHEAD_S:
                    continue
                try:
                    tracks = feed(3)
                except ShotFeedError as err:
                    if self._feeder_stop.is_set():  # closed on the way out
                        return
                    self._fault(f"launcher: {err}{in_process}")
                    feed = launcher.tracks
                    continue
                except Exception as err:  # the launcher must never take the loop down
                    self._fault(f"launcher: {err}")
                    continue
                for tr in tracks:
                    world.add_track(tr, not_before_s=self.clock.now() + 0.5)

        self._feeder = threading.Thread(target=keep_serving, name="launcher-feed",
                                        daemon=True)
        self._feeder.start()
        return world

    def _stop_feeder(self) -> None:
        """Stop the launcher's feeder thread and end its helper process (if any)."""
        with self._feeder_lock:
            if self._feeder_stop is not None:
                self._feeder_stop.set()
            shots, self._shot_feed = self._shot_feed, None
        if shots is not None:
            shots.close()

    def _sim_robot(self):
        """The simulated robot: the CAN node (``SimRobotNode``) on a private virtual bus and
        the link to it (``robot="can"``, the default), or the in-process ``DirectRobotLink``
        (``robot="direct"``: the same model without the bus)."""
        cfg = self.cfg
        if self.robot_backend == "direct":
            link = DirectRobotLink(cfg, clock=self.clock)
            return link, link
        from core.io.can_link import RobotLink, open_bus
        from core.sim.robot_node import SimRobotNode

        channel = f"{cfg.can.channel}-{next(_channel_ids)}-{id(self):x}"
        node_bus = open_bus(cfg.can, channel=channel)
        link_bus = open_bus(cfg.can, channel=channel)
        self._buses = [node_bus, link_bus]
        try:
            node = SimRobotNode(cfg, bus=node_bus, clock=self.clock)
            # simulated time: the link drains the bus in this thread (deterministic)
            link = RobotLink(cfg, bus=link_bus, clock=self.clock, threaded=self.realtime)
        except BaseException:  # a bad DBC file, say: the buses are not left open
            self._shutdown_buses()
            raise
        return link, node

    def _open_camera(self):
        from core.io.cameras import SimCamera, open_camera

        if self.cfg.camera.source.type != "sim":
            return open_camera(self.cfg, self.world)
        if self.world is None:
            raise ValueError(
                "camera.source = sim renders the simulated rig, and there is none with "
                f"can.interface = {self.cfg.can.interface!r} (a real robot): give "
                "[camera.source] a real camera (opencv, file or stream)"
                if not self.sim_robot else "the simulated camera needs a world to render")
        # switched on now: in real time the clock is the machine's monotonic one, and a
        # camera counted from 0 would be "connecting" for the machine's uptime at once
        cam = SimCamera(self.cfg, self.world, seed=self.seed, t_start_s=self.clock.now())
        if self.renderer is not None:
            # the evaluation reuses one renderer per process (its ray tables and noise tiles
            # take ~0.2 s to build); its per-frame randomness follows ``renderer.seed``
            self.renderer.seed = self.seed
            cam._renderer = self.renderer
        return cam

    def stop(self) -> None:
        """Park the robot and disconnect (safe to call twice)."""
        if not self._started:
            return
        self._started = False
        if self._estopped:
            self.park_failure = "the emergency stop is active"
        elif self.link is None:
            self.park_failure = "no robot link"
        else:
            try:
                self.park_failure = self._park_on_stop()
            except Exception as err:  # best effort: the robot's watchdogs stop it where it is
                self.park_failure = f"could not park: {err}"
            if self.park_failure is not None:
                self._fault(f"stop: robot not parked: {self.park_failure}")
        # after the park: ending the shot helper may wait CLOSE_TIMEOUT_S
        self._stop_feeder()
        self._disconnect_all(report=True)

    def _park_on_stop(self) -> str | None:
        """Send the robot to park; None once it is there (simulated time: once the node
        has played the setpoint), else why not. In real time the robot's watchdogs stop it
        where it is (a controlled stop) ``robot.watchdog_s`` after the last heartbeat or
        setpoint, so both go on until it has reported itself within PARK_TOL_M of the park
        position for PARK_SETTLE_S, for at most PARK_WAIT_S. A watchdog fault the loop would
        reset itself (a host stall just before the stop, ``_resettable_watchdog_fault``) is
        reset here too, so that the robot parks; any other fault or an e-stop ends it."""
        self.link.send_setpoint(self._park_setpoint(self.clock.now()))
        if not self.realtime:
            if self.node is not None:
                self.node.run_until(self.clock.now())
            return None
        p = np.asarray(self.cfg.workspace.park_xyz_m, dtype=float)
        period = self.cfg.robot.watchdog_s / 4
        deadline = time.monotonic() + PARK_WAIT_S
        there_since = None
        last_reset = -math.inf
        while True:
            st = self.link.state()
            now = time.monotonic()
            faulted = st is not None and st.status in (RobotStatus.FAULT, RobotStatus.ESTOP)
            if faulted:
                if not self._resettable_watchdog_fault(st):
                    return f"the robot is in {st.status.value} ({fault_name(st.fault_code)})"
                # a host stall's watchdog fault: its cause ends with the heartbeats below,
                # and the robot refuses the reset until it has (retried each watchdog_s)
                if now - last_reset >= self.cfg.robot.watchdog_s:
                    if last_reset == -math.inf:
                        self._fault(f"stop: robot in {fault_name(st.fault_code)}: reset "
                                    "to park it")
                    last_reset = now
                    self.link.reset_fault()
            if faulted or st is None or float(np.linalg.norm(st.xyz_robot - p)) > PARK_TOL_M:
                there_since = None
            elif there_since is None:
                there_since = now
            elif now - there_since >= PARK_SETTLE_S:
                return None
            if now >= deadline:
                where = "no feedback" if st is None else f"at {np.round(st.xyz_robot, 3)}"
                return f"not there within {PARK_WAIT_S} s ({where})"
            time.sleep(period)
            self.link.heartbeat()
            self.link.send_setpoint(self._park_setpoint(self.clock.now()))

    def _disconnect_all(self, report: bool) -> None:
        """Disconnect the camera, the link and the robot node, shut the buses down; each
        failure a fault line when ``report`` (``stop``), ignored otherwise (a failed
        ``start`` cleaning up)."""
        for obj, names in ((self.camera, ("disconnect", "close")),
                           (self.link, ("disconnect", "close")),
                           (self.node, ("stop",))):
            if obj is None:
                continue
            for n in names:
                fn = getattr(obj, n, None)
                if fn is not None:
                    try:
                        fn()
                    except Exception as err:
                        if report:
                            self._fault(f"stop: {type(obj).__name__}.{n}: {err}")
                    break
        self._shutdown_buses()

    def _shutdown_buses(self) -> None:
        """Shut the simulated robot's virtual buses down (failures ignored)."""
        for b in self._buses:
            with contextlib.suppress(Exception):
                b.shutdown()
        self._buses = []

    def __enter__(self) -> RigRuntime:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------------- commands
    def handle(self, cmd) -> None:
        """Apply one command (``core.telemetry``); ValueError(reason) on refusal, state
        unchanged."""
        if isinstance(cmd, dict):
            try:
                cmd = COMMAND_ADAPTER.validate_python(cmd)
            except ValidationError as err:
                raise ValueError(format_validation_error(err, "command")) from None
        if isinstance(cmd, SetMode):
            if cmd.mode == Mode.IDENTIFICATION:
                raise ValueError("identification is an experiment, not a mode to switch to: "
                                 "start it with the page's Identification button (POST "
                                 "/api/identify); the mode reads identification while it runs")
            if self._estopped and cmd.mode != Mode.IDLE:
                raise ValueError("emergency stop active: reset the fault before changing mode")
            if self._exp is not None and self._exp.running:
                raise ValueError(f"the {self._exp.label} is running: stop "
                                 "it first (it ends idle)")
            self.loop.set_mode(cmd.mode)
        elif isinstance(cmd, SetTracer):
            try:
                tracer = TracerConfig.model_validate(cmd.tracer)
            except ValidationError as err:
                raise ValueError(format_validation_error(err, "tracer")) from None
            self.loop.set_tracer(tracer)
        elif isinstance(cmd, ApplyConfig):
            try:
                new = RigConfig.model_validate(cmd.config)
            except ValidationError as err:
                raise ValueError(format_validation_error(err, "config")) from None
            self._apply_config(new)
        elif isinstance(cmd, EStop):
            if self._exp is not None:
                self._exp.fail("emergency stop")
            self._estopped = True
            self._held = None  # never re-send a pre-stop target after the release
            self.loop.set_mode(Mode.IDLE)
            self._estop_pending = self.link is not None and not self._send_estop()
            if self._estop_pending:
                self._fault(f"can: e-stop NOT sent to the robot: "
                            f"{getattr(self.link, 'fault_reason', None) or 'the bus refused it'}"
                            "; setpoints are held back, the e-stop is retried every tick")
        elif isinstance(cmd, ResetFault):
            if self.link is not None:
                # an e-stop that never reached the robot needs no release; a release or
                # reset that does not go out is refused: the robot stays stopped, and so
                # does the loop (before, it cleared its e-stop and sent setpoints the
                # latched robot refused, with only a log line)
                sent = True
                if (self._estopped and not self._estop_pending
                        and hasattr(self.link, "release_estop")):
                    sent = self.link.release_estop() is not False
                if sent:
                    sent = self.link.reset_fault() is not False
                if not sent:
                    why = getattr(self.link, "fault_reason", None) or "the bus refused it"
                    raise ValueError(f"the reset did NOT reach the robot ({why}): it stays "
                                     "stopped; reset again once the CAN bus is back")
            self._estopped = False
            self._estop_pending = False
        elif isinstance(cmd, Shutdown):
            self.shutdown_requested = True
        elif isinstance(cmd, StartIdentification):
            self._start_identification(cmd)
        elif isinstance(cmd, StartPoseSurvey):
            self._start_pose_survey(cmd)
        elif isinstance(cmd, StartMarkerSweep):
            self._start_marker_sweep(cmd)
        elif isinstance(cmd, StartTableWatch):
            self._start_table_watch(cmd)
        elif isinstance(cmd, StopExperiment):
            if self._exp is None or not self._exp.running:
                raise ValueError("no identification, pose survey, table watch or marker sweep is "
                                 "running")
            self._exp.stop()  # the next tick reports its end
        else:
            raise ValueError(f"unknown command {cmd!r}")

    def _may_start_experiment(self, what: str) -> None:
        if self._estopped:
            raise ValueError(f"emergency stop active: reset the fault before the {what}")
        if self._exp is not None and self._exp.running:
            raise ValueError(f"the {self._exp.label} is already running; "
                             "stop it first")
        if not self._started:
            raise ValueError(f"{what}: the rig is not started")
        if self._camera_state not in ("ok", "unknown"):
            raise ValueError(f"{what}: camera {self._camera_state}")

    def _start_experiment(self, exp, run_id: int) -> None:
        self._exp = exp
        self._exp_run_id = run_id
        self._exp_reported_s = -math.inf
        self.loop.set_mode(Mode.IDLE)  # what follows the experiment

    def _start_identification(self, cmd: StartIdentification) -> None:
        """The white-noise experiment on this rig's camera and robot (``core.ident.live``)
        instead of the loop's step until it ends; then idle (park)."""
        from core.ident.experiment import ExperimentSettings
        from core.ident.live import LiveIdentification

        self._may_start_experiment("identification")
        st = ExperimentSettings(duration_s=cmd.duration_s, rate_hz=self.cfg.camera.rate_hz,
                                noise_sigma_m=cmd.noise_sigma_m, axes=tuple(cmd.axes),
                                seed=cmd.seed)
        last = self._last_frame
        self._start_experiment(LiveIdentification(
            self.cfg, st, self.loop.vision.classifier, self._state, self.clock.now(),
            None if last is None else last.t_capture_s), cmd.run_id)

    def _start_pose_survey(self, cmd: StartPoseSurvey) -> None:
        """Visit the poses and measure the still ball at each (``core.calib.pose_survey``)
        instead of the loop's step until it ends; then idle (park)."""
        from core.calib.pose_survey import LivePoseSurvey

        self._may_start_experiment("pose survey")
        self._start_experiment(LivePoseSurvey(
            self.cfg, [list(p) for p in cmd.poses], cmd.settle_s, cmd.frames,
            self.loop.vision.classifier, self._state, self.clock.now(),
            ball_xyz_m=cmd.ball_xyz_m), cmd.run_id)

    def _start_marker_sweep(self, cmd: StartMarkerSweep) -> None:
        """Sweep the robot with the reference markers in view (``core.calib.marker_sweep``)
        instead of the loop's step until it ends; then idle (park)."""
        from core.calib.marker_sweep import LiveMarkerSweep

        self._may_start_experiment("marker sweep")
        self._start_experiment(LiveMarkerSweep(self.cfg, cmd.duration_s, self._state,
                                               self.clock.now()), cmd.run_id)

    def _start_table_watch(self, cmd: StartTableWatch) -> None:
        """Idle, parked low at the table watch pose, for ``cmd.duration_s``: the loop runs
        as ever and logs the balls' tracks (``core.calib.table_watch``); then idle (park)."""
        from core.calib.table_watch import LiveTableWatch

        self._may_start_experiment("table watch")
        if self._state is None:
            raise ValueError("table watch: no robot position feedback yet (is the robot on "
                             "the bus?)")
        exp = LiveTableWatch(self.cfg.workspace, cmd.duration_s, self.loop.track_log,
                             self.clock.now())
        self._start_experiment(exp, cmd.run_id)
        self.loop.controller.set_park(exp.watch_xyz)

    def _apply_config(self, new: RigConfig) -> None:
        """Hot-swap what can change while running: the loop's tuning (tracer, predictor,
        control, calibration). Camera, CAN and robot changes need a restart."""
        cur = self.cfg
        for sec in ("camera", "can", "robot", "sim", "workspace"):
            if getattr(new, sec) != getattr(cur, sec):
                raise ValueError(f"config.{sec} changes need a restart of the loop process")
        mode = self.loop.next_mode  # a switch queued meanwhile (an experiment's idle) too
        # build first: a failure leaves the old one
        loop = ControlLoop(new, mode=mode, path_samples=self._path_samples,
                           bounce_learning=self.loop.bounce_learning,
                           track_log=self.loop.track_log)
        loop.history = self.loop.history
        # the park pose as it is now (a table watch's, else the configured one: the
        # workspace cannot change here)
        loop.controller.set_park(self.loop.controller.park)
        self.cfg = new
        self.loop = loop

    # ---------------------------------------------------------------------- ticking
    def tick(self) -> list[BaseModel]:
        """Process what is due now; return the records produced."""
        if not self._started:
            raise RuntimeError("RigRuntime.tick() before start()")
        now = self.clock.now()
        out: list[BaseModel] = []
        self.loop.apply_pending()  # commands take effect before the next frame
        if self.node is not None and (not self.realtime or isinstance(self.node,
                                                                      DirectRobotLink)):
            try:
                self.node.run_until(now)
            except Exception as err:  # the simulated robot must not take the loop down
                self._fault(f"robot node: {type(err).__name__}: {err}")
        try:
            st = self.link.state()
        except Exception as err:
            self._fault(f"can: {err}")
            st = None
        if st is not None:
            self._state = st
        self._auto_reset(now)
        if self._estop_pending and self._estopped:
            self._estop_pending = not self._send_estop()
            if not self._estop_pending:
                self._fault("can: e-stop sent to the robot (on a retry)")
        # the heartbeat before the frame's work: a slow frame must not starve the robot's
        # heartbeat watchdog
        if now - self._last_heartbeat_s >= self.cfg.can.heartbeat_period_s:
            self._last_heartbeat_s = now
            try:
                self.link.heartbeat()
            except Exception as err:
                self._fault(f"can: heartbeat: {err}")
        fresh = self._feedback_fresh(now)
        frames = self._frames_due(now)
        take = getattr(self.camera, "take_notices", None)
        if callable(take):  # recovered, rate off camera.rate_hz, a backend error
            for msg in take():
                self._fault(f"camera: {msg}")
        if self._exp is not None and not self._exp.uses_loop:
            out.extend(self._experiment_tick(now, frames, fresh))
        else:
            for frame in frames:
                out.append(self._process(frame, now, send=fresh))
            if self._exp is not None:
                out.extend(self._loop_experiment_tick(now, fresh))
        self._hold_setpoint(now)
        if self.world is not None:
            t_truth = now
            model = getattr(self.node, "model", None)
            if model is not None:  # the robot thread may be a cycle behind the clock
                t_truth = min(now, model.t_s)
            for s in self.world.due_scores(t_truth):
                ev = self._hit_event(s)
                self.hit_events.append(ev)
                out.append(ev)
        if now - self._last_status_s >= self.status_period_s:
            self._last_status_s = now
            self._report_bad_frames()
            out.append(self.status())
        return out

    def _send_estop(self) -> bool:
        """Engage the robot's e-stop; False when the frame did not go out (the link says
        so; a link without that answer counts as sent)."""
        return self.link.estop() is not False

    def _fault(self, msg: str) -> None:
        """Append a fault line, unless the same line was appended within the last status
        period: a lasting cause (a bus-off fails every send, park, hold and heartbeat) would
        otherwise push every other message out of the 20 kept."""
        now = self.clock.now()
        with self._fault_lock:  # (the launcher's feeder thread reports here too)
            last = self._fault_seen.get(msg)
            if last is not None and now - last < self.status_period_s:
                return
            if len(self._fault_seen) > 200:
                self._fault_seen = {m: t for m, t in self._fault_seen.items()
                                    if now - t < self.status_period_s}
            self._fault_seen[msg] = now
            self._faults.append(msg)

    def _auto_reset(self, now: float) -> None:
        """A robot watchdog fault (HEARTBEAT_LOSS / STALE_SETPOINT: our heartbeats or
        setpoints came later than robot.watchdog_s, a host stall) is reset once it has
        lasted AUTO_RESET_AFTER_S, and again every AUTO_RESET_AFTER_S while the robot refuses
        (it does while the cause lasts). The robot did its controlled stop; a booth should
        not need an operator for every scheduling hiccup. Never an e-stop (ours or the
        robot's), a limit violation or a bus error; ``can.auto_reset_watchdog_faults``."""
        st = self._state
        if st is None or st.status != "fault":  # every tick: the cheap test first
            self._watchdog_fault_since = None
            return
        if not self._resettable_watchdog_fault(st):
            self._watchdog_fault_since = None
            return
        if self._watchdog_fault_since is None:
            self._watchdog_fault_since = now
            self._fault(
                f"robot: {fault_name(st.fault_code)} (our frames came later than "
                f"robot.watchdog_s = {self.cfg.robot.watchdog_s} s: a host stall); it "
                f"stopped; reset automatically after {AUTO_RESET_AFTER_S} s")
            return
        if now - self._watchdog_fault_since >= AUTO_RESET_AFTER_S \
                and now - self._last_auto_reset_s >= AUTO_RESET_AFTER_S:
            self._last_auto_reset_s = now
            self.auto_resets += 1
            try:
                self.link.reset_fault()
            except Exception as err:
                self._fault(f"can: automatic fault reset: {err}")

    def _resettable_watchdog_fault(self, st: RobotState) -> bool:
        """True when the robot is in a watchdog fault (HEARTBEAT_LOSS / STALE_SETPOINT: a
        host stall, over once our frames flow again) that ``can.auto_reset_watchdog_faults``
        lets the appliance reset itself: never under an e-stop, ours or the robot's."""
        return (st.status == RobotStatus.FAULT and self.cfg.can.auto_reset_watchdog_faults
                and not self._estopped and hasattr(self.link, "reset_fault")
                and st.fault_code in (FaultCode.HEARTBEAT_LOSS, FaultCode.STALE_SETPOINT))

    def _feedback_fresh(self, now: float) -> bool:
        """False while the robot's position feedback is older than
        ``can.feedback_timeout_s``: the ball's robot-frame position and the setpoints'
        limits need it, so the robot is sent to park on every tick and the loop's own
        setpoints are held back until it returns; reported once per episode."""
        age_fn = getattr(self.link, "feedback_age_s", None)
        if age_fn is None or self._state is None:
            return True   # no link, or before the first report (start-up)
        age = age_fn()
        limit = self.cfg.can.feedback_timeout_s
        if age <= limit:
            self._feedback_state = "ok"
            return True
        if self._feedback_state != "lost":
            self._fault(f"robot: no position feedback for {age:.3f} s "
                        f"(can.feedback_timeout_s = {limit} s): parked")
            self._feedback_state = "lost"
        self._park_now(now)  # every tick: the robot's own watchdog wants fresh setpoints
        return False

    def _report_bad_frames(self) -> None:
        """One fault line per status period for CAN / camera frames refused since the last
        (counted by the link and the camera; the reason is the newest refusal's), and for
        frames the robot refused (its STATUS count)."""
        link_stats = getattr(self.link, "stats", None)
        cam_stats = getattr(self.camera, "stats", None)
        for src, stats in (("can", link_stats), ("camera", cam_stats)):
            if stats is None:
                continue
            bad = stats.bad_frames
            n = sum(bad.values()) if isinstance(bad, dict) else int(bad)
            new = n - self._bad_seen[src]
            if new > 0:
                # the link's last_error also holds send / receive failures since
                last = getattr(stats, "last_bad", None) or stats.last_error
                self._fault(f"{src}: {new} bad frame(s) refused (last: {last})")
            self._bad_seen[src] = n
        # the robot's count of frames it refused (its STATUS; saturates at 255)
        status_fn = getattr(self.link, "status", None)
        st = status_fn() if callable(status_fn) else None
        if st is not None:
            new = int(st.bad_frames) - self._bad_seen["robot"]
            if new > 0:
                self._fault(f"robot: refused {new} frame(s) (its STATUS "
                            f"bad_frames = {st.bad_frames})")
            self._bad_seen["robot"] = int(st.bad_frames)

    def _frames_due(self, now: float) -> list[Frame]:
        """Simulated time: every frame delivered by now (one per tick on the delivery grid).
        Real time: only the newest (a loop that fell behind skips to the latest image). A
        camera dropout parks the robot."""
        try:
            if self.realtime or not hasattr(self.camera, "poll"):
                f = self.camera.read(now)
                frames = [] if f is None else [f]
            else:
                frames = self.camera.poll(now)
            self._camera_state = "ok"
            return frames
        except CameraDropoutError as err:
            if self._camera_state != "dropout":
                self._fault(f"camera: {err}")
            self._camera_state = "dropout"
            self._park_now(now)
        except Exception as err:
            self._fault(f"camera: {type(err).__name__}: {err}")
            self._camera_state = "fault"
            self._park_now(now)
        return []

    def _park_setpoint(self, t_s: float) -> Setpoint:
        p = self.cfg.workspace.park_xyz_m
        return Setpoint(p[0], p[1], p[2], t_s=t_s)

    def _park_now(self, now: float) -> None:
        if self._estopped or self.link is None:
            return
        try:
            sent = self._send_setpoint(self._park_setpoint(now), now)
        except Exception as err:
            self._fault(f"can: park: {err}")
            return
        self.loop.note_sent(sent)  # the controller's planner follows what the robot was told

    def _send_setpoint(self, sp: Setpoint, now: float) -> Setpoint:
        """Send ``sp`` through the link and remember it for ``_hold_setpoint``."""
        sent = self.link.send_setpoint(sp)
        self._held, self._last_sent_s = sp, now
        return sent

    def _hold_setpoint(self, now: float) -> None:
        """Re-send the newest setpoint when none went out for half of ``robot.watchdog_s``.

        Setpoints go out per processed frame, and the robot latches STALE_SETPOINT when
        none came for ``robot.watchdog_s`` (0.1 s). A real camera stalls for longer now and
        then (a USB hiccup, an exposure change) without counting as a dropout yet
        (``camera.max_frame_age_s``, 0.5 s; after that the robot is parked): meanwhile the
        last target is held, and the link's limiter goes on walking the robot toward it."""
        sp = self._held
        if (sp is None or self._estopped or self.link is None
                or now - self._last_sent_s < self.cfg.robot.watchdog_s / 2):
            return
        try:
            sent = self._send_setpoint(Setpoint(sp.x_m, sp.y_m, sp.z_m, t_s=now), now)
        except Exception as err:
            self._fault(f"can: held setpoint: {err}")
            self._last_sent_s = now  # once per half watchdog, not every tick
            return
        self.holds += 1
        self.loop.note_sent(sent)

    def _process(self, frame: Frame, now: float, send: bool = True):
        """One frame through the loop; its setpoint and hit go out when ``send`` (not
        while the robot's feedback is lost)."""
        t0 = time.perf_counter()
        step = self.loop.step(frame, self._state, now)
        faults = list(step.telemetry.faults)
        send = send and not self._estopped
        if step.setpoint is not None and send:
            try:
                sent = self._send_setpoint(step.setpoint, now)
                self.loop.note_sent(sent)
            except Exception as err:
                faults.append(f"can: setpoint: {err}")
        if step.hit is not None and send:
            try:
                self.link.send_hit(step.hit)
                self.sent_hits.append(step.hit)
            except Exception as err:
                faults.append(f"can: hit: {err}")
        wall_ms = (time.perf_counter() - t0) * 1e3
        timings = dict(step.telemetry.timings_ms)
        timings["send"] = max(0.0, wall_ms - timings.get("total", 0.0))
        timings["frame_to_can"] = wall_ms
        self._stats.add(timings)
        self._frames += 1
        self._fps_t.append(now)
        if self.realtime and frame.t_delivered_s is not None:
            self._e2e_ms = (now - frame.t_capture_s) * 1e3 + wall_ms
        self._last_frame = frame
        for f in faults:
            self._fault(f)
        tel = step.telemetry.model_copy(update={"timings_ms": timings, "faults": faults})
        self._last_tel = tel
        return tel

    def _experiment_tick(self, now: float, frames: list[Frame], fresh: bool
                         ) -> list[BaseModel]:
        """While a live experiment runs: its steps due by now, its setpoints out, one
        Telemetry per frame (the ball it measures, the robot), its progress about once a
        status period and its end (with its result) once."""
        exp = self._exp
        self._experiment_health(exp, fresh)
        n_meas = exp.rig.measured
        due = exp.tick(now, frames, self._state)
        ctl = self.loop.controller
        if due:  # the robot-state estimate the governor needs follows the robot meanwhile
            ctl.follow_robot(now, None if self._state is None else self._state.xyz_robot)
        if not self._estopped:
            for t_for, xyz in due:
                try:
                    out_xyz = ctl.govern(xyz, now)  # the overshoot must not leave the box
                    sent = self._send_setpoint(Setpoint(*map(float, out_xyz), t_s=t_for),
                                               now)
                    self.loop.note_sent(sent)
                    if float(np.max(np.abs(sent.as_array() - xyz))) > 1e-6:
                        exp.note_link_changed()
                except Exception as err:
                    exp.fail(f"can: setpoint: {err}")
                    break
        out: list[BaseModel] = []
        lens_off = np.asarray(self.cfg.calibration.lens_offset_m, dtype=np.float64)
        robot = None if self._state is None else np.asarray(self._state.xyz_robot)
        m = exp.rig.last_measurement if exp.rig.measured > n_meas else None
        for f in frames:
            self._frames += 1
            self._fps_t.append(now)
            self._last_frame = f
            ball = None
            if f is frames[-1] and m is not None and robot is not None:
                ball = tuple(float(v) for v in m + robot + lens_off)
            out.append(Telemetry(
                seq=f.seq, t_s=now, t_capture_s=f.t_capture_s,
                mode=Mode(exp.telemetry_mode),
                focus=ball is not None, ball_xyz_robot=ball,
                robot_xyz=None if robot is None else tuple(float(v) for v in robot),
                setpoint_xyz=None if self._held is None else (
                    self._held.x_m, self._held.y_m, self._held.z_m)))
        out.extend(self._experiment_report(now))
        return out

    def _loop_experiment_tick(self, now: float, fresh: bool) -> list[BaseModel]:
        """While a live experiment that keeps the loop running (the table watch) runs: its
        end on a camera dropout, lost robot feedback (the tracks need the lens position) or
        when its time is up (the park pose the configured one again), its progress about
        once a status period."""
        exp = self._exp
        self._experiment_health(exp, fresh)
        exp.tick(now)
        if not exp.running:
            self.loop.controller.set_park(None)
        return self._experiment_report(now)

    def _experiment_health(self, exp, fresh: bool) -> None:
        """End a running experiment on a camera dropout or lost robot feedback (every one
        needs the images and the robot's position), and one driving the robot on a robot
        fault (``core.live_experiment.robot_fault_reason``)."""
        st = self._state
        if exp.running and self._camera_state not in ("ok", "unknown"):
            exp.fail(f"camera {self._camera_state}: the {exp.label} needs every image")
        elif exp.running and not fresh:
            exp.fail("robot position feedback lost")
        elif (exp.running and not exp.uses_loop and st is not None
              and st.status in (RobotStatus.FAULT, RobotStatus.ESTOP)):
            exp.fail(robot_fault_reason(st.fault_code, exp.label))

    def _experiment_report(self, now: float) -> list[BaseModel]:
        """The running experiment's end (with its result unless it failed) once, or its
        progress about once a status period."""
        exp = self._exp
        if not exp.running:
            rec = self._experiment_record(with_result=exp.state != "failed")
            if exp.error:
                self._fault(f"{exp.label} {exp.state}: {exp.error}")
            self._exp = None
            return [rec]
        if now - self._exp_reported_s >= self.status_period_s:
            self._exp_reported_s = now
            return [self._experiment_record()]
        return []

    def _experiment_record(self, with_result: bool = False) -> ExperimentRecord:
        e = self._exp
        return ExperimentRecord(experiment=e.name, run_id=self._exp_run_id, state=e.state,
                                progress=e.progress, samples=e.samples, error=e.error,
                                recording=e.result_dict() if with_result else None)

    def _hit_event(self, s) -> HitEvent:
        self._balls += int(s.reachable)
        self._hits += int(s.hit and s.reachable)
        t_err = None
        lat = self.cfg.robot.stroke_latency_s
        # t_hit from when the simulated robot actually began the stroke (a late command
        # starts at its next cycle, up to robot.cycle_s after the host's plan); the plan
        # for one not begun yet (due after t*) or without a simulated robot
        model = getattr(self.node, "model", None)
        for starts in (getattr(model, "strokes_begun", ()),
                       [h.t_start_s for h in self.sent_hits]):
            near = [t for t in starts if abs(t + lat - s.crossing.t_s) < 0.5]
            if near:
                t_err = float(near[-1] + lat - s.crossing.t_s)
                break
        return HitEvent(ball_id=s.ball_id, t_cross_s=s.crossing.t_s, hit=bool(s.hit),
                        dx_m=s.dx_m, dz_m=s.dz_m, hit_timing_error_s=t_err,
                        reachable=bool(s.reachable), mode=self.loop.mode)

    # ------------------------------------------------------------- simulated time
    def delivery_phase_s(self) -> float:
        """Offset of the camera-delivery grid: frames captured at k/rate arrive at
        k/rate + latency."""
        cam = self.cfg.camera
        return math.fmod(cam.latency_s, cam.frame_period_s)

    def advance(self, t_end_s: float, on_record: Callable[[BaseModel], None] | None = None
                ) -> list[BaseModel]:
        """Simulated time only: tick at every camera delivery up to ``t_end_s``."""
        if self.realtime:
            raise RuntimeError("advance() is for simulated time; use run() in real time")
        period = self.cfg.camera.frame_period_s
        phase = self.delivery_phase_s() + 1e-6
        recs: list[BaseModel] = []
        now = self.clock.now()
        k = math.floor((now - phase) / period + 1e-9) + 1  # the next delivery after now
        while True:
            t_frame = k * period + phase
            # an identification's steps and setpoints fall between the deliveries
            t_ident = self._exp.next_due_s() if self._exp is not None else math.inf
            t = min(t_frame, max(t_ident, self.clock.now() + 1e-6))
            if t > t_end_s + 1e-12:
                break
            self.clock.set(t)
            for r in self.tick():
                recs.append(r)
                if on_record is not None:
                    on_record(r)
            if t >= t_frame - 1e-12:
                k += 1
        return recs

    # ----------------------------------------------------------------- real time
    def run(self, stop: threading.Event, on_record: Callable[[BaseModel], None],
            on_preview: Callable[[np.ndarray], None] | None = None,
            preview_period_s: float = 0.1) -> None:
        """Real time: tick on absolute deadlines (due += period) until ``stop`` is set.

        The objects alive at the start (the imports', the config's: ~70 000) are frozen out
        of the cyclic garbage collector while it runs (``gc.freeze``): a full collection
        that scans them stopped the loop for ~30 ms on an idle machine and ~100 ms on a
        busy one, as long as the robot's setpoint watchdog (``robot.watchdog_s``), which
        then stopped the robot (STALE_SETPOINT). Frozen, a collection scans only what the
        loop made since (< 2 ms measured)."""
        if not self._started:
            gc.collect()  # before the robot's watchdogs are armed
            self.start()
        gc.freeze()
        try:
            self._run_realtime(stop, on_record, on_preview, preview_period_s)
        finally:
            gc.unfreeze()

    def _run_realtime(self, stop: threading.Event, on_record: Callable[[BaseModel], None],
                      on_preview: Callable[[np.ndarray], None] | None,
                      preview_period_s: float) -> None:
        tick_s = self.cfg.camera.frame_period_s / 4
        due = time.monotonic()
        last_preview = -math.inf
        overlay_asked = False
        while not stop.is_set() and not self.shutdown_requested:
            preview_due = (on_preview is not None
                           and time.monotonic() - last_preview >= preview_period_s)
            if preview_due and not overlay_asked:
                self.loop.request_overlay()  # drawn on the next frame only
                overlay_asked = True
            n_frames = self._frames
            for r in self.tick():
                on_record(r)
            if preview_due and self._frames > n_frames:
                last_preview = time.monotonic()
                overlay_asked = False
                img = self.preview()
                if img is not None:
                    on_preview(img)
            # an identification sends its setpoints on the robot's cycle: finer ticks
            period = (tick_s if self._exp is None or self._exp.uses_loop
                      else min(tick_s, IDENT_TICK_S))
            due += period
            delay = due - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            else:
                self._overruns += 1
                if delay < -10 * period:  # far behind (debugger, suspend): resynchronise
                    due = time.monotonic()
            self._trim_history()

    def _trim_history(self) -> None:
        """Real time, a booth day: forget balls that ended 5 s ago (the world's and the
        sent hits) and old hit events (~2 MB an hour otherwise); simulated time keeps all
        (the evaluation scores from them)."""
        if self.world is not None and len(self.world.balls) > 12:
            self.world.prune(self.clock.now() - 5.0)
            if len(self.sent_hits) > 100:
                del self.sent_hits[:50]
        if len(self.hit_events) > 200:
            del self.hit_events[:100]

    # ---------------------------------------------------------------------- status
    def status(self) -> LoopStatus:
        now = self.clock.now()
        fps = 0.0
        if len(self._fps_t) >= 2 and self._fps_t[-1] > self._fps_t[0]:
            fps = (len(self._fps_t) - 1) / (self._fps_t[-1] - self._fps_t[0])
        cam_state = "disconnected" if self.camera is None else self._camera_state
        can_state = "disconnected" if self.link is None else getattr(self.link, "link_state",
                                                                      "ok")
        st = self._state
        robot_status = "unknown" if st is None else str(st.status)
        robot_fault = None
        if st is not None and st.status in ("fault", "estop") and st.fault_code:
            # the robot's own fault (its watchdog, a limit): the robot's, not the bus's
            robot_fault = fault_name(st.fault_code)
        can_error = None if self.link is None else getattr(self.link, "fault_reason", None)
        if self._feedback_state == "lost":
            can_state = "fault"
            can_error = can_error or (f"no robot feedback for more than "
                                      f"can.feedback_timeout_s = "
                                      f"{self.cfg.can.feedback_timeout_s} s")
        if self._estopped:
            robot_status = "estop"
        mode = Mode(self._exp.telemetry_mode) if self._exp is not None else self.loop.mode
        return LoopStatus(t_s=now, mode=mode, fps=fps, frames=self._frames,
                          overruns=self._overruns, e2e_latency_ms=self._e2e_ms,
                          stages=self._stats.snapshot(), camera_state=cam_state,
                          can_state=can_state, can_error=can_error,
                          robot_status=robot_status,
                          robot_fault=robot_fault,
                          faults=list(self._faults)[-5:], balls=self._balls, hits=self._hits,
                          rss_mb=rss_mb(), table_bounce=self._table_bounce(),
                          reference=self.loop.reference_state())

    def _table_bounce(self) -> TableBounce:
        learned = self.loop.bounce_learning
        e, mu = learned.estimate(table_priors(self.loop.cfg))
        return TableBounce(restitution=e, friction=mu, rebounds=learned.n_rebounds,
                           observed=learned.summary())

    def raw_frame(self) -> np.ndarray | None:
        """The newest camera image as it came (BGR, no overlays), or None before the first:
        what a calibration captures on a real rig."""
        f = self._last_frame
        return None if f is None else f.image

    def preview(self) -> np.ndarray | None:
        """The newest frame with the vision overlays (BGR), or None before the first."""
        f = self._last_frame
        if f is None:
            return None
        try:
            ov = self.loop.vision.last_overlay()
        except Exception:
            ov = None
        return ov if ov is not None else f.image


class DirectRobotLink:
    """An in-process stand-in for link + CAN node around ``RobotModel`` (used only when the
    CAN modules are absent): same model, same commands, no bus."""

    def __init__(self, cfg: RigConfig, clock) -> None:
        from core.control.limits import SetpointLimiter
        from core.sim.robot import RobotModel

        self.cfg = cfg
        self.clock = clock
        self.model = RobotModel(cfg, t0_s=clock.now())
        self.limiter = SetpointLimiter(cfg.workspace)  # as RobotLink: safety on every send
        self._estop = False

    def connect(self) -> None:
        pass

    def run_until(self, t_s: float) -> None:
        self.model.advance(t_s)

    def state(self) -> RobotState:
        from core.frames import RobotStatus

        t = self.model.t_s
        st = RobotStatus.ESTOP if self._estop else RobotStatus.OK
        return RobotState(t_s=t, xyz_robot=self.model.feedback_xyz, status=st,
                          stroke_active=self.model.stroke_active)

    def send_setpoint(self, sp: Setpoint) -> Setpoint:
        if self._estop:
            raise ValueError("emergency stop active: setpoint refused")
        now = self.clock.now()
        if self.limiter.position is None:
            self.limiter.reset(self.model.feedback_xyz, now)
        xyz = self.limiter.apply(self.limiter.validate(sp.as_array()), now)
        self.model.command(xyz, now)
        return Setpoint(float(xyz[0]), float(xyz[1]), float(xyz[2]), now)

    def send_hit(self, cmd) -> None:
        if not self._estop:
            self.model.start_stroke(max(cmd.t_start_s, self.clock.now()))

    def heartbeat(self) -> None:
        pass

    def estop(self) -> None:
        self._estop = True

    def reset_fault(self) -> None:
        self._estop = False

    def start(self) -> None:  # real time: advanced by the runtime's tick instead
        pass


__all__ = ["STAGES", "DirectRobotLink", "RigRuntime", "launcher_feed"]
