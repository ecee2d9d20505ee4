"""POST /api/estop (no token: always allowed from the operator page) and
POST /api/fault/reset (operator token)."""

from __future__ import annotations

from fastapi import APIRouter

from app.routes.deps import AUTH_RESPONSES, Operator, SupervisorDep, loop_call
from app.schemas import ErrorResponse, EStopResponse, OkResponse

router = APIRouter(prefix="/api", tags=["safety"])


@router.post("/estop", response_model=EStopResponse)
def estop(sup: SupervisorDep) -> EStopResponse:
    """Emergency stop: robot to the safe state, setpoints refused until a fault reset. If
    the loop is down the stop is latched and re-applied when it comes back (the robot's
    watchdog has stopped it meanwhile: a controlled stop where it was)."""
    confirmed = sup.estop()
    detail = "e-stop active" if confirmed else \
        "e-stop latched; loop not running (the robot's watchdog has stopped it)"
    return EStopResponse(estop=True, confirmed_by_loop=confirmed, detail=detail)


@router.post("/fault/reset", response_model=OkResponse,
             responses={**AUTH_RESPONSES,
                        409: {"description": "refused by the loop", "model": ErrorResponse},
                        503: {"description": "loop not running", "model": ErrorResponse}})
def reset_fault(sup: SupervisorDep, _op: Operator) -> OkResponse:
    """Clear the e-stop / faults; the loop comes back idle (parked)."""
    loop_call(sup.reset_fault)
    return OkResponse(detail="faults cleared; mode idle")
