"""/api/calibration: the calibration *storage* (validated, versioned, atomic, roll-back).

The procedures that produce a calibration (``core``/the calibration helper) post their
result here. Saving or activating a version applies it to the running loop first; only
if the loop takes it does it become the active version on disk, so a refused calibration
leaves both the loop and the store as they were.
"""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

from app.calib_store import CalibrationError, VersionNotFound
from app.routes.deps import (
    AUTH_RESPONSES,
    Operator,
    StoreDep,
    SupervisorDep,
    apply_then_commit,
)
from app.schemas import CalibrationIn, CalibrationResponse, ErrorResponse
from core.config import CalibrationConfig

router = APIRouter(prefix="/api/calibration", tags=["calibration"])

_ERR = {**AUTH_RESPONSES,
        404: {"description": "no such version", "model": ErrorResponse},
        409: {"description": "refused (loop or store)", "model": ErrorResponse},
        503: {"description": "loop down", "model": ErrorResponse}}


def _respond(store) -> CalibrationResponse:
    return CalibrationResponse(active=store.active(), versions=store.listing())


def _switch(sup, store, calib: CalibrationConfig, commit) -> CalibrationResponse:
    """The loop takes ``calib`` first; only then does ``commit()`` change the store (a
    failure there puts the loop back on the previous calibration)."""
    with sup.config_lock:  # read-modify-write of the running config
        store.active_version  # noqa: B018 -- an unreadable pointer file: 409 before anything
        cfg = sup.config.model_copy(update={"calibration": calib})
        apply_then_commit(sup, cfg, commit, "calibration")
    return _respond(store)


@router.get("", response_model=CalibrationResponse)
def get_calibration(store: StoreDep) -> CalibrationResponse:
    return _respond(store)


@router.post("", response_model=CalibrationResponse, status_code=201, responses=_ERR)
def post_calibration(body: CalibrationIn, store: StoreDep, sup: SupervisorDep,
                     _op: Operator) -> CalibrationResponse:
    """Store a new calibration version and make it active."""
    data = body.model_dump(exclude={"note"})
    # under the lock: an activation or roll-back meanwhile is the active one read here
    with sup.config_lock:
        for kept in ("colour_table", "table_bounce"):  # left out: the active one's
            if kept not in body.model_fields_set:
                data[kept] = getattr(store.active(), kept)
        try:
            calib = store.validate(data)
        except CalibrationError as err:
            raise HTTPException(422, detail=str(err)) from None
        rec = store.stamped(calib, body.note)  # the loop takes exactly what is then stored
        return _switch(sup, store, rec, lambda: store.save(rec, as_is=True))


@router.post("/activate/{version}", response_model=CalibrationResponse, responses=_ERR)
def activate(version: int, store: StoreDep, sup: SupervisorDep,
             _op: Operator) -> CalibrationResponse:
    """Make an earlier (or later) stored version the active one."""
    try:
        calib = store.get(version)
    except CalibrationError as err:  # missing: 404; there but unreadable: 409
        raise HTTPException(404 if isinstance(err, VersionNotFound) else 409,
                            detail=str(err)) from None
    return _switch(sup, store, calib, lambda: store.activate(version))


@router.post("/rollback", response_model=CalibrationResponse, responses=_ERR)
def rollback(store: StoreDep, sup: SupervisorDep, _op: Operator) -> CalibrationResponse:
    """Re-activate the version that was active before the current one."""
    # the target is worked out under the config lock (two tabs rolling back at once go
    # one after the other: 3 -> 2 -> 1), and the store commits exactly the version the
    # loop took (a change from outside this process meanwhile, e.g. ``pongbot calibrate
    # --save``: 409, the loop back on the previous one). Nothing to roll back to, or a
    # version that cannot be read: CalibrationError, the app's 409 naming why
    with sup.config_lock:
        version = store.previous()
        prev = store.get(version)
        return _switch(sup, store, prev, lambda: store.rollback(expect=version))
