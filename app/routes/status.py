"""GET /api/status (everything the operator page shows) and /api/status/health."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from app.calib_store import CalibrationError
from app.routes.deps import HubDep, SettingsDep, StoreDep, SupervisorDep
from app.schemas import StatusResponse

router = APIRouter(prefix="/api/status", tags=["status"])


def status_dict(state) -> dict:
    s = state.supervisor.status()
    s["telemetry_clients"] = len(state.hub.clients)
    s["dev_mode"] = bool(state.settings.dev_mode)
    s["viser_port"] = state.scene.port if state.scene is not None else None
    s["settings_changed"] = state.kept_settings.differs(state.supervisor.config)
    try:
        s["calibration_version"] = state.calib_store.active_version
    except CalibrationError as err:  # the page still shows everything else, and why
        s["calibration_version"], s["calibration_error"] = None, str(err)
    return s


@router.get("", response_model=StatusResponse)
def get_status(request: Request, _sup: SupervisorDep, _hub: HubDep, _s: SettingsDep,
               _st: StoreDep) -> dict:
    """Loop health (frame rate, per-stage timings and worst case, overruns, end-to-end
    latency, camera/CAN state, faults), the loop process state and hit statistics."""
    return status_dict(request.app.state)


@router.get("/health", responses={503: {"description": "the loop process is not running"}})
def health(sup: SupervisorDep) -> JSONResponse:
    """200 while the loop process runs (the container healthcheck), else 503."""
    st = sup.status()["process"]
    ok = st["alive"] and st["state"] in ("running", "starting")
    return JSONResponse({"ok": ok, "state": st["state"]}, status_code=200 if ok else 503)
