"""/api/procedures and /api/identify: run the calibration procedures and the white-noise
identification (``core.calib``, ``core.ident``) from the browser.

* ``GET  /api/procedures``                the procedures, what each calibrates and what it
  takes from a rig with real hardware (``on_any_rig``), the live one under way (``running``)
* ``POST /api/procedures/{name}``          run one: ``live`` (the default on real hardware)
  on this rig's own data (the camera's newest image, captured board views, a pose survey,
  forward moves or a table watch of the robot in the loop process, the last
  identification, clicks), else on simulator-rendered data (the CLI's defaults,
  ``app.cmd_calibrate``; 409 on real hardware, where that data would calibrate the
  simulator); ``save: true`` stores an accepted result as a new calibration version
  (applied to the loop first, like ``POST /api/calibration``); a refused result changes
  nothing and says why
* ``POST /api/procedures/stop``            end the running pose survey or table watch early
  (a stopped watch's tracks so far still give the table height; a survey needs every pose)
* ``POST /api/identify``                   start the experiment: on the simulated rig in a
  background thread of this process, faster than real time (``"rig": "simulated"``, the
  default there); on real hardware (or ``"rig": "live"``) in the loop process on the rig's
  own camera and robot in real time (``core.ident.live``; a ball hangs still ~1 m in front
  of the camera), the recording sent back and analysed here; ``GET /api/identify``
  progress/state/summary;
  ``POST /api/identify/stop`` ends it early (the analysis uses what was recorded);
  ``GET /api/identify/report`` the JSON report; ``GET /api/identify/bode/{axis}/{system}``
  the Bode data (frequency, magnitude, phase, coherence, fitted model) for the page's
  interactive plots.
* ``POST /api/identify/apply``             apply the operator-confirmed proposals, hot
  (the running loop takes them, or refuses and the previous configuration stays): the
  predictor's delay, and the product's robot model (``robot_model.*``: a belief, used as
  "the model" the identification compares with), which is then stored as the new active
  robot model version. The physical robot (``robot``; on the sim rig the simulator's
  truth) is never changed by it.
* ``GET /api/robot-model``, ``POST /api/robot-model/activate/{version}``,
  ``POST /api/robot-model/rollback``   the robot model versions (``RobotModelStore``),
  each activation applied hot the same way

Mounted by adding ``calibration_procs.router`` to ``app.api.ROUTERS``.
"""

from __future__ import annotations

import itertools
import logging
import math
import os
import secrets
import threading
import time
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, HTTPException, Request
from pydantic import BaseModel, ConfigDict, Field

from app.routes.deps import (
    AUTH_RESPONSES,
    Operator,
    StoreDep,
    SupervisorDep,
    apply_then_commit,
    loop_call,
)

router = APIRouter(tags=["calibration procedures"])
log = logging.getLogger(__name__)

PROCEDURES = {
    "image-distance": "image_distance_px (and the angle of view) from a bar of known length",
    "distortion": "kappa from checkerboard views (OpenCV, single-coefficient fallback)",
    "optical-axis": "optical_axis_px (and the CCD rotations) from a forward move",
    "table-height": "table_z_m from the bounces of tracks",
    "colour": "the colour classifier from clicked ball/background pixels",
    "offset": "lens_offset_m from a ball at a known position and several robot poses",
    "delay": "predictor.camera_robot_delay_s from the last identification (run it first)",
    "delay-markers": "predictor.camera_robot_delay_s from the fixed reference markers while "
                     "the robot sweeps (no still ball, no identification; with save: "
                     "applied to the running loop)",
    "reference-survey": "reference.markers_xyz_m (and the camera-robot delay) from the "
                        "markers seen while the robot sweeps: their places need only be "
                        "known within ~0.3 m (with save: both applied to the running loop)",
    "table-bounce": "table_bounce (restitution, friction) from the rebounds the EKF watched "
                    "this session (the EKF's priors from then on)",
}

#: what each procedure takes from a rig with real hardware when it runs live there (its
#: rendered variant would calibrate the simulator: refused there)
ON_ANY_RIG = {
    "image-distance": "the camera's newest image with a bar of known length (length_m) "
                      "square to the camera at a known distance (distance_m) in view",
    "delay": "the last identification's report (live on this rig)",
    "delay-markers": "the reference markers ([reference] markers_xyz_m) in view while the "
                     "robot sweeps across the middle of the workspace for duration_s "
                     "(default 20 s, at most 120; it moves!)",
    "reference-survey": "the reference markers, their places in [reference] markers_xyz_m "
                        "within ~0.3 m, in view while the robot sweeps as for delay-markers "
                        "(it moves!)",
    "distortion": "checkerboard views captured from the camera's image (POST "
                  "/api/procedures/distortion/views, one per pose of the board)",
    "offset": "a ball hanging still at a surveyed place (ball_xyz_m, robot frame) that the "
              "camera sees while the robot visits a few poses (it moves!)",
    "optical-axis": "a ball hanging still about 1 m in front of the camera, in view while "
                    "the robot moves forward from four poses around park (it moves!)",
    "table-height": "balls served onto the table while the robot parks low and the camera "
                    "watches their bounces for duration_s (default 60 s; it moves!)",
    "colour": "the operator's clicks on the camera's newest image",
    "table-bounce": "the rebounds the EKF watched this session (balls played in ekf mode, "
                    "the table height calibrated first; about one shot in ten bounces in "
                    "view)",
}


#: request bodies: unknown (misspelt) keys refused, no type coercion, no NaN / inf
_STRICT = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


#: a click (col, row) on the image, px
Click = Annotated[list[Annotated[float, Field(ge=0, le=100_000)]],
                  Field(min_length=2, max_length=2)]


#: a robot-frame position (m) in a request body
Xyz = Annotated[list[Annotated[float, Field(ge=-10, le=10)]], Field(min_length=3, max_length=3)]


