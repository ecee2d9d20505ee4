"""GET/PUT /api/mode: idle, tracking, prediction (kalman | poly | ekf); GET also reads
identification while a live identification runs (it is started by POST /api/identify: a PUT
of it is refused)."""

from __future__ import annotations

from fastapi import APIRouter

from app.routes.deps import AUTH_RESPONSES, Operator, SupervisorDep, loop_call
from app.schemas import ErrorResponse, ModeRequest, ModeResponse

router = APIRouter(prefix="/api/mode", tags=["mode"])


@router.get("", response_model=ModeResponse)
def get_mode(sup: SupervisorDep) -> ModeResponse:
    return ModeResponse(mode=sup.mode)


@router.put("", response_model=ModeResponse,
            responses={**AUTH_RESPONSES,
                       409: {"description": "refused by the loop", "model": ErrorResponse},
                       503: {"description": "loop not running", "model": ErrorResponse}})
def put_mode(body: ModeRequest, sup: SupervisorDep, _op: Operator) -> ModeResponse:
    """Switch mode; takes effect on the next frame. Refused (409) e.g. while e-stopped."""
    loop_call(sup.set_mode, body.mode)
    return ModeResponse(mode=sup.mode)
