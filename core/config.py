"""The rig configuration: validated pydantic models loaded from ``configs/*.toml``.

``load_config(path)`` parses a TOML file and validates it; any problem raises
``ConfigError`` whose message names the dotted key and the reason, e.g.
``rig.toml: camera.rate_hz: Input should be greater than 0``. Unknown keys are refused
(a typo must not silently fall back to a default).

Sections (all SI units unless the name says otherwise):
    camera      the physical camera (intrinsics, distortion, CCD rotation, latency) + source;
                on the sim rig this is the renderer's ground truth
    calibration what the product believes about the camera (vision/pose use only this)
    table, paddle, workspace, ball
    robot       robot dynamics (the simulator's plant and the controller-side model)
    tracer      vision thresholds, seed defaults, expressed in *seed pixels* (see TracerConfig)
    vision      classifier file, HSV fallback, search/ROI, chi-square noise, pose corrections
    predictor   filter / predictor tuning
    control     tracking PD, robot PID, hit timing
    can         python-can interface, channel, bitrate, DBC path, timing
    sim         the simulator's ground truth: ball physics, camera effects, launcher
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Annotated, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)


def _resource_root() -> Path:
    """Where ``configs/``, ``static/`` and ``data/`` (the shipped colour table) are: the
    checkout this package runs from (an editable install, the Docker image), else, for
    a wheel installed without it, ``<prefix>/share/pongbot`` (pyproject's data-files)."""
    here = Path(__file__).resolve().parents[1]
    if (here / "configs").is_dir():
        return here
    import sysconfig

    return Path(sysconfig.get_path("data")) / "share" / "pongbot"


#: the checkout's root, or the installed data files' (``_resource_root``)
REPO_ROOT = _resource_root()
CONFIG_DIR = REPO_ROOT / "configs"
DEFAULT_CONFIG = CONFIG_DIR / "rig.toml"

#: The seed's image distance (px); seed pixel thresholds scale by image_distance_px / this.
SEED_IMAGE_DISTANCE_PX = 366.0


class ConfigError(ValueError):
    """A configuration file or value was refused; the message names the key and reason."""


class _Model(BaseModel):
    # no NaN or inf anywhere: an infinite limit is no limit (x_max_m = inf would let the
    # setpoint limiter walk the robot off its rails), and NaN compares false to every bound
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False,
                              allow_inf_nan=False)


#: A magnitude no setting of this rig comes near (the largest default is 80): a key without
#: a physical range of its own is still refused above it, so that products of settings (a
#: gain times a scale) stay finite instead of overflowing into an infinite setpoint.
SANE_MAX = 1e4
Pos = Annotated[float, Field(gt=0, le=SANE_MAX)]
NonNeg = Annotated[float, Field(ge=0, le=SANE_MAX)]
Prob = Annotated[float, Field(ge=0, le=1)]
#: Plausibility bounds of calibrated values: an optical-axis offset (px), a lens offset
#: from the paddle (m), a height in the robot frame (m).
AxisPx = Annotated[float, Field(ge=-10_000, le=10_000)]
OffsetM = Annotated[float, Field(ge=-1.0, le=1.0)]
HeightM = Annotated[float, Field(ge=-3.0, le=3.0)]
#: An OpenCV HSV colour: hue 0..179, saturation and value 0..255.
HsvTriple = tuple[Annotated[int, Field(ge=0, le=179)], Annotated[int, Field(ge=0, le=255)],
                  Annotated[int, Field(ge=0, le=255)]]

#: Where the reference markers stand by default: above and behind the far end of the table
#: (in front of the spectators), where both stay in view from every lens position of the
#: default workspace (>= 25 px from the image border), ~1 m apart for the triangulation.
DEFAULT_MARKERS_XYZ_M = ((-0.55, 4.1, 0.35), (0.15, 4.1, 1.05))

MarkerXyz = tuple[Annotated[float, Field(ge=-20, le=20)], Annotated[float, Field(ge=-20, le=20)],
                  Annotated[float, Field(ge=-20, le=20)]]


def _check_ordered(model: BaseModel, section: str, *pairs: tuple[str, str]) -> None:
    """Each (low, high) pair of ``model``'s fields in order (ValueError naming them)."""
    for lo, hi in pairs:
        a, b = getattr(model, lo), getattr(model, hi)
        if a > b:
            raise ValueError(f"{section}.{lo} ({a}) is above {section}.{hi} ({b})")


def _check_markers(markers: tuple, min_y_m: float, what: str) -> None:
    """Markers ahead of the robot (y >= ``min_y_m``) and at least 0.1 m apart."""
    for i, p in enumerate(markers):
        if p[1] < min_y_m:
            raise ValueError(f"{what}[{i}] is at y = {p[1]} m: a marker must stand at least "
                             f"{min_y_m} m ahead of the robot (the camera looks along +Y)")
    for i in range(len(markers)):
        for j in range(i + 1, len(markers)):
            if math.dist(markers[i], markers[j]) < 0.1:
                raise ValueError(f"{what}[{i}] and [{j}] are less than 0.1 m apart: the "
                                 f"triangulation needs distinct markers")


# --------------------------------------------------------------------------- camera sources
class SimSource(_Model):
    type: Literal["sim"] = "sim"


class OpenCVSource(_Model):
    """A V4L2/USB camera: ``device`` an index (0 = /dev/video0) or a device path (a stable
    one: /dev/v4l/by-id/...); ``fourcc`` the pixel format to ask for (UVC cameras often
    need "MJPG" for more than 30 fps at 640x480), None = the driver's default."""

    type: Literal["opencv"]
    device: Annotated[int, Field(ge=0)] | Annotated[str, Field(pattern=r"^/dev/\S+$")] = 0
    fourcc: Annotated[str, Field(pattern=r"^[ -~]{4}$")] | None = None


class FileSource(_Model):
    type: Literal["file"]
    path: str
    loop: bool = True


class StreamSource(_Model):
    type: Literal["stream"]
    url: str


CameraSource = Annotated[
    SimSource | OpenCVSource | FileSource | StreamSource, Field(discriminator="type")
]