class ProcedureIn(BaseModel):
    model_config = _STRICT
    seed: Annotated[int, Field(ge=0, le=2**31)] = 0
    save: bool = False
    # colour only: the operator's clicks (col, row) on the live image; given, the table is
    # trained on the camera's newest image (GET /api/frame.png) on any rig
    ball: Annotated[list[Click], Field(min_length=1, max_length=500)] | None = None
    background: Annotated[list[Click], Field(min_length=1, max_length=500)] | None = None
    # ... on the still GET /api/frame.png handed out with this X-Frame-Id (else the newest)
    frame_id: Annotated[str, Field(pattern=r"^[0-9a-f]{8}$")] | None = None
    # image-distance: the bar's length and distance; with ``live`` (the default on real
    # hardware) it is measured in the camera's newest image, else in a rendered one
    length_m: Annotated[float, Field(gt=0, le=5)] | None = None
    distance_m: Annotated[float, Field(gt=0, le=10)] | None = None
    # distortion: the board (inner corners CxR, square side); with ``live`` (the default on
    # real hardware) it is computed from the views captured from the camera
    pattern: Annotated[str, Field(pattern=r"^[0-9]{1,2}x[0-9]{1,2}$")] | None = None
    square_m: Annotated[float, Field(gt=0, le=0.5)] | None = None
    # offset: the still ball's surveyed place (robot frame, m) and the robot poses to visit
    # (default core.calib.paddle_offset.SURVEY_POSES_M); optical-axis: pairs of poses, the
    # second a forward move of the first (default FORWARD_MOVE_POSES_M of
    # core.calib.optical_axis); live: the robot moves there
    ball_xyz_m: Xyz | None = None
    poses: Annotated[list[Xyz], Field(min_length=3, max_length=20)] | None = None
    # table-height: how long the robot parks low and watches the bounces (s)
    duration_s: Annotated[float, Field(ge=5, le=600)] | None = None
    live: bool | None = None


class BoardViewIn(BaseModel):
    model_config = _STRICT
    pattern: Annotated[str, Field(pattern=r"^[0-9]{1,2}x[0-9]{1,2}$")] = "9x6"


#: the procedure-specific body fields and the procedures they go with
BODY_FIELDS = {"length_m": ("image-distance",), "distance_m": ("image-distance",),
               "pattern": ("distortion",), "square_m": ("distortion",),
               "ball_xyz_m": ("offset",), "poses": ("offset", "optical-axis"),
               "duration_s": ("table-height", "delay-markers", "reference-survey"),
               "live": ("image-distance", "distortion", "offset", "optical-axis",
                        "table-height")}
#: checkerboard views kept for the live distortion procedure
MAX_BOARD_VIEWS = 20


class IdentifyIn(BaseModel):
    model_config = _STRICT
    duration_s: Annotated[float, Field(ge=25, le=3600)] = 120.0
    axes: Literal["x", "z", "xz"] = "xz"
    noise_sigma_m: Annotated[float, Field(gt=0, le=0.1)] = 0.02
    seed: Annotated[int, Field(ge=0, le=2**31)] = 0
    #: "simulated": the simulator in this process, faster than real time (simulated rig
    #: only); "live": this rig's camera and robot in real time, a ball hanging still in front
    #: of the camera; None: live on real hardware, simulated on the simulated rig
    rig: Literal["simulated", "live"] | None = None


def _finite(o):
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
    if isinstance(o, np.integer):
        return int(o)
    return o


@router.get("/api/procedures")
def list_procedures(request: Request, sup: SupervisorDep) -> dict:
    """The procedures; ``on_any_rig``: what each takes from a rig with real hardware (all
    of them, live); ``simulated_rig`` false: their rendered variants are refused here,
    ``unavailable`` says why; ``running``: the live procedure under way (its pose survey or
    table watch in the loop process: ``experiment``, ``progress`` 0..1, ``samples`` poses
    measured or balls seen), else None."""
    cfg = sup.config
    live = getattr(request.app.state, "live_procedure", None)
    running = None
    if live is not None:
        progress, samples = live.progress
        running = {"experiment": live.experiment, "progress": progress, "samples": samples}
    try:
        _require_simulated_rig(cfg, "a procedure on rendered data (\"live\": false)")
        why = None
    except HTTPException as err:
        why = err.detail
    return {"procedures": [{"name": k, "calibrates": v, "on_any_rig": ON_ANY_RIG.get(k)}
                           for k, v in PROCEDURES.items()],
            "simulated_rig": cfg.simulated, "unavailable": why, "running": running}


@router.post("/api/procedures/stop", responses={
    **AUTH_RESPONSES, 409: {"description": "nothing is running"}})
def stop_procedure(request: Request, sup: SupervisorDep, _op: Operator) -> dict:
    """End the running pose survey (offset, optical axis) or table watch (table height)
    now; the procedure's request then answers (registered before ``/{name}``). An
    identification is not a procedure: ``POST /api/identify/stop`` ends it."""
    from core.telemetry import StopExperiment

    if getattr(request.app.state, "live_procedure", None) is None:
        raise HTTPException(409, detail="no procedure is running (an identification is "
                                        "stopped with POST /api/identify/stop)")
    loop_call(sup.command, StopExperiment())
    return {"stopped": True}


@router.post("/api/procedures/{name}", responses={
    **AUTH_RESPONSES, 404: {"description": "no such procedure"}})
