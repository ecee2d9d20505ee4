"""The FastAPI application: REST, WebSocket telemetry, MJPEG preview, the operator page.

``create_app(settings, cfg)`` builds the app; its ``lifespan`` creates the resources and
keeps them on ``app.state``:

    settings      app.settings.Settings (already ``resolved``: dev mode + token decided)
    calib_store   app.calib_store.CalibrationStore (its active version overrides the rig
                  file's calibration at start)
    robot_store   app.calib_store.RobotModelStore (likewise the rig file's robot_model,
                  the product's belief; the physical ``robot`` section is never overridden)
    kept_settings app.settings_store.SettingsStore (the operator's changes to the running
                  configuration, kept across restarts; written on every change the loop took)
    supervisor    app.supervisor.Supervisor (the loop process)
    hub           app.hub.TelemetryHub (WebSocket fan-out)
    mjpeg         app.preview.MjpegEncoder (shared JPEG of the newest preview frame)
    stills        app.preview.StillFrames (the camera images handed out to click on)
    scene         app.scene.Scene or None (viser, its own port)

Exactly one worker: the process owns the loop process, a camera and a bus.
Validation errors are answered 422 with ``detail`` = "location.field: reason; ...".
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from contextlib import asynccontextmanager
from typing import NamedTuple

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.calib_store import CalibrationError, CalibrationStore, RobotModelStore
from app.hub import TelemetryHub
from app.loop_process import DEFAULT_RUNTIME
from app.preview import MjpegEncoder, StillFrames
from app.routes import (
    calibration,
    calibration_procs,
    config,
    mode,
    preview,
    safety,
    stats,
    status,
    telemetry,
    tracer,
)
from app.schemas import ErrorResponse
from app.settings import Settings
from app.settings_store import SettingsStore
from app.supervisor import Supervisor
from core.config import REPO_ROOT, RigConfig

#: record kinds from the loop not forwarded to the pages' telemetry socket
PRIVATE_KINDS = frozenset({"experiment"})
STATIC_DIR = REPO_ROOT / "static"  # the checkout's, or a wheel's installed copy
ROUTERS = [status.router, mode.router, tracer.router, calibration.router,
           calibration_procs.router, config.router, safety.router, stats.router,
           telemetry.router, preview.router]


log = logging.getLogger(__name__)

def _format_errors(errors, content_type: str = "application/json") -> str:
    """One ``field: reason`` per problem; a body that is not JSON says where it breaks (its
    error's loc is the character offset, not a field), one sent as another content type
    says which it was sent as."""
    parts = []
    for e in errors:
        loc_t = tuple(e.get("loc", ()))
        if e.get("type") == "json_invalid":
            at = loc_t[1] if len(loc_t) > 1 else "?"
            why = (e.get("ctx") or {}).get("error", "JSON decode error")
            parts.append(f"body: not valid JSON ({why} at character {at})")
            continue
        if loc_t == ("body",) and isinstance(e.get("input"), str | bytes) \
                and "json" not in content_type.lower():
            parts.append(f"body: sent as {content_type or 'no content type'}: send the JSON "
                         "object with Content-Type: application/json")
            continue
        loc = ".".join(str(p) for p in loc_t) or "body"
        parts.append(f"{loc}: {e.get('msg', 'invalid')}")
    return "; ".join(parts)


#: FastAPI's answer to a body its JSON reading raised on other than a syntax error; the
#: error itself is the exception's cause
BODY_PARSE_ERROR = "There was an error parsing the body"


def _parse_failure(err: BaseException) -> str:
    """What was wrong with a body FastAPI could not read as JSON (the 400's cause)."""
    if isinstance(err, UnicodeDecodeError):
        return f"not UTF-8 text: byte 0x{err.object[err.start]:02x} at {err.start}"
    if isinstance(err, RecursionError):
        return "nested too deeply"
    if isinstance(err, ValueError):  # e.g. an integer of more than 4300 digits
        return str(err)
    return f"{type(err).__name__}: {err}"


class Stores(NamedTuple):
    """What ``open_stores`` opens, and the configuration to run."""

    calibration: CalibrationStore
    robot_model: RobotModelStore
    settings: SettingsStore
    run_cfg: RigConfig
    #: what to run without the kept settings: the rig file's with the stores' versions
    fallback_cfg: RigConfig


def open_stores(settings: Settings, cfg: RigConfig) -> Stores:
    """The calibration, robot-model and settings stores under ``settings.data_dir`` and the
    configuration to run: ``cfg`` with the operator's kept settings (``app.settings_store``:
    when made over this rig file) and the stores' active versions (an identified robot
    model the operator applied, a stored calibration). CalibrationError (naming the file
    and the way out) when an active version or the settings file cannot be used."""
    store = CalibrationStore(settings.data_dir, cfg.calibration)
    robot_store = RobotModelStore(settings.data_dir, cfg.robot_model)
    calib, model = store.check_active(), robot_store.check_active()
    kept = SettingsStore(settings.data_dir, cfg)
    versions = {}
    if store.active_version != 0:
        versions["calibration"] = calib
    if robot_store.active_version != 0:
        versions["robot_model"] = model
    return Stores(store, robot_store, kept, kept.load().model_copy(update=versions),
                  cfg.model_copy(update=versions))


def create_app(settings: Settings, cfg: RigConfig, *, runtime_path: str = DEFAULT_RUNTIME,
               seed: int = 0) -> FastAPI:
    """``settings`` must be ``Settings.resolved(cfg)`` (dev mode and token decided)."""
    if settings.dev_mode is None or not settings.operator_token:
        raise ValueError("create_app needs resolved settings (Settings.resolved(cfg))")

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        store, robot_store, kept, run_cfg, fallback_cfg = open_stores(settings, cfg)
        sup = Supervisor(run_cfg, runtime_path=runtime_path, preview_hz=settings.preview_hz,
                         command_timeout_s=settings.command_timeout_s, seed=seed,
                         raise_priority=settings.loop_priority,
                         rt_priority=settings.loop_rt_priority, keep_config=kept.save,
                         fallback_cfg=fallback_cfg, set_aside_kept=kept.set_aside)
        hub = TelemetryHub(max_hz=settings.telemetry_hz)
        hub.bind(asyncio.get_running_loop())
        def to_pages(kind: str, raw: str, _rec) -> None:
            # a live identification's records (its recording: megabytes) are for its job;
            # pages poll GET /api/identify
            if kind not in PRIVATE_KINDS:
                hub.publish(kind, raw)

        sup.subscribe(to_pages)
        scene = None
        if settings.scene:
            from app.scene import Scene

            scene = Scene(run_cfg, host=settings.host, port=settings.viser_port)
            sup.subscribe(scene.on_message)
            if scene.port != settings.viser_port:  # viser moves on to the next free port
                print(f"  3-D scene     : port {settings.viser_port} was taken; the scene "
                      f"is on port {scene.port} instead", flush=True)
        app.state.settings = settings
        app.state.calib_store = store
        app.state.robot_store = robot_store
        app.state.kept_settings = kept
        app.state.supervisor = sup
        app.state.hub = hub
        app.state.mjpeg = MjpegEncoder(sup.ring)
        app.state.stills = StillFrames()
        app.state.scene = scene
        sup.start()

        async def appliance_status() -> None:  # process-level status, even when the loop is down
            while True:
                await asyncio.sleep(0.5)
                if not hub.clients:
                    continue
                try:
                    msg = telemetry.appliance_message(status.status_dict(app.state))
                except Exception:  # one bad status must not end the pages' status feed
                    log.exception("appliance status: could not build the status")
                    continue
                hub._fanout("appliance", msg)

        task = asyncio.create_task(appliance_status())
        try:
            yield
        finally:
            task.cancel()
            try:
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            except Exception:  # the task's own failure must not skip the shutdown below
                log.exception("appliance status task failed")
            try:
                await asyncio.to_thread(sup.close)  # parks the robot, ends the loop process
            finally:
                if scene is not None:
                    scene.close()

    app = FastAPI(
        title="pongbot appliance",
        version="0.1.0",
        description="Operate the ping pong robot: status, modes, tracer thresholds, "
                    "calibration, configuration, e-stop, live telemetry and preview. "
                    "Watching is open; changing state needs the X-Operator-Token header.",
        lifespan=lifespan,
        responses={400: {"model": ErrorResponse, "description": "body not decodable"},
                   422: {"model": ErrorResponse,
                         "description": "invalid request; detail names the field"}},
    )

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errs = exc.errors()
        return JSONResponse(status_code=422, content={
            "detail": _format_errors(errs, request.headers.get("content-type", "")),
            "errors": [{"loc": list(e.get("loc", ())), "msg": e.get("msg")} for e in errs]})

    @app.exception_handler(CalibrationError)
    async def _store(_request: Request, exc: CalibrationError) -> JSONResponse:
        # a stored calibration / robot model that cannot be read (a broken pointer or
        # version file): the request is refused and says which file and why
        return JSONResponse({"detail": str(exc)}, status_code=409)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        headers = dict(exc.headers or {})
        if exc.status_code == 405:  # Allow: every method of every route on this path
            methods = set()
            for router in ROUTERS:
                for route in router.routes:
                    regex = getattr(route, "path_regex", None)
                    if regex is not None and regex.match(request.url.path):
                        methods |= set(getattr(route, "methods", ()) or ())
            if methods:
                headers["Allow"] = ", ".join(sorted(methods))
        detail = exc.detail
        if exc.status_code == 400 and detail == BODY_PARSE_ERROR and exc.__cause__ is not None:
            detail = f"body: not valid JSON ({_parse_failure(exc.__cause__)})"
        return JSONResponse({"detail": detail}, status_code=exc.status_code,
                            headers=headers)

    for r in ROUTERS:
        app.include_router(r)

    def openapi() -> dict:
        """The generated document, with discriminator tags marked required in every variant
        (pydantic leaves a defaulted tag optional, but the discriminated union needs it)."""
        if app.openapi_schema is None:
            spec = get_openapi(title=app.title, version=app.version,
                               description=app.description, routes=app.routes)
            comps = spec.get("components", {}).get("schemas", {})

            def walk(node) -> None:
                if isinstance(node, dict):
                    disc = node.get("discriminator")
                    if isinstance(disc, dict):
                        tag = disc.get("propertyName")
                        for ref in (disc.get("mapping") or {}).values():
                            target = comps.get(ref.rsplit("/", 1)[-1])
                            if target is not None and tag:
                                req = target.setdefault("required", [])
                                if tag not in req:
                                    req.append(tag)
                    for v in node.values():
                        walk(v)
                elif isinstance(node, list):
                    for v in node:
                        walk(v)

            walk(spec)
            app.openapi_schema = spec
        return app.openapi_schema

    app.openapi = openapi

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-store"})

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return app
