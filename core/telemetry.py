"""The one schema shared by the loop, the API, the 3-D scene and the web UI.

The loop process emits ``Telemetry`` records (one per camera frame, "latest wins" on the
way out) and ``HitEvent`` records (one per ball, when its true-or-estimated crossing is
scored). Commands flow the other way as ``Command`` records. Everything is a small pydantic
model so it serialises to JSON for the WebSocket and validates on the way in.

Units: SI, robot frame (see ``core.frames``); pixels only in ``ball_px``.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

from core.predict.bounce_learning import ReboundSummary


class Mode(StrEnum):
    """Operator modes (SPEC section 5)."""

    IDLE = "idle"  # parked, setpoints held at the park position
    TRACKING = "tracking"  # PD on the camera error
    KALMAN = "kalman"  # prediction / Kalman filter + discrete predictor
    POLY = "poly"  # prediction / polynomial fit + continuous predictor
    EKF = "ekf"  # prediction / drag- and spin-aware extended Kalman filter
    IDENTIFICATION = "identification"  # white-noise experiment (SPEC section 7)


PREDICTION_MODES = frozenset({Mode.KALMAN, Mode.POLY, Mode.EKF})

Vec3 = tuple[float, float, float]


class _Rec(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ImpactRec(_Rec):
    x_m: float
    z_m: float
    t_s: float
    sigma_x_m: float | None = None
    sigma_z_m: float | None = None


class Telemetry(_Rec):
    """One camera frame's worth of state, as the loop saw it."""

    kind: Literal["telemetry"] = "telemetry"
    seq: int
    t_s: float  # loop clock when this frame was processed
    t_capture_s: float | None = None
    mode: Mode
    focus: bool = False
    trace_id: int | None = None
    ball_px: tuple[float, float] | None = None  # (col, row) of the focus centroid
    ball_xyz_robot: Vec3 | None = None
    #: earlier images of a trace that just became the focus, measured now (oldest first)
    backlog_xyz_robot: list[Vec3] = Field(default_factory=list)
    impact: ImpactRec | None = None
    predicted_path: list[Vec3] = Field(default_factory=list)  # sampled until Y = 0
    bounces: list[Vec3] = Field(default_factory=list)
    robot_xyz: Vec3 | None = None
    setpoint_xyz: Vec3 | None = None
    lens_xyz: Vec3 | None = None
    #: what placed this image's lens at its capture: the reference markers in it
    #: (``[reference]``), the robot's reports, or nothing yet (None)
    lens_source: Literal["reference", "feedback"] | None = None
    #: with ``reference.enabled``: why this image's markers gave no lens position
    reference_reject: str | None = None
    timings_ms: dict[str, float] = Field(default_factory=dict)  # per stage, this frame
    faults: list[str] = Field(default_factory=list)


class HitEvent(_Rec):
    """The score of one ball (SPEC section 2) or, on a real rig, the robot's best estimate."""

    kind: Literal["hit"] = "hit"
    ball_id: int
    t_cross_s: float
    hit: bool
    dx_m: float
    dz_m: float
    hit_timing_error_s: float | None = None
    reachable: bool = True
    mode: Mode


class StageStats(_Rec):
    last_ms: float = 0.0
    mean_ms: float = 0.0
    p95_ms: float = 0.0
    worst_ms: float = 0.0


class TableBounce(_Rec):
    """The table's bounce the EKF uses now: learned from the rebounds it watched this session
    (``core.predict.bounce_learning``), the priors (calibrated or the literature's) before the
    first. ``observed``: the rebounds alone (``ReboundSummary``: counts, medians, standard
    errors), what the table-bounce calibration stores."""

    restitution: float
    friction: float
    rebounds: int = 0
    observed: ReboundSummary | None = None


class ReferenceState(_Rec):
    """With ``reference.enabled``: the share of the newest images (at most
    ``core.loop.REFERENCE_WINDOW``) whose lens the markers placed, and why the newest one
    that they did not place was refused."""

    share: float = Field(ge=0, le=1)
    images: int = Field(ge=0)
    last_reject: str | None = None


class LoopStatus(_Rec):
    """The loop's health, reported about once a second."""

    kind: Literal["status"] = "status"
    t_s: float
    mode: Mode
    fps: float = 0.0
    frames: int = 0
    overruns: int = 0
    e2e_latency_ms: float | None = None  # capture -> setpoint on the bus (the capture time
    # is arrival - camera.latency_s for a real camera: the configured latency, not measured)
    stages: dict[str, StageStats] = Field(default_factory=dict)
    camera_state: str = "unknown"  # ok | dropout | disconnected
    can_state: str = "unknown"  # ok | fault | disconnected
    can_error: str | None = None  # why can_state is fault (the link's reason), else None
    robot_status: str = "unknown"
    robot_fault: str | None = None  # the robot's fault code while it is in fault (e.g.
    faults: list[str] = Field(default_factory=list)  # HEARTBEAT_LOSS), else None
    balls: int = 0
    hits: int = 0
    rss_mb: float | None = None
    table_bounce: TableBounce | None = None
    reference: ReferenceState | None = None