def run_procedure(name: str, body: ProcedureIn, request: Request, store: StoreDep,
                  sup: SupervisorDep, _op: Operator) -> dict:
    from app.cmd_calibrate import STORABLE, default_args
    from app.cmd_calibrate import run_procedure as run_proc

    if name not in PROCEDURES:
        raise HTTPException(404, detail=f"no procedure {name!r}; one of {sorted(PROCEDURES)}")
    cfg = sup.config.model_copy(deep=True)
    if (body.ball is None) != (body.background is None) or (
            body.ball is not None and name != "colour"):
        raise HTTPException(422, detail="ball and background clicks go together, and only "
                                        "with the colour procedure")
    if body.frame_id is not None and body.ball is None:
        raise HTTPException(422, detail="frame_id names the still the colour procedure's "
                                        "clicks are on: give it with ball and background")
    if body.ball is not None:
        return _colour_from_clicks(body, store, sup, request.app.state.stills)
    # the marker-sweep procedures have no rendered variant: they run on the rig as it is
    live = True if name in SWEEPS else (
        body.live if body.live is not None else not cfg.simulated)
    live_only = [k for k in ("ball_xyz_m", "poses", "duration_s")
                 if getattr(body, k) is not None]
    if live_only and not live:
        raise HTTPException(422, detail=f"{', '.join(live_only)} go(es) with the live "
                                        f"procedure only; the rendered one takes none")
    stray = [k for k, procs in BODY_FIELDS.items()
             if getattr(body, k) not in (None, False) and name not in procs]
    if stray:
        raise HTTPException(422, detail=f"{', '.join(stray)} do(es) not go with {name}: "
                                        "length_m / distance_m go with image-distance, "
                                        "pattern / square_m with distortion, ball_xyz_m "
                                        "with offset, poses with offset and optical-axis, "
                                        "duration_s with table-height, delay-markers "
                                        "and reference-survey, live with the first five")
    if name == "delay":  # the last identification's, simulated or live: any rig
        res = _delay_from_last_identification(request)
    elif name == "table-bounce":  # the running loop's session, simulated or live: any rig
        res = _table_bounce_from_session(sup)
    elif name in SWEEPS:  # the loop process's marker sweep, simulated or live: any rig
        res = _from_marker_sweep(name, body, cfg, request, sup)
    elif name == "image-distance" and live:
        res = _image_distance_live(body, cfg, sup)
    elif name == "distortion" and live:
        res = _distortion_live(body, cfg, request)
    elif name == "offset" and live:
        res = _offset_live(body, cfg, request, sup)
    elif name == "optical-axis" and live:
        res = _optical_axis_live(body, cfg, request, sup)
    elif name == "table-height" and live:
        res = _table_height_live(body, cfg, request, sup)
    else:
        _require_simulated_rig(cfg, f"the {name} procedure")
        if body.pattern is not None:
            _pattern_of(body.pattern)  # the rendered board needs 3x3 inner corners too
        given = {k: v for k, v in (("length", body.length_m), ("distance", body.distance_m),
                                   ("pattern", body.pattern), ("square", body.square_m))
                 if v is not None}
        try:
            res = run_proc(cfg, default_args(name, seed=body.seed, **given))
        except ValueError as err:  # the simulation cannot run on this configuration
            # (e.g. a ball radius the running loop took: "the launcher found 0 of 4
            # shots", a 500 before)
            raise HTTPException(409, detail=f"the rendered {name} procedure cannot run on "
                                            f"the running configuration: {err}") from None
    out = _finite(res.as_dict())
    out["saved_version"] = None
    if body.save and res.accepted and res.parameter in STORABLE:
        cal = store.active().model_copy(update={res.parameter: res.value})
        rec = store.stamped(store.validate(cal.model_dump()), f"procedure {name}")
        out["saved_version"] = _apply_and_store(sup, store, rec).version
    elif body.save and res.accepted and name in SWEEPS:
        # configuration settings, not calibration fields: taken hot as the
        # identification's proposals are
        keys = _apply_sweep_result(sup, name, res)
        out["not_saved"] = (f"not a calibration field: applied to the running loop as "
                            f"{' and '.join(keys)} (kept across restarts with the operator's "
                            "other settings, settings.json in the data directory; the rig "
                            "file is not rewritten)")
    elif body.save:  # asked to save, and why it was not
        out["not_saved"] = (
            "the result was refused" if not res.accepted else
            f"{res.parameter} is not a calibration field: "
            + ("apply it with the identification's \"Apply proposals\" on the page "
               "(POST /api/identify/apply)" if name == "delay" else
               "it is reported only"))
    return out


def _apply_and_store(sup, store, rec):
    """The loop takes the calibration ``rec`` (``store.stamped``), then it is stored as the
    new active version (``apply_then_commit``: a store failure puts the loop back)."""
    with sup.config_lock:
        return apply_then_commit(sup, sup.config.model_copy(update={"calibration": rec}),
                                 lambda: store.save(rec, as_is=True), "calibration")


def _newest_frame(sup, what: str) -> np.ndarray:
    """The camera's newest image as it came (503 when none comes within 2 s)."""
    img = sup.snapshot()
    if img is None:
        raise HTTPException(503, detail=f"no camera frame within 2 s: {what} needs the "
                                        "camera's image")
    return img


def _image_distance_live(body: ProcedureIn, cfg, sup):
    """image_distance_px from the bar in the camera's newest image (any rig)."""
    from core.calib.image_distance import image_distance_from_image
    from core.calib.result import refuse_on_error

    if body.length_m is None or body.distance_m is None:
        raise HTTPException(422, detail="image-distance on the camera's image needs the bar's "
                                        "length_m and its distance_m from the lens")
    img = _newest_frame(sup, "the image distance")
    cal = cfg.calibration
    return refuse_on_error("image_distance_px", lambda: image_distance_from_image(
        img, body.length_m, body.distance_m, kappa=cal.kappa,
        lambda_guess_px=cal.image_distance_px))


def _board_views(request: Request) -> list:
    views = getattr(request.app.state, "board_views", None)
    if views is None:
        views = request.app.state.board_views = []
    return views


def _pattern_of(text: str) -> tuple[int, int]:
    from app.cmd_calibrate import check_pattern

    try:  # (the body's pattern is digits x digits)
        return check_pattern(text)
    except ValueError as err:
        raise HTTPException(422, detail=str(err)) from None


@router.post("/api/procedures/distortion/views", responses=AUTH_RESPONSES)
def capture_board_view(body: BoardViewIn, request: Request, sup: SupervisorDep,
                       _op: Operator) -> dict:
    """Add the camera's newest image as a checkerboard view for the live distortion
    procedure, if the board (``pattern`` inner corners) is found in it whole; the views
    so far (the oldest dropped beyond MAX_BOARD_VIEWS)."""
    from core.calib.optical_axis import find_corners
    from core.calib.result import CalibrationError

    pattern = _pattern_of(body.pattern)
    img = _newest_frame(sup, "a checkerboard view")
    views = _board_views(request)
    try:
        find_corners(img, pattern)
    except CalibrationError as err:
        return {"views": len(views), "added": False,
                "reason": f"{err}: hold the whole board in view, still, and try again"}
    views.append((body.pattern, img))
    del views[:-MAX_BOARD_VIEWS]
    return {"views": len(views), "added": True, "reason": None}


@router.delete("/api/procedures/distortion/views", responses=AUTH_RESPONSES)
def clear_board_views(request: Request, _op: Operator) -> dict:
    _board_views(request).clear()
    return {"views": 0}


