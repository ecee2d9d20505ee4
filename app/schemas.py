"""Request and response bodies of the HTTP API (separate from the loop's record schema)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model

from core.config import CalibrationConfig, TracerConfig
from core.telemetry import Mode


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ModeRequest(_Body):
    mode: Mode = Field(description="idle | tracking | kalman | poly | ekf | identification")


class ModeResponse(_Body):
    mode: Mode
    modes: list[Mode] = Field(default_factory=lambda: list(Mode))


def _optional_fields(model: type[BaseModel]) -> dict[str, Any]:
    return {name: (f.annotation | None, None) for name, f in model.model_fields.items()}


#: Any subset of the tracer thresholds (every field of TracerConfig, all optional); the
#: merged result is validated by TracerConfig and the operator ranges.
TracerPatch = create_model("TracerPatch", __config__=ConfigDict(extra="forbid"),
                           **_optional_fields(TracerConfig))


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

    image_distance_px: float = Field(gt=10, le=100_000)
    kappa: float = Field(ge=-1.0, le=1.0)
    optical_axis_px: tuple[float, float]
    lens_offset_m: tuple[float, float, float]
    table_z_m: float
    note: str = Field("", max_length=200)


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
    hits: int
    reachable: int
    hit_rate: float | None
    window: int
    hit_rate_window: float | None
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
    calibration_version: int