# ------------------------------------------------------------------------------- commands
class SetMode(_Rec):
    cmd: Literal["set_mode"] = "set_mode"
    mode: Mode


class SetTracer(_Rec):
    """New tracer thresholds (a full ``TracerConfig`` dump); take effect on the next frame."""

    cmd: Literal["set_tracer"] = "set_tracer"
    tracer: dict[str, Any]


class ApplyConfig(_Rec):
    """Replace the running rig configuration (a full, already validated ``RigConfig`` dump)."""

    cmd: Literal["apply_config"] = "apply_config"
    config: dict[str, Any]


class EStop(_Rec):
    cmd: Literal["estop"] = "estop"


class ResetFault(_Rec):
    cmd: Literal["reset_fault"] = "reset_fault"


class Shutdown(_Rec):
    cmd: Literal["shutdown"] = "shutdown"


class StartIdentification(_Rec):
    """Run the white-noise identification on this rig's camera and robot
    (``core.ident.live``): a ball must hang still in front of the camera."""

    cmd: Literal["start_identification"] = "start_identification"
    run_id: int = Field(ge=0)
    duration_s: float = Field(ge=25, le=3600)
    axes: Literal["x", "z", "xz"] = "xz"
    noise_sigma_m: float = Field(gt=0, le=0.1)
    seed: int = Field(default=0, ge=0, le=2**31)


class StartPoseSurvey(_Rec):
    """Visit robot poses and measure a ball hanging still in view at each
    (``core.calib.pose_survey``: the offset and the optical-axis procedures)."""

    cmd: Literal["start_pose_survey"] = "start_pose_survey"
    run_id: int = Field(ge=0)
    poses: list[Vec3] = Field(min_length=1, max_length=20)
    settle_s: float = Field(default=1.0, ge=0, le=10)
    frames: int = Field(default=10, ge=1, le=200)
    #: where the still ball hangs (robot frame, m; the offset procedure's): the first pose
    #: takes only a ball near it; None: the first orange set it sees
    ball_xyz_m: Vec3 | None = None


class StartTableWatch(_Rec):
    """Park low and watch the table's bounces for ``duration_s``, keeping the balls'
    measured tracks (``core.calib.table_watch``: the table-height procedure)."""

    cmd: Literal["start_table_watch"] = "start_table_watch"
    run_id: int = Field(ge=0)
    duration_s: float = Field(default=60.0, ge=5, le=600)


class StartMarkerSweep(_Rec):
    """Sweep the robot across the workspace for ``duration_s`` with the reference markers in
    view, keeping the markers' lens fixes and the robot's reports (``core.calib.marker_sweep``:
    the delay-markers procedure)."""

    cmd: Literal["start_marker_sweep"] = "start_marker_sweep"
    run_id: int = Field(ge=0)
    duration_s: float = Field(default=20.0, ge=5, le=120)


class StopExperiment(_Rec):
    """End the running experiment early: an identification's recording so far and a table
    watch's tracks so far are its result; a pose survey's poses so far are reported, but
    the procedures need every pose."""

    cmd: Literal["stop_experiment"] = "stop_experiment"


class ExperimentRecord(_Rec):
    """A live experiment's progress (about once a second) and its end: ``experiment``
    identification | pose_survey | table_watch | marker_sweep; ``state`` running | done | stopped |
    failed (``error`` why); ``recording`` (the end only, not failed): an identification's
    ``core.ident.experiment.Recording.to_dict()``, a survey's
    ``core.calib.pose_survey.SurveyResult.to_dict()``, a watch's
    ``core.calib.table_watch.LiveTableWatch.result_dict()``, a sweep's
    ``core.calib.marker_sweep.LiveMarkerSweep.result_dict()``."""

    kind: Literal["experiment"] = "experiment"
    experiment: Literal["identification", "pose_survey", "table_watch",
                        "marker_sweep"] = "identification"
    run_id: int
    state: Literal["running", "done", "stopped", "failed"]
    progress: float = 0.0
    samples: int = 0
    error: str | None = None
    recording: dict[str, Any] | None = None


Command = Annotated[
    SetMode | SetTracer | ApplyConfig | EStop | ResetFault | Shutdown | StartIdentification
    | StartPoseSurvey | StartTableWatch | StartMarkerSweep | StopExperiment,
    Field(discriminator="cmd"),
]

#: Parses a JSON-ish command mapping into its ``Command`` record (built once).
COMMAND_ADAPTER: TypeAdapter = TypeAdapter(Command)