def _distortion_live(body: ProcedureIn, cfg, request: Request):
    """kappa from the checkerboard views captured from the camera (any rig)."""
    from core.calib.distortion import distortion_from_images
    from core.calib.result import refuse_on_error

    if body.pattern is None or body.square_m is None:
        raise HTTPException(422, detail="distortion on the camera's views needs the board's "
                                        "pattern (inner corners, e.g. 9x6) and square_m")
    pattern = _pattern_of(body.pattern)
    imgs = [img for pat, img in _board_views(request) if pat == body.pattern]
    if len(imgs) < 3:
        raise HTTPException(422, detail=f"{len(imgs)} view(s) of a {body.pattern} board "
                                        "captured: capture at least 3 (POST "
                                        "/api/procedures/distortion/views), the board in "
                                        "different places and tilts")
    return refuse_on_error("kappa", lambda: distortion_from_images(
        imgs, pattern, body.square_m, cfg.calibration.image_distance_px))


_survey_ids = itertools.count(1)


class _LiveExperiment:
    """A live experiment in the loop process (an identification, a pose survey, a table
    watch), seen from here: started with ``start`` (its ``run_id`` names it), followed through its
    ``ExperimentRecord``s (``progress``), and waited for to its end."""

    def __init__(self, sup, experiment: str, start) -> None:
        self.sup, self.experiment, self.run_id = sup, experiment, start.run_id
        self.progress = (0.0, 0)
        self.final = None
        self._ended = threading.Event()
        sup.subscribe(self._on_record)
        try:
            loop_call(sup.command, start)
        except BaseException:
            sup.unsubscribe(self._on_record)
            raise

    def _on_record(self, kind, _raw, data) -> None:
        from core.telemetry import ExperimentRecord

        if kind != "experiment" or data.get("experiment") != self.experiment \
                or data.get("run_id") != self.run_id:
            return
        rec = ExperimentRecord.model_validate(data)
        self.progress = (rec.progress, rec.samples)
        if rec.state != "running":
            self.final = rec
            self._ended.set()

    def wait(self, timeout_s: float):
        """Its end record; RuntimeError when the loop sends none within ``timeout_s`` or is
        gone (a restart ends the experiment)."""
        name = self.experiment.replace("_", " ")
        try:
            limit = time.monotonic() + timeout_s
            while not self._ended.wait(0.5):
                if time.monotonic() > limit:
                    raise RuntimeError(f"the loop sent no end of the {name} within "
                                       f"{timeout_s:.0f} s (was it restarted?)")
                if self.sup.state not in ("running", "starting"):
                    raise RuntimeError(f"the loop process is {self.sup.state}: the {name} "
                                       "ended with it")
        finally:
            self.sup.unsubscribe(self._on_record)
        return self.final


def _experiment_result(request: Request, sup, experiment: str, start, timeout_s: float,
                       parameter: str, stopped_ok: bool = False):
    """Run a live experiment in the loop process to its end (``GET /api/procedures``
    shows it ``running`` meanwhile): its ``recording`` (also of a stopped
    one with ``stopped_ok``), or the refused ``CalibrationResult`` of ``parameter`` saying
    why it did not finish (504 when the loop sends no end)."""
    from core.calib.result import refused

    live = _LiveExperiment(sup, experiment, start)
    request.app.state.live_procedure = live
    try:
        end = live.wait(timeout_s)
    except RuntimeError as err:
        raise HTTPException(504, detail=str(err)) from None
    finally:
        request.app.state.live_procedure = None
    usable = end.state == "done" or (stopped_ok and end.state == "stopped"
                                     and end.recording is not None)
    if not usable:
        return refused(parameter, f"{experiment.replace('_', ' ')} {end.state}: "
                                  f"{end.error or 'by the operator'}")
    return end.recording


def _timed_experiment(request: Request, sup, experiment: str, start_cls, duration_s: float,
                      parameter: str):
    """A live experiment that runs ``duration_s`` (a table watch, a marker sweep): its
    recording (a stopped one's so far), or the refusal of ``parameter``."""
    return _experiment_result(
        request, sup, experiment, start_cls(run_id=next(_survey_ids), duration_s=duration_s),
        duration_s + 30.0, parameter, stopped_ok=True)


def _survey(request: Request, sup, poses: list, parameter: str, ball_xyz_m=None):
    """Visit ``poses`` with the robot and measure the still ball at each
    (``core.calib.pose_survey`` in the loop process; ``ball_xyz_m``: where it hangs, if
    known): its ``SurveyResult``, or the refused ``CalibrationResult`` of ``parameter``
    saying why."""
    from core.calib.pose_survey import NO_BALL_S, POSE_TIMEOUT_S, SurveyResult
    from core.calib.result import CalibrationResult, refused
    from core.telemetry import StartPoseSurvey

    settle_s, frames = 1.0, 15
    rec = _experiment_result(
        request, sup, "pose_survey", StartPoseSurvey(run_id=next(_survey_ids), poses=poses,
                                            settle_s=settle_s, frames=frames,
                                            ball_xyz_m=ball_xyz_m),
        len(poses) * (POSE_TIMEOUT_S + settle_s + NO_BALL_S + 1.0) + 5.0, parameter)
    if isinstance(rec, CalibrationResult):
        return rec
    try:
        return SurveyResult.from_dict(rec)
    except ValueError as err:
        return refused(parameter, str(err))


def _offset_live(body: ProcedureIn, cfg, request: Request, sup):
    """lens_offset_m from the still ball at ``ball_xyz_m`` measured at robot poses the loop
    visits."""
    from core.calib.paddle_offset import SURVEY_POSES_M, paddle_offset
    from core.calib.result import CalibrationResult, refuse_on_error

    if body.ball_xyz_m is None:
        raise HTTPException(422, detail="offset on this rig needs ball_xyz_m: where the still "
                                        "ball hangs (robot frame, m, surveyed)")
    res = _survey(request, sup, [list(p) for p in (body.poses or SURVEY_POSES_M)],
                  "lens_offset_m", list(body.ball_xyz_m))
    if isinstance(res, CalibrationResult):
        return res
    return refuse_on_error("lens_offset_m", lambda: paddle_offset(
        body.ball_xyz_m, res.robot(), res.measured(),
        image_distance_px=cfg.calibration.image_distance_px, ball_radius_m=cfg.ball.radius_m))