class CameraConfig(_Model):
    """Camera model. Image distance lambda_p in pixels; for a horizontal angle of view alpha,
    lambda_p = (width/2) / tan(alpha/2) (640 px, 40 deg -> 879.3 px).

    kappa: first-order radial distortion in *normalised* coordinates (x = u / lambda_p):
    x_u = x_d (1 + kappa (x_d^2 + y_d^2)); kappa > 0 is barrel distortion (the seed's model).
    ccd_rot_z_deg / ccd_rot_x_deg: the CCD's rotation about the robot Z / X axes, which moves
    the optical-axis pixel to (u_n, v_n) ~ lambda_p (tan rz, tan rx) from the image centre.
    lens_offset_m: lens centre minus paddle centre, robot frame.
    latency_s: capture -> delivery to the software (on top of the robot's own delay).
    """

    source: CameraSource = Field(default_factory=SimSource)
    width_px: Annotated[int, Field(ge=32, le=8192)] = 640
    height_px: Annotated[int, Field(ge=32, le=8192)] = 480
    rate_hz: Annotated[float, Field(gt=0, le=2000)] = 50.0
    image_distance_px: Annotated[float, Field(gt=10, le=100_000)] = 879.3
    kappa: Annotated[float, Field(ge=-1.0, le=1.0)] = 0.08
    ccd_rot_z_deg: Annotated[float, Field(ge=-20, le=20)] = 2.7
    ccd_rot_x_deg: Annotated[float, Field(ge=-20, le=20)] = 4.9
    lens_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.12)
    latency_s: Annotated[float, Field(ge=0, le=2.0)] = 0.135
    max_frame_age_s: Pos = 0.5

    @property
    def frame_period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def horizontal_fov_deg(self) -> float:
        return math.degrees(2 * math.atan(self.width_px / 2 / self.image_distance_px))

    @property
    def seed_scale(self) -> float:
        """Factor that converts seed pixel lengths to this camera's pixels."""
        return self.image_distance_px / SEED_IMAGE_DISTANCE_PX


class CalibrationConfig(_Model):
    """What the *product* believes about its camera (the calibrated values). The ``camera``
    section describes the physical camera (on the sim rig: the renderer's ground truth);
    vision and pose use only these. Defaults are what the calibration procedures find on the
    default simulated camera (the factory calibration; `pongbot calibrate PROCEDURE` with
    seed 0: image-distance 879.11 px, distortion 0.0825, optical-axis (41.56, 75.65) px,
    table-height -0.1503 m, offset (0.6, 6.0, 119.8) mm), not its truth (879.3, 0.08,
    (41.5, 75.4), -0.15, (0, 0, 120) mm).

    image_distance_px: lambda_p. kappa: radial distortion about the image centre, normalised
    coordinates (see CameraConfig). optical_axis_px: offset (col, row) of the optical-axis
    pixel (u_n, v_n) from the image centre (the seed's (19, 34) px on its camera).
    lens_offset_m: lens centre minus paddle centre, robot frame. table_z_m: table surface.
    colour_table: the colour procedure's table from clicks on the live image, which then
    replaces ``vision.classifier_path`` (the lighting is the venue's). table_bounce: the
    table's (restitution, friction) as the EKF learned them from a session's rebounds (the
    table-bounce procedure), which then replace ``predictor.ekf``'s literature priors
    (``core.predict.bounce_learning.table_priors``); None (a stored version's null; in a rig
    file give the priors' values) = those priors.
    """

    version: Annotated[int, Field(ge=0)] = 0
    created: str = "factory default"
    image_distance_px: Annotated[float, Field(gt=10, le=100_000)] = 879.11
    kappa: Annotated[float, Field(ge=-1.0, le=1.0)] = 0.0825
    # bounds are of plausibility only (the calibration procedures judge tighter ones)
    optical_axis_px: tuple[AxisPx, AxisPx] = (41.56, 75.65)
    lens_offset_m: tuple[OffsetM, OffsetM, OffsetM] = (0.0006, 0.0060, 0.1198)
    table_z_m: HeightM = -0.1503
    # the colour table trained from the operator's clicks on this camera's image (.npz,
    # absolute or relative to vision.data_dir); None = vision.classifier_path
    colour_table: Annotated[str, Field(min_length=1, max_length=1000)] | None = None
    table_bounce: tuple[Annotated[float, Field(gt=0, le=1)],
                        Annotated[float, Field(ge=0, le=1)]] | None = (0.877, 0.244)

    @property
    def seed_scale(self) -> float:
        """Factor that converts seed pixel lengths to this camera's pixels."""
        return self.image_distance_px / SEED_IMAGE_DISTANCE_PX


class TableConfig(_Model):
    z_surface_m: HeightM = -0.15
    near_edge_y_m: float = 0.25
    length_m: Pos = 2.74
    width_m: Pos = 1.525
    net_height_m: Pos = 0.1525

    @property
    def net_y_m(self) -> float:
        return self.near_edge_y_m + self.length_m / 2

    @property
    def far_edge_y_m(self) -> float:
        return self.near_edge_y_m + self.length_m


class PaddleConfig(_Model):
    size_m: Pos = 0.20

    @property
    def half_size_m(self) -> float:
        return self.size_m / 2


class WorkspaceConfig(_Model):
    """Where the paddle centre may go, and how fast (robot frame)."""

    x_min_m: float = -0.75
    x_max_m: float = 0.75
    y_min_m: float = -0.05
    y_max_m: float = 0.25
    z_min_m: float = -0.10
    z_max_m: float = 0.60
    v_max_mps: Pos = 4.0
    a_max_mps2: Pos = 40.0
    park_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.20)

    @model_validator(mode="after")
    def _ordered(self) -> WorkspaceConfig:
        for ax in "xyz":
            lo, hi = getattr(self, f"{ax}_min_m"), getattr(self, f"{ax}_max_m")
            if not lo < hi:
                raise ValueError(f"{ax}_min_m ({lo}) must be below {ax}_max_m ({hi})")
        px, py, pz = self.park_xyz_m
        if not (self.x_min_m <= px <= self.x_max_m and self.y_min_m <= py <= self.y_max_m
                and self.z_min_m <= pz <= self.z_max_m):
            raise ValueError(f"park_xyz_m {self.park_xyz_m} lies outside the workspace")
        return self


class BallConfig(_Model):
    radius_m: Pos = 0.020
    mass_kg: Pos = 0.0027


