"""/api/calibration: the calibration *storage* (validated, versioned, atomic, roll-back).

The procedures that produce a calibration (``core``/the calibration helper) post their
result here. Saving or activating a version applies it to the running loop first; only
if the loop takes it does it become the active version on disk, so a refused calibration
leaves both the loop and the store as they were.
"""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

from app.calib_store import CalibrationError
from app.routes.deps import AUTH_RESPONSES, Operator, StoreDep, SupervisorDep, loop_call
from app.schemas import CalibrationIn, CalibrationResponse, ErrorResponse
from core.config import CalibrationConfig

router = APIRouter(prefix="/api/calibration", tags=["calibration"])

_ERR = {**AUTH_RESPONSES,
        404: {"description": "no such version", "model": ErrorResponse},
        409: {"description": "refused (loop or store)", "model": ErrorResponse},
        503: {"description": "loop down", "model": ErrorResponse}}


def _respond(store) -> CalibrationResponse:
    return CalibrationResponse(active=store.active(), versions=store.listing())


def _apply(sup, calib: CalibrationConfig) -> None:
    with sup.config_lock:  # read-modify-write of the running config
        cfg = sup.config.model_copy(update={"calibration": calib})
        loop_call(sup.apply_config, cfg)


@router.get("", response_model=CalibrationResponse)
def get_calibration(store: StoreDep) -> CalibrationResponse:
    return _respond(store)


@router.post("", response_model=CalibrationResponse, status_code=201, responses=_ERR)
def post_calibration(body: CalibrationIn, store: StoreDep, sup: SupervisorDep,
                     _op: Operator) -> CalibrationResponse:
    """Store a new calibration version and make it active."""
    data = body.model_dump(exclude={"note"})
    try:
        calib = store.validate(data)
    except CalibrationError as err:
        raise HTTPException(422, detail=str(err)) from None
    provisional = calib.model_copy(update={"version": store.next_version()})
    _apply(sup, provisional)
    try:
        store.save(calib, note=body.note)
    except OSError as err:  # disk trouble: put the loop back on the old calibration
        _apply(sup, store.active())
        raise HTTPException(409, detail=f"calibration not stored: {err}") from None
    return _respond(store)


@router.post("/activate/{version}", response_model=CalibrationResponse, responses=_ERR)
def activate(version: int, store: StoreDep, sup: SupervisorDep,
             _op: Operator) -> CalibrationResponse:
    """Make an earlier (or later) stored version the active one."""
    try:
        calib = store.get(version)
    except CalibrationError as err:
        raise HTTPException(404, detail=str(err)) from None
    _apply(sup, calib)
    store.activate(version)
    return _respond(store)


@router.post("/rollback", response_model=CalibrationResponse, responses=_ERR)
def rollback(store: StoreDep, sup: SupervisorDep, _op: Operator) -> CalibrationResponse:
    """Re-activate the version that was active before the current one."""
    try:
        prev = store.get(store.previous())
    except CalibrationError as err:
        raise HTTPException(409, detail=str(err)) from None
    _apply(sup, prev)
    store.rollback()
    return _respond(store)