def _optical_axis_live(body: ProcedureIn, cfg, request: Request, sup):
    """optical_axis_px from the still ball seen before and after forward moves of the robot
    from several poses (pairs of ``poses``, default
    ``core.calib.optical_axis.FORWARD_MOVE_POSES_M``), measured by the loop's survey."""
    from core.calib.optical_axis import (
        FORWARD_MOVE_POSES_M,
        check_forward_moves,
        optical_axis_from_forward_moves,
    )
    from core.calib.result import CalibrationError, CalibrationResult, refuse_on_error

    poses = [list(p) for p in (body.poses or FORWARD_MOVE_POSES_M)]
    if len(poses) % 2 or len(poses) < 8:
        raise HTTPException(422, detail=f"optical-axis poses: pairs (before, after a forward "
                                        f"move), at least 4 of them; got {len(poses)} poses")
    try:  # before the robot moves
        check_forward_moves(np.array(poses))
    except CalibrationError as err:
        raise HTTPException(422, detail=f"optical-axis poses: {err}") from None
    res = _survey(request, sup, poses, "optical_axis_px")
    if isinstance(res, CalibrationResult):
        return res
    cam, cal = cfg.camera, cfg.calibration
    return refuse_on_error("optical_axis_px", lambda: optical_axis_from_forward_moves(
        res.robot(), np.array([p.measured_px for p in res.poses]), res.measured()[:, 1],
        cam.width_px, cam.height_px, cal.image_distance_px, cal.kappa))


def _table_height_live(body: ProcedureIn, cfg, request: Request, sup):
    """table_z_m from the bounces the loop saw while parked low for ``duration_s``
    (``core.calib.table_watch`` in the loop process; shots must come meanwhile)."""
    from core.calib.result import CalibrationError, CalibrationResult, refused
    from core.calib.table_height import table_height
    from core.calib.table_watch import tracks_from_result
    from core.telemetry import StartTableWatch

    duration_s = body.duration_s if body.duration_s is not None else 60.0
    rec = _timed_experiment(request, sup, "table_watch", StartTableWatch, duration_s,
                            "table_z_m")
    if isinstance(rec, CalibrationResult):
        return rec
    try:
        tracks = tracks_from_result(rec)
        res = table_height(tracks, cfg.ball.radius_m)
    except CalibrationError as err:
        return refused("table_z_m", f"{err}: serve balls during the watch, or watch longer")
    except ValueError as err:
        return refused("table_z_m", str(err))
    res.details["n_tracks"] = len(tracks)
    return res


#: the procedures on the loop process's marker sweep (``core.calib.marker_sweep``)
SWEEPS = ("delay-markers", "reference-survey")


def _from_marker_sweep(name: str, body: ProcedureIn, cfg, request: Request, sup):
    """The result of a procedure on the marker sweep: the robot sweeps for ``duration_s``
    in the loop process; here ``delay-markers`` compares the markers' lens fixes with the
    robot's reports (``core.calib.delay.delay_from_markers``), ``reference-survey``
    triangulates the markers from their sightings (``core.calib.reference_survey``)."""
    from core.calib.delay import delay_from_markers
    from core.calib.marker_sweep import sweep_from_result
    from core.calib.reference_survey import PARAMETER, survey_markers
    from core.calib.result import CalibrationError, CalibrationResult, refused
    from core.telemetry import StartMarkerSweep

    parameter = "camera_robot_delay_s" if name == "delay-markers" else PARAMETER
    duration_s = body.duration_s if body.duration_s is not None else 20.0
    if duration_s > 120:
        raise HTTPException(422, detail=f"duration_s {duration_s:g}: the marker sweep runs "
                                        "5-120 s")
    rec = _timed_experiment(request, sup, "marker_sweep", StartMarkerSweep, duration_s,
                            parameter)
    if isinstance(rec, CalibrationResult):
        return rec
    try:
        fixes, reports, sights = sweep_from_result(rec, with_sightings=True)
        if name == "delay-markers":
            return delay_from_markers(fixes, reports, cfg)
        return survey_markers(sights, reports, cfg)
    except (CalibrationError, ValueError) as err:
        return refused(parameter, str(err))


def _apply_sweep_result(sup, name: str, res) -> list[str]:
    """Apply an accepted sweep result to the running loop (hot; 409 when it refuses, the
    previous configuration staying); the keys it set."""
    from core.config import RigConfig

    with sup.config_lock:
        data = sup.config.model_dump()
        if name == "delay-markers":
            data["predictor"]["camera_robot_delay_s"] = float(res.value)
            keys = ["predictor.camera_robot_delay_s"]
        else:
            data["reference"]["markers_xyz_m"] = res.value
            data["predictor"]["camera_robot_delay_s"] = float(res.details["delay_s"])
            keys = ["reference.markers_xyz_m", "predictor.camera_robot_delay_s"]
        loop_call(sup.apply_config, RigConfig.model_validate(data))
    return keys


def _colour_from_clicks(body: ProcedureIn, store, sup, stills) -> dict:
    """The colour table from the operator's clicks on the still image ``frame_id`` names
    (``stills``: the ones GET /api/frame.png handed out), else on the camera's newest image
    (any rig).
    Saved: the table goes to the store's ``colour_v<N>_<random>.npz`` and calibration
    version N names it (``colour_table``); the loop takes it first (a table it cannot load
    is refused and nothing is stored)."""
    from core.calib.colour import pixels_at, train_colour
    from core.calib.result import CalibrationError, refused

    if body.frame_id is not None:
        img = stills.get(body.frame_id)
        if img is None:
            raise HTTPException(409, detail=f"the image clicked on (frame_id "
                                            f"{body.frame_id}) is no longer kept (the "
                                            f"{stills.KEEP} newest stills are): take a "
                                            "new still and click on it")
    else:
        img = _newest_frame(sup, "the colour table")
    try:
        res, lut = train_colour(pixels_at(img, np.array(body.ball)),
                                pixels_at(img, np.array(body.background)))
    except CalibrationError as err:
        res, lut = refused("colour_classifier", str(err)), None
    out = _finite(res.as_dict())
    out["saved_version"] = None
    if body.save and lut is not None:
        # written (the slow part) before the lock; named for its version under it, where the
        # version it is built on is the one active then (an activation or roll-back
        # meanwhile is not undone)
        token = secrets.token_hex(4)  # unique: a save that loses a race removes its own
        tmp = Path(store.dir) / f"colour_new_{token}.npz"
        try:
            lut.save(tmp)
        except OSError as err:
            tmp.unlink(missing_ok=True)
            raise HTTPException(409, detail=f"the colour table could not be written to "
                                            f"{tmp}: {err}") from None
        path = tmp
        try:
            with sup.config_lock:
                rec = store.stamped(store.active(), "procedure colour (clicks)")
                path = Path(store.dir) / f"colour_v{rec.version}_{token}.npz"
                os.replace(tmp, path)
                rec = rec.model_copy(update={"colour_table": str(path.resolve())})
                out["saved_version"] = _apply_and_store(sup, store, rec).version
        except BaseException:
            for f in (tmp, path):  # no version names it
                f.unlink(missing_ok=True)
            raise
        out["colour_table"] = rec.colour_table
    elif body.save:
        out["not_saved"] = "the result was refused"
    return out