class RobotConfig(_Model):
    """The physical robot: on the simulated rig, the simulator's truth (``core.sim.robot``
    runs these dynamics); its firmware facts (cycle_s, feedback_period_s, watchdog_s, the
    pre-programmed stroke) are also what the product reads for timing. What the *product*
    believes about the dynamics is ``RobotModelConfig`` (identified, versioned); applying a
    robot model never changes this section. The plant H_robot (setpoint u -> paddle
    position r) per axis is second order (plant_wn_hz, plant_zeta) with a pure delay
    plant_delay_s and a zero-order hold at cycle_s. The camera sits on a rod: c = r through
    a resonance at rod_resonance_hz. The hit stroke is a pre-programmed move along +Y
    started by a hit command.
    """

    cycle_s: Annotated[float, Field(ge=1e-3, le=1)] = 0.014
    plant_wn_hz: Pos = 1.5
    plant_zeta: Pos = 0.50
    plant_delay_s: NonNeg = 0.025
    rod_resonance_hz: Pos = 7.5
    rod_zeta: Pos = 0.05
    stroke_latency_s: NonNeg = 0.060
    stroke_duration_s: Pos = 0.20
    stroke_depth_m: Pos = 0.10
    watchdog_s: Pos = 0.100
    feedback_period_s: Annotated[float, Field(ge=1e-3, le=1)] = 0.014
    # core.sim.robot: the actuator lags the reported intermediate setpoint by motor_lag_s;
    # the planner saturates at these actuator limits (above the setpoint limits).
    motor_lag_s: NonNeg = 0.007
    actuator_v_max_mps: Pos = 6.0
    actuator_a_max_mps2: Pos = 80.0

    @model_validator(mode="after")
    def _stroke_timing(self) -> RobotConfig:
        if not self.stroke_latency_s < self.stroke_duration_s:
            raise ValueError(f"stroke_latency_s ({self.stroke_latency_s}) must be below "
                             f"stroke_duration_s ({self.stroke_duration_s})")
        return self

    @model_validator(mode="after")
    def _feedback_on_the_cycle(self) -> RobotConfig:
        # the robot reports at the end of a cycle: every n-th one (core.sim.robot_node)
        n = self.feedback_period_s / self.cycle_s
        if round(n) < 1 or abs(n - round(n)) > 1e-6 * max(1.0, n):
            raise ValueError(f"feedback_period_s ({self.feedback_period_s}) must be a whole "
                             f"number of cycles (cycle_s = {self.cycle_s}): the robot "
                             "reports at the end of a cycle")
        return self

    def feedback_every_cycles(self) -> int:
        """How many cycles apart the robot reports its position (feedback_period_s)."""
        return round(self.feedback_period_s / self.cycle_s)


class RobotModelConfig(_Model):
    """What the *product* believes about the robot's dynamics (the ``robot`` section is the
    physical robot: on the sim rig, the simulator's truth). Set by applying an identified
    model (``core.ident.report.proposals``; versioned by ``app.calib_store.RobotModelStore``)
    and used as "the model" the identification compares with (``core.ident.report``:
    model curves and tracking margins), by the controller's arrival-timed setpoints
    (``core.control.arrival``: wn, zeta, delay) and by the predictor's camera-rod filter
    (rod_*). Same meaning as the ``robot`` fields of the same
    name: H_robot = second order (plant_wn_hz, plant_zeta) with delay plant_delay_s (the
    step-measured delay; a white-noise identification at the camera rate sees it plus half
    a camera period), the camera rod a resonance (rod_resonance_hz, rod_zeta). Defaults
    are what identification finds on the default simulated robot.
    """

    version: Annotated[int, Field(ge=0)] = 0
    created: str = "factory default"
    plant_wn_hz: Annotated[float, Field(gt=0, le=50)] = 1.5
    plant_zeta: Annotated[float, Field(gt=0, le=10)] = 0.50
    plant_delay_s: Annotated[float, Field(ge=0, le=1)] = 0.025
    rod_resonance_hz: Annotated[float, Field(gt=0, le=200)] = 7.5
    rod_zeta: Annotated[float, Field(gt=0, le=2)] = 0.05


class TracerConfig(_Model):
    """Tracer / single-set thresholds with the seed's defaults, **in seed pixels** (the seed's
    camera has lambda_p = 366 px). Lengths are multiplied by CameraConfig.seed_scale and areas
    by its square at run time (``core.vision.tracer`` does this), so the same numbers work
    for any camera. Every field can be changed while running.
    """

    min_m00_seed_px2: NonNeg = 15.0
    min_fill: Annotated[float, Field(ge=0, le=2)] = 0.75
    # seed: "trace length > 3"; the vertical quadratic's chi2 needs 4 points (3 parameters
    # and one degree of freedom), so fewer cannot be honoured and is refused
    min_trace_length: Annotated[int, Field(ge=4, le=50)] = 4
    max_vert_accel_seed_px: float = -0.001
    max_trace_age_s: Pos = 0.600
    max_step_u_seed_px: Pos = 50.0
    max_step_v_seed_px: Pos = 50.0
    # beyond the seed: a trace with a course (>= 2 points) also takes a set within the step
    # gates of its predicted position (not only of its last point): a near ball's fast fall
    # outgrows the seed's fixed steps. False = the seed's gates about the last point only.
    step_from_prediction: bool = True
    max_chi2: Pos = 2.5
    roi_half_size_seed_px: Pos = 40.0
    # images a trace may go unseen (occlusion, dropout) and still be continued; 5 = 100 ms
    # at 50 Hz, long enough for the ball passing behind a foreground object
    max_missed_frames: Annotated[int, Field(ge=0, le=100)] = 5
    # beyond the seed: the fitted vertical acceleration must also reach this fraction of
    # what gravity gives at the blob's distance (g dt^2 sqrt(m00) / (sqrt(pi) r) px/frame^2);
    # 0 = only the seed's sign test. Rejects static look-alikes whose fit is flat.
    min_vert_accel_g: Annotated[float, Field(ge=0, le=2)] = 0.25
    # beyond the seed: before fitting, rescale each v by Y_i / Y_now (Y from a straight-line
    # fit of 1/sqrt(m00)) so the approach (v ~ Z / Y) does not bend the parabola.
    approach_compensation: bool = True
    # beyond the seed: a ball comes toward the robot; its distance Y = sqrt(pi) r lambda /
    # sqrt(m00) must shrink at >= this speed (straight-line fit over the window) once the
    # window is full (fit_window points); shorter traces that approach are preferred.
    # Rejects static look-alikes that the moving eye-in-hand camera makes "fall". 0 = off.
    min_approach_mps: NonNeg = 1.0
    # beyond the seed (hysteresis on the single-set criteria): pixel sets whose areas pass
    # both tests scaled by this factor (m00 > f min_m00, m00 > f (min_fill side)^2) may
    # start or continue a trace, but only a set passing the seed's own criteria can bring
    # or carry the focus measurement. A far ball measured a few pixels under the minimum,
    # or stretched by motion blur, still counts toward the trace length. 1 = the seed's rule.
    track_m00_factor: Annotated[float, Field(gt=0, le=1)] = 0.8
    # beyond the seed (core.vision.split): a set at least split_flat_fraction of whose
    # pixels lie within split_contrast x its brightness level is a flat look-alike; its
    # sub-sets off that level (a shaded ball flying in front of it) are offered as sets of
    # their own. split_contrast 0 = off.
    split_contrast: Annotated[float, Field(ge=0, le=0.5)] = 0.06
    split_flat_fraction: Annotated[float, Field(gt=0, le=1)] = 0.75
    # association and bounce gates (core.vision.tracer; beyond the seed, whose bounce
    # "needs its own criteria"): a set continues a trace when its area is within
    # area_ratio_min..max of the last point's per image (an approaching ball at 13 m/s
    # grows ~2x per image at 0.6 m), and within pred_gate x the step gates of the trace's
    # prediction (step_from_prediction); a point bounce_sigma sigma ABOVE the falling
    # parabola's prediction, its size within bounce_area_ratio_min..max of the last,
    # starts a new segment (the bounce)
    area_ratio_min: Annotated[float, Field(gt=0, le=1)] = 0.5
    area_ratio_max: Annotated[float, Field(ge=1, le=10)] = 2.5
    pred_gate: Annotated[float, Field(gt=0, le=2)] = 0.5
    bounce_sigma: Annotated[float, Field(gt=0, le=20)] = 4.0
    bounce_area_ratio_min: Annotated[float, Field(gt=0, le=1)] = 0.6
    bounce_area_ratio_max: Annotated[float, Field(ge=1, le=10)] = 1.8


