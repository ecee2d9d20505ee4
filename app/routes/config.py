"""GET/PUT /api/config: the running rig configuration (``core.config.RigConfig``)."""

from __future__ import annotations

import asyncio
import json

from fastapi import APIRouter, HTTPException, Request
from pydantic import BaseModel, ValidationError

from app.routes.deps import AUTH_RESPONSES, Operator, SupervisorDep, loop_call
from app.routes.tracer import validate_tracer
from app.schemas import ErrorResponse
from core.config import RigConfig

router = APIRouter(prefix="/api/config", tags=["config"])

#: Sections with their own versioned store (history, roll-back): a PUT of the whole
#: configuration must carry them as they are, never change them behind the store's back.
VERSIONED = {
    "calibration": "store a new version with POST /api/calibration (or activate one with "
                   "POST /api/calibration/activate/{version})",
    "robot_model": "identify one (POST /api/identify, then /api/identify/apply) or activate "
                   "a stored version with POST /api/robot-model/activate/{version}",
}


def versioned_changes(old: RigConfig, new: RigConfig) -> list[str]:
    """Why ``new`` may not replace ``old`` through PUT /api/config: one line per versioned
    section that differs (empty: it may)."""
    out = []
    for name, how in VERSIONED.items():
        if getattr(new, name) != getattr(old, name):
            out.append(f"body.{name}: differs from the active {name} (version "
                       f"{getattr(old, name).version}); it is versioned: {how}")
    return out


@router.get("", response_model=RigConfig)
def get_config(sup: SupervisorDep) -> RigConfig:
    return sup.config


def _missing_keys(model: type[BaseModel], data, prefix: str = "") -> list[str]:
    """Dotted keys of ``model`` (and its sub-models) absent from ``data``."""
    out = []
    for name, f in model.model_fields.items():
        key = f"{prefix}{name}"
        if not isinstance(data, dict) or name not in data:
            out.append(key)
            continue
        sub = f.annotation
        if isinstance(sub, type) and issubclass(sub, BaseModel):
            out += _missing_keys(sub, data[name], f"{key}.")
    return out


@router.put("", response_model=RigConfig,
            openapi_extra={"requestBody": {"required": True, "content": {"application/json": {
                "schema": {"$ref": "#/components/schemas/RigConfig"}}}}},
            responses={**AUTH_RESPONSES,
                       422: {"description": "invalid (names the key)", "model": ErrorResponse},
                       409: {"description": "refused by the loop, or a versioned section "
                                  "(calibration, robot_model) changed", "model": ErrorResponse},
                       503: {"description": "loop not running", "model": ErrorResponse}})
async def put_config(request: Request, sup: SupervisorDep, _op: Operator) -> RigConfig:
    """Replace the running configuration: a full RigConfig, validated strictly (unknown keys
    refused, no type coercion). The loop takes it on the next frame (or refuses, 409, e.g.
    camera/CAN changes that need a restart); it is also what a restarted loop starts with.
    The versioned sections (``calibration``, ``robot_model``) must be the active ones (409
    otherwise: they change through their own endpoints, which keep their history)."""
    raw = await request.body()
    try:
        body = RigConfig.model_validate_json(raw, strict=True)
    except ValidationError as err:
        detail = "; ".join(
            f"body.{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" if e["loc"]
            else f"body: {e['msg']}" for e in err.errors())
        raise HTTPException(422, detail=detail) from None
    missing = _missing_keys(RigConfig, json.loads(raw))
    if missing:  # a partial body would reset what it leaves out to the defaults
        raise HTTPException(422, detail=f"body: a full configuration is needed (GET "
                                        f"/api/config, change, PUT); missing: "
                                        f"{', '.join(missing[:10])}"
                                        f"{' ...' if len(missing) > 10 else ''}")
    validate_tracer(body.tracer.model_dump())  # the sliders' operator ranges hold here too

    def check_and_apply() -> None:
        # one step under the config lock: a calibration activated between the check and
        # the apply would otherwise be overwritten by this body's older one
        with sup.config_lock:
            why = versioned_changes(sup.config, body)
            if why:
                raise HTTPException(409, detail="; ".join(why))
            loop_call(sup.apply_config, body)

    await asyncio.to_thread(check_and_apply)
    return sup.config


@router.post("/reset", response_model=RigConfig,
             responses={**AUTH_RESPONSES,
                        409: {"description": "refused by the loop (a change that needs a "
                                             "restart)", "model": ErrorResponse},
                        503: {"description": "loop not running", "model": ErrorResponse}})
async def reset_config(request: Request, sup: SupervisorDep, _op: Operator) -> RigConfig:
    """Back to the rig file's settings: the running configuration becomes the rig file's,
    with the active calibration and robot model (their versions are untouched), and the
    operator's kept changes (``app.settings_store``, ``settings.json``) are dropped."""
    base = request.app.state.kept_settings.base

    def apply() -> None:
        with sup.config_lock:
            cur = sup.config
            loop_call(sup.apply_config, base.model_copy(update={
                "calibration": cur.calibration, "robot_model": cur.robot_model}))

    await asyncio.to_thread(apply)
    return sup.config