def _require_simulated_rig(cfg, what: str,
                           live: str = "leave out \"live\": false") -> None:
    """409 unless the rig is the simulated one: these routes render their data (images,
    tracks, the identification experiment) on the simulator, so on real hardware they would
    calibrate the simulator, not this camera or robot. ``live``: how to ask for the live
    variant instead."""
    if cfg.simulated:
        return
    raise HTTPException(409, detail=(
        f"{what} runs on the simulated rig only (it renders its data on the simulator); "
        f"this rig drives real hardware (camera {cfg.camera.source.type!r}, CAN "
        f"{cfg.can.interface!r}). Run it live on this rig's own data (the default here: "
        f"{live}; README: calibrating a real rig), or capture the images or tracks and run "
        "`pongbot calibrate PROCEDURE --image/--images/--before/--after/--tracks ...` with "
        "--save, then activate the version, or POST measured values to /api/calibration"))


def _delay_from_last_identification(request: Request):
    from core.calib.delay import delay_from_report
    from core.calib.result import refuse_on_error, refused

    job = _reported_job(request)
    if job is None:
        return refused("camera_robot_delay_s",
                       "no identification report yet: run the identification first")
    return refuse_on_error("camera_robot_delay_s", lambda: delay_from_report(job.report))


def _table_bounce_from_session(sup):
    """The table's bounce from the loop's rebounds this session (its newest status)."""
    from core.calib.result import refuse_on_error, refused
    from core.calib.table_bounce import PARAMETER, table_bounce_from_rebounds
    from core.predict.bounce_learning import table_priors

    st = sup.latest_status
    if st is None or st.table_bounce is None or st.table_bounce.observed is None:
        return refused(PARAMETER, "no loop status yet: the loop's rebounds are not known")
    return refuse_on_error(PARAMETER, lambda: table_bounce_from_rebounds(
        st.table_bounce.observed, table_priors(sup.config)))


_job_ids = itertools.count(1)
#: held while POST /api/identify checks for a running job and starts the new one
_identify_lock = threading.Lock()


class _IdentJob(ABC):
    """One identification run and its analysis (``core.ident.report``) in a background
    thread; ``_record`` is what a kind of run does to get its recording."""

    rig = "simulated"

    def __init__(self, cfg, body: IdentifyIn) -> None:
        from core.ident.experiment import ExperimentSettings

        self.cfg = cfg
        self.id = next(_job_ids)  # which run a page's proposals came from
        self._model_memo: tuple[str, dict] | None = None  # (robot model JSON, report)
        self.settings = ExperimentSettings(
            duration_s=body.duration_s, rate_hz=cfg.camera.rate_hz,
            noise_sigma_m=body.noise_sigma_m, axes=tuple(body.axes), seed=body.seed)
        self.state = "running"
        self.error: str | None = None
        self.report: dict | None = None
        self.summary: str | None = None
        self.results = []
        self.thread = threading.Thread(target=self._run, name="identify", daemon=True)

    def _run(self) -> None:
        from core.ident.report import analyse_axis, build_report, summary_text

        try:
            rec, stopped = self._record()
            if len(rec) < 1024:
                raise ValueError(f"only {len(rec)} samples recorded (stopped too early); "
                                 "need at least 1024 for one spectral window")
            self.results = [analyse_axis(rec, a, self.cfg) for a in self.settings.axes]
            self.report = build_report(rec, self.results, self.cfg)
            self.summary = summary_text(self.report)
            self.state = "stopped" if stopped else "done"
        except (ValueError, RuntimeError) as err:  # a refusal that says why
            self.error, self.state = str(err), "failed"
        except Exception as err:  # a defect: named here, the traceback in the log
            log.exception("identification run %d failed", self.id)
            self.error = (f"the identification failed unexpectedly: "
                          f"{type(err).__name__}: {err} (the traceback is in the log)")
            self.state = "failed"
        finally:
            if self.state == "running":  # never left running (a new run would be refused)
                self.error = self.error or "the identification thread ended without a result"
                self.state = "failed"

    @abstractmethod
    def _record(self):
        """Run the experiment: (Recording, stopped early)."""

    @abstractmethod
    def progress(self) -> tuple[float, int]:
        """(fraction done, samples recorded)."""

    @abstractmethod
    def stop(self) -> None:
        """End early (the analysis uses what was recorded) and wait for the analysis."""

    def status(self) -> dict:
        progress, samples = self.progress()
        return {"id": self.id, "state": self.state, "progress": progress,
                "samples": samples, "error": self.error, "summary": self.summary,
                "rig": self.rig}


class _SimIdentJob(_IdentJob):
    """On the simulator, in the web process, faster than real time."""

    def __init__(self, cfg, body: IdentifyIn) -> None:
        from core.ident.experiment import SimIdentRig, WhiteNoiseExperiment

        super().__init__(cfg, body)
        rig = SimIdentRig(cfg, seed=body.seed)
        rig.ball = rig.robot.lens_xyz + np.array([0.0, 1.0, 0.0])
        self.exp = WhiteNoiseExperiment(rig, self.settings, cfg)
        self.thread.start()

    def _record(self):
        try:
            while self.exp.step():
                pass
        finally:
            # the simulated rig (renderer, room, robot model: ~85 MB) is done with; the
            # web process kept the last one for good
            self.exp.rig = None
        return self.exp.rec, self.exp.stopped

    def progress(self) -> tuple[float, int]:
        return self.exp.progress, len(self.exp.rec)

    def stop(self) -> None:
        self.exp.stop()
        self.thread.join(timeout=30)


