"""Request and response bodies of the HTTP API (separate from the loop's record schema)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictStr

from core.config import CalibrationConfig, TracerConfig
from core.telemetry import Mode


class _Body(BaseModel):
    # NaN and infinities are refused as such ("Input should be a finite number"), not by
    # whichever bound they happen to fail
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ModeRequest(_Body):
    mode: Mode = Field(description="idle | tracking | kalman | poly | ekf (identification is "
                                   "refused here: POST /api/identify starts it)")


class ModeResponse(_Body):
    mode: Mode
    modes: list[Mode] = Field(default_factory=lambda: list(Mode))


class SliderRange(_Body):
    kind: Literal["float", "int", "bool"] = "float"
    min: float
    max: float
    step: float


class TracerResponse(_Body):
    tracer: TracerConfig
    ranges: dict[str, SliderRange]


class CalibrationIn(_Body):
    """A new calibration. ``version``/``created`` are assigned by the store."""

    image_distance_px: StrictFloat = Field(gt=10, le=100_000)
    kappa: StrictFloat = Field(ge=-1.0, le=1.0)
    optical_axis_px: tuple[StrictFloat, StrictFloat]
    lens_offset_m: tuple[StrictFloat, StrictFloat, StrictFloat]
    table_z_m: StrictFloat
    # the colour procedure's table (calibration.colour_table); left out = the active one's
    # (a calibration posted by hand keeps the venue's colour table), null = none
    colour_table: StrictStr | None = Field(None, max_length=1000)
    # the table-bounce procedure's (restitution, friction) (calibration.table_bounce); left
    # out = the active one's (a session's learning is not dropped by a hand-posted
    # calibration), null = none (the EKF's literature priors)
    table_bounce: tuple[StrictFloat, StrictFloat] | None = None
    note: StrictStr = Field("", max_length=200)


class CalibrationVersion(_Body):
    version: int
    created: str
    active: bool


class CalibrationResponse(_Body):
    active: CalibrationConfig
    versions: list[CalibrationVersion]


class EStopResponse(_Body):
    estop: bool
    confirmed_by_loop: bool
    detail: str


class OkResponse(_Body):
    ok: bool = True
    detail: str = ""


class HitStatsResponse(_Body):
    balls: int
    # the headline figures are this mode's (the newest ball played other than idle)
    mode: str | None = None
    hits: int
    reachable: int
    hit_rate: float | None
    window: int
    hit_rate_window: float | None
    by_mode: dict[str, dict[str, Any]] = {}
    recent: list[dict[str, Any]]


class StatusResponse(_Body):
    process: dict[str, Any]
    mode: str
    estop_latched: bool
    fault: str | None
    loop: dict[str, Any] | None
    channel: dict[str, Any]
    hits: dict[str, Any]
    telemetry_clients: int
    dev_mode: bool
    viser_port: int | None
    calibration_version: int | None  # None: the store's pointer file cannot be read
    calibration_error: str | None = None
    #: the running settings are not the rig file's (the operator's, kept in settings.json)
    settings_changed: bool | None = None


class ErrorResponse(BaseModel):
    """Every 4xx/5xx body: ``detail`` names the field and the reason, e.g.
    "body.mode: Input should be 'idle', ..." or "tracer.min_fill: ... outside ...";
    ``errors`` lists request-validation problems one by one."""

    detail: str
    errors: list[dict[str, Any]] | None = None
