"""GET/PUT /api/config: the running rig configuration (``core.config.RigConfig``)."""

from __future__ import annotations

from fastapi import APIRouter

from app.routes.deps import AUTH_RESPONSES, Operator, SupervisorDep, loop_call
from core.config import RigConfig

router = APIRouter(prefix="/api/config", tags=["config"])


@router.get("", response_model=RigConfig)
def get_config(sup: SupervisorDep) -> RigConfig:
    return sup.config


@router.put("", response_model=RigConfig,
            responses={**AUTH_RESPONSES, 422: {"description": "invalid (names the key)"},
                       409: {"description": "refused by the loop"},
                       503: {"description": "loop not running"}})
def put_config(body: RigConfig, sup: SupervisorDep, _op: Operator) -> RigConfig:
    """Replace the running configuration (validated; unknown keys refused). The loop takes
    it on the next frame; it is also what a restarted loop starts with."""
    loop_call(sup.apply_config, body)
    return sup.config