class _LiveIdentJob(_IdentJob):
    """On this rig's own camera and robot, in real time: the loop process runs the
    experiment (``core.ident.live``) and sends its recording back; the analysis runs here."""

    rig = "live"

    def __init__(self, cfg, body: IdentifyIn, sup) -> None:
        from core.telemetry import StartIdentification

        super().__init__(cfg, body)
        self.sup = sup
        self.live = _LiveExperiment(sup, "identification", StartIdentification(
            run_id=self.id, duration_s=body.duration_s, axes=body.axes,
            noise_sigma_m=body.noise_sigma_m, seed=body.seed))
        self.thread.start()

    def _record(self):
        from core.ident.experiment import Recording

        st = self.settings
        fin = self.live.wait(st.settle_s + st.duration_s + 30.0)
        if fin.state == "failed":
            raise RuntimeError(fin.error or "the identification failed")
        return Recording.from_dict(fin.recording), fin.state == "stopped"

    def progress(self) -> tuple[float, int]:
        return self.live.progress

    def stop(self) -> None:
        from core.telemetry import StopExperiment

        loop_call(self.sup.command, StopExperiment())
        self.thread.join(timeout=30)


def _job(request: Request) -> _IdentJob | None:
    """The newest identification run (running, or however it ended)."""
    return getattr(request.app.state, "identify_job", None)


def _reported_job(request: Request) -> _IdentJob | None:
    """The newest run with a report: the newest run, or while it runs (or when it failed or
    was stopped before its analysis) the one before it that had one, so that a failed
    run does not throw away the last good report."""
    job = _job(request)
    if job is not None and job.report is not None:
        return job
    return getattr(request.app.state, "identify_reported_job", None)


def _current_report(job: _IdentJob, sup) -> dict:
    """The job's report with its ``model`` part for the robot model active now (the
    operator may have applied one since the run). The model part takes seconds to compute:
    it is kept per robot model (the page asks for status, report and summary in turn)."""
    from core.ident.report import model_section

    key = sup.config.robot_model.model_dump_json()
    memo = job._model_memo
    if memo is None or memo[0] != key:
        memo = (key, {**job.report, "id": job.id,
                      "model": model_section(sup.config, job.results)})
        job._model_memo = memo
    return memo[1]


@router.post("/api/identify", status_code=202, responses={
    **AUTH_RESPONSES, 409: {"description": "an identification is already running"}})
def start_identify(body: IdentifyIn, request: Request, sup: SupervisorDep,
                   _op: Operator) -> dict:
    # the check and the new job are one step (building a job takes ~1 s): a second start
    # meanwhile is the 409, never a second run that no stop reaches
    with _identify_lock:
        job = _job(request)
        if job is not None and job.state == "running":
            raise HTTPException(409, detail="an identification is already running; stop it "
                                            "first")
        cfg = sup.config.model_copy(deep=True)
        live = body.rig == "live" or (body.rig is None and not cfg.simulated)
        if not live:
            _require_simulated_rig(cfg, "the simulated identification",
                                   live="leave out \"rig\": \"simulated\"")
            job = _SimIdentJob(cfg, body)
        else:
            job = _LiveIdentJob(cfg, body, sup)
        request.app.state.identify_reported_job = _reported_job(request)
        request.app.state.identify_job = job
    return job.status()


@router.get("/api/identify")
def identify_status(request: Request, sup: SupervisorDep) -> dict:
    from core.ident.report import summary_text

    job = _job(request)
    if job is None:
        return {"state": "idle", "progress": 0.0, "samples": 0, "error": None,
                "summary": None}
    st = job.status()
    if job.report is not None:
        st["summary"] = summary_text(_current_report(job, sup))
    return st


@router.post("/api/identify/stop", responses=AUTH_RESPONSES)
def stop_identify(request: Request, _op: Operator) -> dict:
    job = _job(request)
    if job is None or job.state != "running":
        raise HTTPException(409, detail="no identification is running")
    job.stop()
    return job.status()


@router.get("/api/identify/report", responses={404: {"description": "no report yet"}})
def identify_report(request: Request, sup: SupervisorDep) -> dict:
    """The last identification's report; its ``model`` part is the active robot model."""
    job = _reported_job(request)
    if job is None:
        raise HTTPException(404, detail="no identification report yet")
    return _current_report(job, sup)


def _bode(h: np.ndarray) -> dict:
    """Magnitude (dB) and unwrapped phase (deg) of a complex response, as JSON lists."""
    return {"magnitude_db": (20 * np.log10(np.abs(h))).tolist(),
            "phase_deg": np.degrees(np.unwrap(np.angle(h))).tolist()}


@router.get("/api/identify/bode/{axis}/{system}",
            responses={404: {"description": "no such response"}})
def identify_bode(axis: Literal["x", "z"], system: Literal["S", "H_tot", "H_robot",
                                                          "H_camera"],
                  request: Request, sup: SupervisorDep) -> dict:
    """Measured response, its fit and ``model``: the product's active robot model."""
    from core.ident.fits import second_order_response
    from core.ident.report import model_responses

    job = _reported_job(request)
    res = None if job is None else next((r for r in job.results if r.axis == axis), None)
    if res is None:
        raise HTTPException(404, detail=f"no identified {axis.upper()} axis yet")
    fr = res.responses[system]
    out = {"axis": axis, "system": system, "f_hz": fr.f_hz.tolist(),
           "magnitude_db": fr.magnitude_db.tolist(), "phase_deg": fr.phase_deg.tolist(),
           "coherence": fr.coherence.tolist(), "fit": None, "model": None}
    fit = res.numbers.get(system) if system in ("H_robot", "H_camera") else None
    if fit is not None:
        h = second_order_response(fr.f_hz, fit["wn_hz"], fit["zeta"], fit["delay_s"],
                                  fit["gain"])
        out["fit"] = {"params": _finite(fit), **_bode(h)}
    mod = model_responses(sup.config, fr.f_hz)
    if system in mod:
        h = mod[system]
        out["model"] = {**_bode(h), "version": sup.config.robot_model.version}
    return _finite(out)