class VisionConfig(_Model):
    """Vision pipeline settings beyond the seed's tracer thresholds (``core.vision``).

    classifier_path: trained colour look-up table (.npz, ``pongbot train-colour``), relative
    to ``data_dir`` (itself relative to the repository root unless absolute); "" = use the
    HSV thresholds below (OpenCV HSV: H 0-179, S and V 0-255). The default file is the LUT
    trained on simulator renders (``pongbot train-colour --from-sim 300 --bits 6 --seed 3``).
    search_decimation: the full-frame search classifies every n-th pixel (blobs are then
    refined at full resolution around each candidate). max_blob_fraction: blobs larger than
    this fraction of the image are refused (no usable ball is that close). max_candidates:
    per frame, the largest candidates kept. fit_window: points of a trace segment used for
    the quadratic fit. chi2_sigma_seed_px (+ chi2_sigma_rel x blob diameter): the assumed
    centroid noise that normalises the chi-square. focus_keep_factor: the current focus
    wins unless another trace's chi-square is below this factor times its own. roi: search
    around the predicted position once focused. pose_*: the appendix-A/B corrections.
    focus_backlog: when a trace first becomes the focus, its earlier images (the
    ``min_trace_length`` - 1 that built it) are reported as measurements too, so the
    predictor starts from a 60 ms track instead of one point (beyond the seed, which
    reported the focus from then on only). pose_correct_coverage: the focus m00 is the
    ball's coverage integral (``core.vision.coverage``: sub-pixel, blur-proof), unmixed from
    the background with the ball's colour direction -- the trained LUT's, else
    ball_colour_bgr (the HSV thresholds know no colour); without one, or where the
    background does not allow it, the blur correction above.
    """

    data_dir: str = "data"
    classifier_path: str = "colour_lut_sim.npz"
    hsv_lo: HsvTriple = (3, 110, 70)
    hsv_hi: HsvTriple = (24, 255, 255)
    search_decimation: Annotated[int, Field(ge=1, le=8)] = 3
    max_blob_fraction: Annotated[float, Field(gt=0, le=1)] = 0.25
    max_candidates: Annotated[int, Field(ge=1, le=64)] = 8
    fit_window: Annotated[int, Field(ge=4, le=50)] = 8
    chi2_sigma_seed_px: Pos = 0.5
    chi2_sigma_rel: NonNeg = 0.02
    focus_keep_factor: Annotated[float, Field(gt=0, le=1)] = 0.5
    roi: bool = True
    pose_correct_off_axis: bool = True
    pose_correct_border: bool = True
    pose_correct_ccd_rotation: bool = True
    pose_correct_sphere: bool = True
    # motion blur smears the ball into a stadium (m00 too large, the ball seems nearer):
    # the focus m00 is replaced by the disc area from m00 and the across-path second moment
    pose_correct_blur: bool = True
    pose_correct_coverage: bool = True
    ball_colour_bgr: tuple[Pos, Pos, Pos] | None = None
    focus_backlog: bool = True

    @model_validator(mode="after")
    def _hsv_box(self) -> VisionConfig:
        bad = [n for n, lo, hi in zip("HSV", self.hsv_lo, self.hsv_hi, strict=True) if lo > hi]
        if bad:
            raise ValueError(f"hsv_lo {self.hsv_lo} must not exceed hsv_hi {self.hsv_hi} "
                             f"(channel {', '.join(bad)})")
        return self


class KalmanConfig(_Model):
    """The seed's Kalman filter (SPEC section 4): measurement variance R and model (process)
    variances Q per axis, applied once per camera interval as the seed does. predict_step_s:
    step of the discrete predictor (the seed iterates at the camera rate; finer is allowed)."""

    meas_var_m2: Pos = 2.5e-3
    q_pos_m2: Pos = 2.5e-3
    q_vel_m2ps2: Pos = 0.25
    predict_step_s: Annotated[float, Field(ge=1e-4, le=0.05)] = 0.005


