"""GET/PUT/PATCH /api/tracer: the tracer thresholds (seed pixels; see TracerConfig).

A change is validated twice - by ``TracerConfig`` (the rig's own limits) and by the
operator ranges below (what the sliders allow) - and takes effect on the next frame. A
refused change names the field and leaves the running thresholds unchanged.
"""

from __future__ import annotations

import math
from typing import Annotated

from fastapi import APIRouter, HTTPException
from pydantic import (
    ConfigDict,
    Field,
    StrictBool,
    ValidationError,
    create_model,
    field_validator,
)

from app.routes.deps import AUTH_RESPONSES, Operator, SupervisorDep, loop_call
from app.schemas import ErrorResponse, SliderRange, TracerResponse
from core.config import TracerConfig

router = APIRouter(prefix="/api/tracer", tags=["tracer"])

#: The operator's slider ranges (seed pixels); fields not listed get a range from their
#: TracerConfig limits (see ``_derived_range``).
KNOWN_RANGES: dict[str, SliderRange] = {
    "min_m00_seed_px2": SliderRange(min=0, max=200, step=1),
    "min_fill": SliderRange(min=0, max=2, step=0.01),
    "min_trace_length": SliderRange(kind="int", min=4, max=50, step=1),
    "max_vert_accel_seed_px": SliderRange(min=-2, max=0.5, step=0.001),
    "max_trace_age_s": SliderRange(min=0.05, max=3, step=0.01),
    "max_step_u_seed_px": SliderRange(min=1, max=300, step=1),
    "max_step_v_seed_px": SliderRange(min=1, max=300, step=1),
    "max_chi2": SliderRange(min=0.1, max=50, step=0.1),
    "roi_half_size_seed_px": SliderRange(min=5, max=200, step=1),
    "max_missed_frames": SliderRange(kind="int", min=0, max=100, step=1),
}


def _derived_range(name: str, field) -> SliderRange:
    """A slider range from a field's own limits: [ge|gt|0, le|lt|10 x default]; an open
    bound (gt/lt) is moved one slider step inside, so every slider position is accepted."""
    if field.annotation is bool:
        return SliderRange(kind="bool", min=0, max=1, step=1)
    lo = hi = None
    lo_open = hi_open = False
    for m in field.metadata:
        if getattr(m, "ge", None) is not None:
            lo, lo_open = m.ge, False
        if getattr(m, "gt", None) is not None:
            lo, lo_open = m.gt, True
        if getattr(m, "le", None) is not None:
            hi, hi_open = m.le, False
        if getattr(m, "lt", None) is not None:
            hi, hi_open = m.lt, True
    default = field.default if isinstance(field.default, int | float) else 1.0
    lo = float(lo) if lo is not None else min(0.0, 10 * default)
    hi = float(hi) if hi is not None else max(10 * abs(default), lo + 1.0)
    step = 1.0 if field.annotation is int else (hi - lo) / 1000
    lo, hi = lo + step * lo_open, hi - step * hi_open
    if field.annotation is int:
        return SliderRange(kind="int", min=lo, max=hi, step=1)
    return SliderRange(min=lo, max=hi, step=step)


RANGES: dict[str, SliderRange] = {
    name: KNOWN_RANGES.get(name) or _derived_range(name, f)
    for name, f in TracerConfig.model_fields.items()}

_ERR = {**AUTH_RESPONSES,
        422: {"description": "a threshold out of range (names the field)",
              "model": ErrorResponse},
        409: {"description": "refused by the loop", "model": ErrorResponse},
        503: {"description": "loop not running", "model": ErrorResponse}}


def _json_number(v):
    """Numbers only: a JSON true/false or "12" is not a threshold."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ValueError("must be a number")
    return v


def _request_field(name: str, field, optional: bool):
    """The request-side type of one threshold: TracerConfig's own constraints plus the
    operator range; strict types (0/1 are not booleans, false is not a number)."""
    r = RANGES[name]
    if field.annotation is bool:
        ann = StrictBool
    else:
        kw: dict = {"ge": r.min, "le": r.max}
        for m in field.metadata:  # TracerConfig's own limits, where tighter
            for k in ("gt", "ge", "lt", "le"):
                v = getattr(m, k, None)
                if v is None:
                    continue
                if k in ("gt", "ge") and v >= kw.get("ge", -math.inf):
                    kw[k] = v
                    if k == "gt":
                        kw.pop("ge", None) if v >= r.min else kw.pop("gt")
                elif k in ("lt", "le") and v <= kw.get("le", math.inf):
                    kw[k] = v
                    if k == "lt":
                        kw.pop("le", None)
        ann = Annotated[field.annotation, Field(**kw)]
    if optional:
        return (ann | None, None)
    return (ann, ...)  # PUT replaces all: an omitted threshold is an error, not a reset


_CFG = ConfigDict(extra="forbid", allow_inf_nan=False)
#: PUT body: every threshold
_NUMBERS = [n for n, f in TracerConfig.model_fields.items() if f.annotation is not bool]
_VALIDATORS = {"numbers_only": field_validator(*_NUMBERS, mode="before")(
    lambda v: v if v is None else _json_number(v))}
TracerIn = create_model("TracerIn", __config__=_CFG, __validators__=_VALIDATORS, **{
    n: _request_field(n, f, False) for n, f in TracerConfig.model_fields.items()})
#: PATCH body: any subset of the thresholds
TracerPatch = create_model("TracerPatch", __config__=_CFG, __validators__=_VALIDATORS, **{
    n: _request_field(n, f, True) for n, f in TracerConfig.model_fields.items()})


def validate_tracer(values: dict) -> TracerConfig:
    try:
        cfg = TracerConfig.model_validate(values)
    except ValidationError as err:
        detail = "; ".join(
            f"tracer.{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in err.errors())
        raise HTTPException(422, detail=detail) from None
    for name, r in RANGES.items():
        v = getattr(cfg, name)
        if r.kind != "bool" and not r.min <= v <= r.max:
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
    nulls = sorted(n for n in body.model_fields_set if getattr(body, n) is None)
    if nulls:
        raise HTTPException(422, detail="; ".join(
            f"body.{n}: null is not a value (leave the field out to keep it)" for n in nulls))
    change = body.model_dump(exclude_none=True)

    def merge(current: dict) -> dict:
        return validate_tracer({**current, **change}).model_dump()

    loop_call(sup.patch_tracer, merge)
    return _respond(sup)


@router.put("", response_model=TracerResponse, responses=_ERR)
def put_tracer(body: TracerIn, sup: SupervisorDep, _op: Operator) -> TracerResponse:
    """Replace all thresholds."""
    cfg = validate_tracer(body.model_dump())
    loop_call(sup.set_tracer, cfg.model_dump())
    return _respond(sup)