class ApplyIn(BaseModel):
    """Which proposals of the last identification report to apply (all config keys when
    ``keys`` is omitted)."""

    model_config = _STRICT
    keys: list[str] | None = None
    #: the report the proposals were read from (its ``id``); refused if a newer run has
    #: replaced it since
    report: Annotated[int, Field(ge=1)] | None = None




def _robot_store(request: Request):
    from app.calib_store import RobotModelStore

    store = getattr(request.app.state, "robot_store", None)
    if not isinstance(store, RobotModelStore):
        raise HTTPException(503, detail="no robot model store on this appliance")
    return store


def _switch_robot_model(sup, store, cfg, commit) -> dict:
    """Apply ``cfg`` (the running config with a new ``robot_model``) to the loop hot, then
    ``commit()`` the store change (``apply_then_commit``)."""
    return _robot_model_state(store, apply_then_commit(sup, cfg, commit, "robot model"))


def _robot_model_state(store, rec=None) -> dict:
    act = rec if rec is not None else store.active()
    return {"active": act.model_dump(mode="json"), "versions": store.listing()}


@router.get("/api/robot-model")
def get_robot_model(request: Request) -> dict:
    """The product's active robot model (the belief the identification compares with; not
    the physical robot) and the stored versions (0 = the rig file's)."""
    return _robot_model_state(_robot_store(request))


@router.post("/api/robot-model/activate/{version}", responses={
    **AUTH_RESPONSES, 404: {"description": "no such version"},
    409: {"description": "refused by the loop or not stored (previous model active)"},
    503: {"description": "loop down"}})
def activate_robot_model(version: int, request: Request, sup: SupervisorDep,
                         _op: Operator) -> dict:
    """Make a stored robot model the active one (the running loop takes it hot)."""
    from app.calib_store import CalibrationError, VersionNotFound

    store = _robot_store(request)
    try:
        rec = store.get(version)
    except CalibrationError as err:  # missing: 404; there but unreadable: 409
        raise HTTPException(404 if isinstance(err, VersionNotFound) else 409,
                            detail=str(err)) from None
    with sup.config_lock:
        return _switch_robot_model(sup, store, sup.config.model_copy(
            update={"robot_model": rec}), lambda: store.activate(version))


@router.post("/api/robot-model/rollback", responses={
    **AUTH_RESPONSES, 409: {"description": "nothing to roll back to, or refused"},
    503: {"description": "loop down"}})
def rollback_robot_model(request: Request, sup: SupervisorDep, _op: Operator) -> dict:
    """Re-activate the robot model that was active before the current one (hot)."""
    store = _robot_store(request)
    # the target is worked out under the config lock and exactly it is committed (as in
    # POST /api/calibration/rollback): concurrent roll-backs go one after the other; none
    # to roll back to is the app's CalibrationError 409
    with sup.config_lock:
        prev = store.previous()
        rec = store.get(prev)
        return _switch_robot_model(sup, store, sup.config.model_copy(
            update={"robot_model": rec}), lambda: store.rollback(expect=prev))


@router.post("/api/identify/apply", responses={
    **AUTH_RESPONSES, 404: {"description": "no report yet"},
    409: {"description": "refused by the loop, or not stored"},
    422: {"description": "unknown key or invalid value"},
    503: {"description": "loop down"}})
def apply_proposals(request: Request, sup: SupervisorDep, _op: Operator,
                    body: ApplyIn | None = None) -> dict:
    """Apply the last identification's proposals (``section.field`` -> value), validated as
    a whole ``RigConfig``; the running loop takes them hot (or refuses, 409, and the
    previous configuration stays active). Robot model values (``robot_model.*``, the
    product's belief; the physical ``robot`` is not touched) are then stored as the new
    active robot model version (rollback via /api/robot-model/rollback)."""
    from pydantic import ValidationError

    from core.config import RigConfig, format_validation_error
    from core.ident.report import INFO_ONLY

    job = _reported_job(request)
    if job is None:
        raise HTTPException(404, detail="no identification report yet: run the identification")
    if body is not None and body.report is not None and body.report != job.id:
        raise HTTPException(409, detail=f"the proposals shown come from identification run "
                                        f"{body.report}, not the last one ({job.id}): load "
                                        f"the last run's results and apply those")
    prop = {k: v for k, v in (job.report.get("proposals") or {}).items() if k not in INFO_ONLY}
    keys = sorted(prop) if body is None or body.keys is None else body.keys
    unknown = [k for k in keys if k not in prop]
    if unknown:
        raise HTTPException(422, detail=f"not a proposal of the last identification: "
                                        f"{unknown}; one of {sorted(prop)}")
    if not keys:
        raise HTTPException(422, detail="no proposals to apply")
    with sup.config_lock:  # read-modify-write of the running config
        data = sup.config.model_dump()
        for k in keys:
            section, field = k.split(".", 1)
            if section not in data or field not in data[section]:
                raise HTTPException(422, detail=f"{k}: no such configuration key")
            if prop[k] is None:
                raise HTTPException(422, detail=f"{k}: the identification gave no value")
            data[section][field] = prop[k]
        try:
            cfg = RigConfig.model_validate(data)
        except ValidationError as err:
            raise HTTPException(422, detail=format_validation_error(err, "proposal")) from None
        robot_model = None
        store = _robot_store(request) if any(k.startswith("robot_model.") for k in keys) \
            else None
        same = ("version", "created")
        active = store.active() if store is not None else None
        if active is not None and active.model_dump(exclude=same) \
                == cfg.robot_model.model_dump(exclude=same):
            # the active robot model already is this one (Apply pressed again): no new
            # version of the same values; the rest of the proposals still go to the loop
            cfg = cfg.model_copy(update={"robot_model": active})
            loop_call(sup.apply_config, cfg)
            robot_model = _robot_model_state(store)
        elif store is not None:
            # the loop takes the record exactly as it is then stored
            rec = store.stamped(store.validate(cfg.robot_model.model_dump()), "identified")
            robot_model = _switch_robot_model(
                sup, store, cfg.model_copy(update={"robot_model": rec}),
                lambda: store.save(rec, as_is=True))
        else:
            loop_call(sup.apply_config, cfg)
    return {"applied": {k: prop[k] for k in keys},
            "config": {k: getattr(getattr(sup.config, k.split(".")[0]), k.split(".")[1])
                       for k in keys},
            "robot_model": robot_model}