class EkfConfig(_Model):
    """Drag- and spin-aware EKF (``core.predict.ekf``). Priors and bounds come from the
    literature for a 40 mm, 2.7 g ball -- never from the simulator's own ``sim.ball``.

    Drag a_d = -k_d |v| v with k_d = rho C_d A / (2 m); C_d is estimated inside
    [drag_coefficient_min, drag_coefficient_max] around the prior (literature 0.4-0.5).
    Lift a_l = s x v: s (1/s) is estimated; s = k_l omega with k_l = rho C_l A r / (2 m)
    converts it to spin omega for the bounce; C_l is the slope of the lift coefficient in the
    spin parameter S = r |omega| / |v| (low-S fits for spinning spheres give C_L ~ 0.5-0.7 S;
    the prior takes the low end, only the bounce's spin estimate depends on it).
    Bounce: restitution on the normal velocity (literature 0.85-0.93), Coulomb friction
    (0.1-0.3) on the contact-point velocity, limited by rolling (hollow sphere, I = 2/3 m r^2).
    learn_bounce: estimate e and mu from observed rebounds (running means over the session,
    the prior counted bounce_prior_weight times, clamped to [*_min, *_max];
    ``core.predict.bounce_learning``: the loop keeps them across balls, mode switches and
    config applies, ``pongbot eval`` across the shots of a session).
    q_*: process-noise spectral densities (white acceleration / parameter random walk;
    q_drag_ps is relative: var(k_d) grows by q_drag_ps k_d0^2 per second).
    init_points: the filter starts from a least-squares fit of position and velocity through
    this many observations (2: the two-point start; the first prediction comes after
    max(init_points, min_measurements), and at a new focus the vision's backlog brings the
    images that built its trace at once). init_vel_sigma_mps caps the start's velocity sigma.
    min_measurements: accepted observations before the first impact prediction (overrides
    predictor.min_measurements: the filter's start already gives a velocity, and an earlier
    first setpoint matters more to the slow robot than that prediction's larger error).
    resume_gap_s: a ball out of sight for longer than predictor.new_ball_gap_s (a lob above
    the camera's view) but no longer than this is the same ball when it reappears inside the
    innovation gate of the filter's prediction (its velocity, drag and spin are kept).
    """

    air_density_kgpm3: Pos = 1.2
    drag_coefficient_prior: Pos = 0.45
    drag_coefficient_sigma: Pos = 0.06
    drag_coefficient_min: NonNeg = 0.30
    drag_coefficient_max: Pos = 0.60
    lift_coefficient_prior: Pos = 0.5
    lift_sigma_prior_ps: Pos = 0.5
    lift_max_ps: Pos = 2.0
    restitution_prior: Annotated[float, Field(gt=0, le=1)] = 0.90
    restitution_sigma: NonNeg = 0.03
    friction_prior: NonNeg = 0.20
    friction_sigma: NonNeg = 0.07
    learn_bounce: bool = True
    learn_after_s: Pos = 0.1
    bounce_prior_weight: Pos = 3.0
    restitution_min: Annotated[float, Field(gt=0, le=1)] = 0.80
    restitution_max: Annotated[float, Field(gt=0, le=1)] = 0.95
    friction_min: NonNeg = 0.05
    friction_max: NonNeg = 0.40
    # the contact model's own error on the rebound (v', s'): a contact that ends rolling maps
    # (v, s) onto fewer dimensions (the rebound spin follows the rebound velocity), which the
    # ideal model would make certain -- the filter's covariance would lose its rank there
    bounce_velocity_sigma_mps: Pos = 0.02
    bounce_spin_sigma_ps: Pos = 0.05
    q_accel_m2ps3: NonNeg = 0.5
    q_drag_ps: NonNeg = 0.01
    q_lift_ps3: NonNeg = 0.05
    init_vel_sigma_mps: Pos = 3.0
    init_points: Annotated[int, Field(ge=2, le=10)] = 3
    min_measurements: Annotated[int, Field(ge=2, le=50)] = 2
    resume_gap_s: NonNeg = 1.0
    # (steps per prediction = horizon_s / integrate_step_s: bounded so a frame stays a frame)
    integrate_step_s: Annotated[float, Field(ge=1e-3, le=0.05)] = 0.02
    horizon_s: Annotated[float, Field(gt=0, le=10)] = 2.0

    @model_validator(mode="after")
    def _ranges(self) -> EkfConfig:
        _check_ordered(self, "predictor.ekf", ("drag_coefficient_min", "drag_coefficient_max"),
                       ("restitution_min", "restitution_max"), ("friction_min", "friction_max"))
        return self


class PredictorConfig(_Model):
    """Predictor tuning. camera_robot_delay_s: the camera-vs-robot feedback delay difference
    (seed: 135 ms, used as 7 camera intervals = 140 ms); the robot position at capture time is
    looked up this far back; a capture time after the newest robot report (a short camera
    delay) is served by extrapolating the last reports for up to robot_extrapolation_s.
    report_lead_s: how far the robot's reports lead its actual paddle (it reports the
    intermediate setpoint, which the actuator reaches about half a 14 ms cycle later; seed
    section 5). A calibrated camera_robot_delay_s includes it (the report that places the
    lens at a capture is the one published that much before it), so the image itself was
    captured report_lead_s after t_delivered - camera_robot_delay_s: that later time is the
    observation's time stamp (core.predict.measurements).
    rod_compensation: the lens is the reported position filtered through the camera rod's
    resonance (robot_model.rod_*), not the reported position itself.
    gate_sigma: innovation gate (outlier rejection), Mahalanobis distance of the 3-D
    innovation; max_consecutive_rejections rejected in a row re-initialise
    the filter (a new ball); so does a gap of new_ball_gap_s without an observation.

    Monocular noise model (core.predict.measurements): sigma along the optical axis
    the pose scales the whole camera-frame vector c by 1/sqrt(m00), so an area error gives
    c (1 + eps) with sigma_eps = sigma_Y / Y = max(meas_sigma_floor_m / Y, meas_sigma_rel_y)
    (= 1/2 sigma_m00 / m00), and the centroid error adds meas_centroid_sigma_px * Y / lambda_p
    across the optical axis (X, Z). sigma_Y is multiplied by the measurement's path:
    meas_sigma_scale_coverage for a coverage area (``vision.pose_correct_coverage``; on
    rendered shots its depth error is 0.4 % rms, 0.4 % of images beyond 3 %),
    meas_sigma_scale_set for the set's own or deblurred area (2.0 % rms, 12 % beyond 3 %);
    a ball measured by the circle through its outline (cut by the border, or partly hidden)
    by meas_sigma_scale_circle / q, q its visible share (the error times q is 4.1 % rms on
    rendered shots, against 1.5 % nominal).
    The seed's Kalman and the polynomial fit keep the fixed R kalman.meas_var_m2; the EKF
    uses this model.

    Bounce detector (seed eq. 18, Kalman and poly): Z'' = (Z_i - 2 Z_{i-1} + Z_{i-2}) Fs^2 >
    bounce_accel_mps2 while the ball is within bounce_band_m above the table (ball centre).
    """

    # (within the loop's 3 s of robot reports, core.predict.measurements.RobotHistory)
    camera_robot_delay_s: Annotated[float, Field(ge=0, le=1.0)] = 0.140
    robot_extrapolation_s: Annotated[float, Field(ge=0, le=0.5)] = 0.030
    report_lead_s: Annotated[float, Field(ge=0, le=0.1)] = 0.007
    rod_compensation: bool = True
    gate_sigma: Pos = 4.0
    gate_enabled: bool = True
    max_consecutive_rejections: Annotated[int, Field(ge=1, le=50)] = 3
    new_ball_gap_s: Pos = 0.30
    min_measurements: Annotated[int, Field(ge=2, le=50)] = 3
    meas_sigma_rel_y: Pos = 0.015
    meas_sigma_scale_coverage: Pos = 0.5
    meas_sigma_scale_set: Pos = 1.4
    meas_sigma_scale_circle: Pos = 2.7
    meas_sigma_floor_m: Pos = 0.003
    meas_centroid_sigma_px: Pos = 0.3
    bounce_accel_mps2: Pos = 60.0
    bounce_band_m: Pos = 0.15
    kalman: KalmanConfig = Field(default_factory=KalmanConfig)
    ekf: EkfConfig = Field(default_factory=EkfConfig)


