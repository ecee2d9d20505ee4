"""Shared dependencies as ``Annotated`` aliases (resources live on ``app.state``)."""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import Depends, HTTPException, Request, Security, status
from fastapi.security import APIKeyHeader

from app.calib_store import CalibrationError, CalibrationStore
from app.hub import TelemetryHub
from app.schemas import ErrorResponse
from app.settings import Settings
from app.supervisor import CommandRefused, LoopUnavailable, Supervisor

operator_key = APIKeyHeader(
    name="X-Operator-Token", auto_error=False, scheme_name="OperatorToken",
    description="The operator token (printed by `pongbot serve` in development mode).")


def get_supervisor(request: Request) -> Supervisor:
    return request.app.state.supervisor


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_store(request: Request) -> CalibrationStore:
    return request.app.state.calib_store


def get_hub(request: Request) -> TelemetryHub:
    return request.app.state.hub


SupervisorDep = Annotated[Supervisor, Depends(get_supervisor)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[CalibrationStore, Depends(get_store)]
HubDep = Annotated[TelemetryHub, Depends(get_hub)]


def require_operator(settings: SettingsDep,
                     token: Annotated[str | None, Security(operator_key)] = None) -> str:
    """401 without a token, 403 with a wrong one."""
    if not token:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED,
                            detail="X-Operator-Token header missing: operator token required",
                            headers={"WWW-Authenticate": "APIKey"})
    if not secrets.compare_digest(token.encode(), settings.operator_token.encode()):
        raise HTTPException(status.HTTP_403_FORBIDDEN,
                            detail="X-Operator-Token: wrong operator token")
    return token


Operator = Annotated[str, Depends(require_operator)]

#: responses documented on every operator route
AUTH_RESPONSES = {401: {"description": "operator token missing", "model": ErrorResponse},
                  403: {"description": "operator token wrong", "model": ErrorResponse}}


def loop_call(fn, *args):
    """Run a supervisor command; map the loop's refusal to 409 and absence to 503."""
    try:
        return fn(*args)
    except CommandRefused as err:
        raise HTTPException(status.HTTP_409_CONFLICT, detail=f"refused by the loop: {err}")\
            from None
    except LoopUnavailable as err:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, detail=str(err)) from None


def apply_then_commit(sup: Supervisor, cfg, commit, label: str):
    """Apply ``cfg`` to the running loop hot, then ``commit()`` the store change and
    return its result. If the store refuses (disk trouble, an unreadable pointer file, a
    version taken meanwhile) the previous configuration is applied again and 409 names
    why, so the loop and the store stay as they were. If the loop then refuses the previous
    one too, the error (the loop's status) names both failures and that the loop runs the
    unstored one. The caller holds ``sup.config_lock``."""
    old = sup.config
    loop_call(sup.apply_config, cfg)
    try:
        return commit()
    except (OSError, CalibrationError) as err:
        try:
            loop_call(sup.apply_config, old)
        except HTTPException as again:  # the loop took the new one and refuses the old
            raise HTTPException(again.status_code, detail=(
                f"{label} not stored ({err}), and the previous one could not be applied "
                f"again ({again.detail}): the loop runs the new one, which the store does "
                "not have")) from None
        raise HTTPException(status.HTTP_409_CONFLICT,
                            detail=f"{label} not stored ({err}): the previous one is active "
                                   "again") from None
