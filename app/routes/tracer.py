"""GET/PUT/PATCH /api/tracer: the tracer thresholds (seed pixels; see TracerConfig).

A change is validated twice - by ``TracerConfig`` (the rig's own limits) and by the
operator ranges below (what the sliders allow) - and takes effect on the next frame. A
refused change names the field and leaves the running thresholds unchanged.
"""

from __future__ import annotations

from fastapi import APIRouter, HTTPException
from pydantic import ValidationError

from app.routes.deps import AUTH_RESPONSES, Operator, SupervisorDep, loop_call
from app.schemas import SliderRange, TracerPatch, TracerResponse
from core.config import TracerConfig, format_validation_error

router = APIRouter(prefix="/api/tracer", tags=["tracer"])

RANGES: dict[str, SliderRange] = {
    "min_m00_seed_px2": SliderRange(min=0, max=200, step=1),
    "min_fill": SliderRange(min=0, max=2, step=0.01),
    "min_trace_length": SliderRange(min=2, max=50, step=1),
    "max_vert_accel_seed_px": SliderRange(min=-2, max=0.5, step=0.001),
    "max_trace_age_s": SliderRange(min=0.05, max=3, step=0.01),
    "max_step_u_seed_px": SliderRange(min=1, max=300, step=1),
    "max_step_v_seed_px": SliderRange(min=1, max=300, step=1),
    "max_chi2": SliderRange(min=0.1, max=50, step=0.1),
    "roi_half_size_seed_px": SliderRange(min=5, max=200, step=1),
    "max_missed_frames": SliderRange(min=0, max=100, step=1),
}
assert set(RANGES) == set(TracerConfig.model_fields), "every tracer field needs a range"

_ERR = {**AUTH_RESPONSES, 422: {"description": "a threshold out of range (names the field)"},
        409: {"description": "refused by the loop"}, 503: {"description": "loop not running"}}


def validate_tracer(values: dict) -> TracerConfig:
    try:
        cfg = TracerConfig.model_validate(values)
    except ValidationError as err:
        raise HTTPException(422, detail=format_validation_error(err, "tracer")) from None
    for name, r in RANGES.items():
        v = getattr(cfg, name)
        if not r.min <= v <= r.max:
            raise HTTPException(422, detail=f"tracer.{name}: {v} is outside the allowed "
                                            f"range [{r.min}, {r.max}]")
    return cfg


def _respond(sup) -> TracerResponse:
    return TracerResponse(tracer=sup.config.tracer, ranges=RANGES)


@router.get("", response_model=TracerResponse)
def get_tracer(sup: SupervisorDep) -> TracerResponse:
    return _respond(sup)


@router.patch("", response_model=TracerResponse, responses=_ERR)
def patch_tracer(body: TracerPatch, sup: SupervisorDep, _op: Operator) -> TracerResponse:
    """Change some thresholds (the slider path)."""
    merged = {**sup.config.tracer.model_dump(), **body.model_dump(exclude_none=True)}
    cfg = validate_tracer(merged)
    loop_call(sup.set_tracer, cfg.model_dump())
    return _respond(sup)


@router.put("", response_model=TracerResponse, responses=_ERR)
def put_tracer(body: TracerConfig, sup: SupervisorDep, _op: Operator) -> TracerResponse:
    """Replace all thresholds."""
    cfg = validate_tracer(body.model_dump())
    loop_call(sup.set_tracer, cfg.model_dump())
    return _respond(sup)