class ReferenceConfig(_Model):
    """Fixed reference markers (SPEC 8: a fixed reference object in the scene removes the need
    for robot position feedback in the pose): two to four spheres of radius_m at surveyed
    robot-frame positions markers_xyz_m, told apart from the scene by their colour (OpenCV
    HSV between hsv_lo and hsv_hi). ``enabled``: each image's lens position is measured
    from the markers in it (``core.pose.reference``: the rays toward two or more of them
    triangulated) instead of worked out from the robot's position reports and the
    calibrated camera-robot delay; an image without two usable markers falls back to the
    reports. search_half_px: the window (+ the marker's radius) searched about a marker's
    last place; max_residual_m: two markers' rays must pass this close to one lens position
    (else the image's markers are not trusted: a ball in front of one, a look-alike).
    max_jump_m: a lens position this far from the previous image's (within 0.1 s) is not
    trusted either."""

    enabled: bool = False
    markers_xyz_m: Annotated[tuple[MarkerXyz, ...], Field(min_length=2, max_length=4)] = \
        DEFAULT_MARKERS_XYZ_M
    radius_m: Annotated[float, Field(gt=0.005, le=0.5)] = 0.07
    hsv_lo: HsvTriple = (145, 200, 90)
    hsv_hi: HsvTriple = (162, 255, 255)
    search_half_px: Annotated[float, Field(ge=10, le=1000)] = 60.0
    max_residual_m: Annotated[float, Field(gt=0, le=1)] = 0.02
    max_jump_m: Annotated[float, Field(gt=0, le=2)] = 0.15

    @model_validator(mode="after")
    def _valid(self) -> ReferenceConfig:
        _check_markers(self.markers_xyz_m, 0.5, "reference.markers_xyz_m")
        if any(a > b for a, b in zip(self.hsv_lo, self.hsv_hi, strict=True)):
            raise ValueError(f"reference.hsv_lo {self.hsv_lo} must not exceed hsv_hi "
                             f"{self.hsv_hi} in any channel")
        return self


class ControlConfig(_Model):
    """Tracking PD (camera error; P, D corner in Hz) and robot-position PID (P, I and D
    corners in Hz), seed section 5 / appendix C."""

    tracking_p_x: Pos = 0.57
    tracking_d_hz_x: Pos = 0.50
    tracking_p_z: Pos = 0.43
    tracking_d_hz_z: Pos = 0.45
    # The seed's P acts in its own units; this maps it onto a metre-per-metre setpoint
    # increment per frame: u = r + scale * P (e + T_d de/dt). No scale reproduces the seed's
    # margins on this plant (core.control.tracking): 0.28 gives X crossover 0.19 Hz, PM 93
    # deg, GM 10.2 dB, 90 % of a step in ~2.2 s (the seed: 0.72 Hz, 59 deg, 6.4 dB, 405 ms)
    tracking_scale: Pos = 0.28
    # prediction modes: the impact is the robot's setpoint (SPEC 4; the robot's planner is
    # its own position loop), or (true) it is the target of the vision-side robot PID
    # (core.control.robot_pid). With the safety limiter on the setpoints the vision-side PID
    # winds up (~45 % overshoot on a 0.25 m step), so the direct setpoint is the default.
    impact_through_pid: bool = False
    # ekf mode: prior spread of impact points about the park position (x, z), m;
    # the target is the posterior mean park + S0 (S0 + C)^-1 (impact - park) with the
    # impact's covariance C (an uncertain early prediction moves the paddle part way);
    # 0 = off (the impact as it is), the default: with the arrival-timed setpoint below the
    # shrinkage costs hits (300 sim shots, seed 1 / 2: 161 / 154 hits off, 157 / 152 with
    # 0.5 / 0.4 m), and the EKF's impact covariance is conservative (the error is a median
    # 0.14-0.28 sigma on the sim shots, 0.14-0.33 sigma on the recorded ones), so it
    # shrinks too much. The truth (oracle) has no C, so it is unaffected either way
    impact_prior_sigma_x_m: NonNeg = 0.0
    impact_prior_sigma_z_m: NonNeg = 0.0
    # prediction modes: lead the setpoint so that the robot (as ``robot_model`` believes it
    # moves) is on the target at the predicted impact time (core.control.arrival), instead of
    # setpoint = target; the lead is capped at max_gain x the remaining distance
    arrival_shaping: bool = True
    # ... in these prediction modes only: the seed predictors' impact times come ~80-90 ms
    # early and their points are noisier, and led toward them the robot overshoots (300 sim
    # shots, seed 1 / 2, shaped vs not: kalman 56 / 59 vs 59 / 73, poly 74 / 67 vs 86 / 85)
    arrival_modes: tuple[Literal["kalman", "poly", "ekf"], ...] = ("ekf",)
    arrival_max_gain: Annotated[float, Field(ge=1, le=20)] = 1.5
    arrival_feedback_gain: Annotated[float, Field(ge=0, le=1)] = 0.3
    # ... on the target on average over t* - w, t*, t* + w: the impact time is uncertain by
    # tens of ms, and the robot should not still be on its way at an early impact
    arrival_window_s: Annotated[float, Field(ge=0, lt=1)] = 0.04
    # every mode: hold a setpoint back where the robot's predicted response to it (as
    # ``robot_model`` believes it moves: ~16 % step overshoot) would leave the workspace;
    # off, a move to an edge carries the paddle up to ~0.1 m past it (core.control.envelope)
    keep_response_inside: bool = True
    pid_p: Pos = 1.0
    pid_i_hz: Pos = 0.45
    # (5e-324 passed as > 0 and divided by zero building the PID: 2 / (dt wd) underflowed)
    pid_d_hz: Annotated[float, Field(ge=0.01, le=SANE_MAX)] = 0.75
    # the seed's explicit integral at pid_i_hz on top of the fed-back position (which
    # already integrates): a type-2 loop, ~37 % step overshoot on this robot, so off
    pid_integral: bool = False


class CanConfig(_Model):
    interface: str = "virtual"
    channel: str = "pongbot"
    bitrate: Annotated[int, Field(gt=0)] = 1_000_000
    dbc_path: str = "robot.dbc"
    heartbeat_period_s: Annotated[float, Field(ge=1e-3, le=1)] = 0.020
    # no position feedback for this long: the robot is reported lost and sent to park (a
    # host starved of CPU can miss ~0.2 s of reports and the robot is still fine: its own
    # watchdog guards it; this is for a robot that stopped reporting)
    feedback_timeout_s: Annotated[float, Field(ge=0.05, le=5)] = 0.5
    # a robot watchdog fault (HEARTBEAT_LOSS, STALE_SETPOINT: our frames were late, e.g. a
    # host stall) is reset by the host once its frames flow again (the robot refuses while
    # the cause lasts); never an e-stop, a limit violation or a bus error
    auto_reset_watchdog_faults: bool = True
    receive_own_messages: bool = False
    # adapter-specific keyword arguments for python-can's Bus (e.g. slcan's tty_baudrate,
    # pcan's device_id); interface, channel, bitrate and receive_own_messages have keys above
    options: dict[str, str | int | float | bool] = Field(default_factory=dict)

    @field_validator("options")
    @classmethod
    def _options_not_the_keys_above(cls, v: dict) -> dict:
        taken = sorted(set(v) & {"interface", "channel", "bitrate", "receive_own_messages"})
        if taken:
            raise ValueError(f"{', '.join(taken)}: set by can.{taken[0]}, not in can.options")
        return v

    def dbc_file(self) -> Path:
        p = Path(self.dbc_path)
        return p if p.is_absolute() else CONFIG_DIR / p


class BallPhysicsConfig(_Model):
    """The simulator's ground-truth physics (never read by the predictors); core.sim.ball.

    Drag: F_d = -1/2 rho C_d A |v| v. Magnus: F_m = 1/2 rho C_l A r (omega x v), i.e. a lift
    coefficient C_l * S growing linearly with the spin parameter S = r|omega|/|v| (C_l = 0.6:
    0.12 at S = 0.2, 0.36 at S = 0.6, the range measured on table-tennis balls). C_d = 0.5
    fits the recorded launcher tracks best (pre-bounce RMS about 2 mm with fitted spin). Bounce:
    restitution e on the normal velocity, Coulomb slip friction mu on the contact point's
    tangential velocity until it rolls (changes spin). dt_s: RK4 step (<= 1 ms)."""

    air_density_kgpm3: Pos = 1.2
    drag_coefficient: NonNeg = 0.50
    lift_coefficient: NonNeg = 0.60
    restitution: Annotated[float, Field(gt=0, le=1)] = 0.88
    friction: NonNeg = 0.25
    dt_s: Annotated[float, Field(ge=1e-5, le=0.001)] = 0.001


class CameraEffectsConfig(_Model):
    """Simulated camera effects (core.sim.camera). noise_sigma: sensor noise std (grey
    levels). flicker: global gain 1 + A sin(2 pi flicker_hz t + phi), averaged over the
    exposure (A sin(pi f e) / (pi f e) at the mid-exposure time). motion_blur: integrate
    the ball over exposure_s using its velocity relative to the lens. occlusion_rate:
    probability per frame that a foreground object starts covering part of the ball (2-5
    frames). distractor_rate: share of 1-s windows in which an orange distractor (cap,
    shirt, poster, second ball) is present, fixed in the world. render_background: room,
    table and people (off: plain grey)."""

    noise_sigma: NonNeg = 3.0
    flicker_amplitude: Prob = 0.05
    flicker_hz: Annotated[float, Field(ge=0, le=1000)] = 100.3
    motion_blur: bool = True
    exposure_s: Annotated[float, Field(ge=0, le=0.05)] = 0.004
    occlusion_rate: Prob = 0.02
    distractor_rate: Prob = 0.05
    render_background: bool = True


class LauncherConfig(_Model):
    """The simulated opponent (core.sim.launcher): launch speed range, largest spin
    magnitude (rev/s) and the rate tracks are sampled at."""

    speed_min_mps: Pos = 3.0
    speed_max_mps: Pos = 13.0
    spin_max_rps: NonNeg = 60.0
    sample_rate_hz: Annotated[float, Field(ge=100, le=SANE_MAX)] = 200.0

    @model_validator(mode="after")
    def _speeds(self) -> LauncherConfig:
        _check_ordered(self, "sim.launcher", ("speed_min_mps", "speed_max_mps"))
        return self


class SimReferenceConfig(_Model):
    """Fixed reference markers in the simulated hall (the physical truth; the product's
    belief is ``[reference]``): matt spheres of radius_m and colour bgr at markers_xyz_m
    (robot frame), drawn over the rest of the hall (place them in clear view: the room's
    people and furniture are not drawn in front of them). Empty (the default): none."""

    markers_xyz_m: Annotated[tuple[MarkerXyz, ...], Field(max_length=4)] = ()
    radius_m: Annotated[float, Field(gt=0.005, le=0.5)] = 0.07
    bgr: tuple[Annotated[int, Field(ge=0, le=255)], Annotated[int, Field(ge=0, le=255)],
               Annotated[int, Field(ge=0, le=255)]] = (200, 0, 220)

    @model_validator(mode="after")
    def _markers_apart(self) -> SimReferenceConfig:
        _check_markers(self.markers_xyz_m, 0.5, "sim.reference.markers_xyz_m")
        return self


class SimConfig(_Model):
    seed: Annotated[int, Field(ge=0, le=2**32 - 1)] = 0
    ball: BallPhysicsConfig = Field(default_factory=BallPhysicsConfig)
    camera: CameraEffectsConfig = Field(default_factory=CameraEffectsConfig)
    launcher: LauncherConfig = Field(default_factory=LauncherConfig)
    reference: SimReferenceConfig = Field(default_factory=SimReferenceConfig)


class RigConfig(_Model):
    name: Annotated[str, Field(max_length=200)] = "seed-faithful"
    camera: CameraConfig = Field(default_factory=CameraConfig)
    calibration: CalibrationConfig = Field(default_factory=CalibrationConfig)
    table: TableConfig = Field(default_factory=TableConfig)
    paddle: PaddleConfig = Field(default_factory=PaddleConfig)
    workspace: WorkspaceConfig = Field(default_factory=WorkspaceConfig)
    ball: BallConfig = Field(default_factory=BallConfig)
    robot: RobotConfig = Field(default_factory=RobotConfig)
    robot_model: RobotModelConfig = Field(default_factory=RobotModelConfig)
    tracer: TracerConfig = Field(default_factory=TracerConfig)
    vision: VisionConfig = Field(default_factory=VisionConfig)
    predictor: PredictorConfig = Field(default_factory=PredictorConfig)
    control: ControlConfig = Field(default_factory=ControlConfig)
    reference: ReferenceConfig = Field(default_factory=ReferenceConfig)
    can: CanConfig = Field(default_factory=CanConfig)
    sim: SimConfig = Field(default_factory=SimConfig)

    @property
    def simulated(self) -> bool:
        """The simulated rig: the rendered camera and the simulated robot on the virtual
        bus (the embedded default). Anything else drives real hardware, at least in part."""
        return self.camera.source.type == "sim" and self.can.interface == "virtual"

    @model_validator(mode="after")
    def _workspace_in_setpoint_range(self) -> RigConfig:
        # every setpoint inside the workspace must be one the CAN protocol can carry (its
        # SETPOINT signals' range): else each one beyond it, park included, failed to encode
        # at run time, on every tick
        from core.io.can_protocol import load_protocol

        try:
            proto = load_protocol(self.can.dbc_file())
        except (OSError, ValueError):
            return self  # the link's start names a missing or broken DBC file
        for ax, (lo, hi) in proto.setpoint_range_m().items():
            for key in (f"{ax}_min_m", f"{ax}_max_m"):
                v = getattr(self.workspace, key)
                if not lo <= v <= hi:
                    raise ValueError(
                        f"workspace.{key} ({v} m) lies outside the CAN protocol's SETPOINT "
                        f"{ax} range [{lo:g}, {hi:g}] m ({proto.path.name}): the robot "
                        "could not be sent there")
        return self

    @model_validator(mode="after")
    def _feedback_faster_than_its_timeout(self) -> RigConfig:
        # a report period at the timeout would park the rig between two reports
        if not self.can.feedback_timeout_s > 2 * self.robot.feedback_period_s:
            raise ValueError(
                f"can.feedback_timeout_s ({self.can.feedback_timeout_s}) must exceed two "
                f"robot.feedback_period_s ({self.robot.feedback_period_s}): the rig would "
                "count the robot's feedback lost between its reports")
        return self

    @model_validator(mode="after")
    def _stroke_inside_workspace(self) -> RigConfig:
        # the hit stroke is the robot's own pre-programmed +Y move from the impact plane
        # (the park depth): no setpoint limiter sees it, so it must fit the workspace here
        y_end = self.workspace.park_xyz_m[1] + self.robot.stroke_depth_m
        if y_end > self.workspace.y_max_m + 1e-9:
            raise ValueError(
                f"robot.stroke_depth_m ({self.robot.stroke_depth_m}) from the park depth "
                f"y = {self.workspace.park_xyz_m[1]} reaches y = {y_end:.3f} m, beyond "
                f"workspace.y_max_m ({self.workspace.y_max_m})")
        return self


def format_validation_error(err: ValidationError, source: str = "") -> str:
    """One line per problem: ``source: dotted.key: reason``."""
    lines = []
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"]) or "<root>"
        prefix = f"{source}: " if source else ""
        lines.append(f"{prefix}{key}: {e['msg']}")
    return "; ".join(lines)


def parse_config(data: dict, source: str = "<config>") -> RigConfig:
    """Validate a parsed mapping (a TOML file's) with the strict types of PUT /api/config:
    "50" is not a number and 0 / 1 are not booleans, but arrays are tuples (the mapping is
    validated as JSON); raise ConfigError naming the key and reason."""
    try:
        raw = json.dumps(data, allow_nan=True)
    except (TypeError, ValueError) as err:  # a TOML date/time: no setting takes one
        raise ConfigError(f"{source}: unsupported value: {err}") from None
    try:
        return RigConfig.model_validate_json(raw, strict=True)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source)) from None


def load_config(path: str | Path | None = None) -> RigConfig:
    """Load and validate a TOML rig file (default: ``configs/rig.toml``)."""
    p = Path(path) if path is not None else DEFAULT_CONFIG
    if p.is_dir():
        raise ConfigError(f"{p}: is a directory, not a config file")
    if not p.exists():
        raise ConfigError(f"{p}: no such config file")
    if not p.is_file():
        raise ConfigError(f"{p}: not a regular file (a device or a pipe), not a config file")
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(f"{p.name}: not UTF-8 text: {err}") from None
    except OSError as err:
        raise ConfigError(f"{p}: cannot be read: {err.strerror or err}") from None
    if text.startswith("\ufeff"):
        text = text[1:]  # a UTF-8 byte-order mark (some Windows editors write one)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p.name}: not valid TOML: {err}") from None
    except ValueError as err:  # an integer of more than 4300 digits (int()'s own limit)
        raise ConfigError(f"{p.name}: not valid TOML: {err}") from None
    except RecursionError:
        raise ConfigError(f"{p.name}: not valid TOML: nested too deeply") from None
    if not data:
        raise ConfigError(f"{p.name}: no settings in the file (an empty or truncated "
                          f"config; start from configs/rig.toml)")
    return parse_config(data, p.name)
