"""Frame and unit conventions, and the small value types passed between modules.

Units: SI everywhere (m, s, rad); pixels only in image space.

Robot frame (SPEC section 2)
    origin = paddle centre at home; X to the right seen from the robot, Y forward along the
    table toward the opponent, Z up. The impact plane is Y = 0: the ball is intercepted where
    its centre crosses Y = 0 moving toward -Y.

Camera frame
    axes parallel to the robot frame (X right, Y along the nominal optical axis, Z up), origin
    at the lens centre, which sits at paddle centre + ``lens_offset_m`` (nominally
    (0, 0, 0.12) m). ``xyz_camera`` values are positions of the ball relative to the lens.

Image frame (our convention, the upright image OpenCV delivers)
    pixel column ``col`` and row ``row`` (row 0 at the top). Centred coordinates
    ``u = col - u0``, ``v = row - v0`` about the optical-axis pixel (u0, v0): **u grows to the
    right, v grows downward**. A point at camera-frame (X, Y, Z) projects to
    ``u = lambda_p * X / Y``, ``v = -lambda_p * Z / Y``. The seed measures u, v on the inverted
    CCD behind the lens, so its eq. 8 reads X = -u...; in ours X = +u * sqrt(pi) r / sqrt(m00)
    and Z = -v * sqrt(pi) r / sqrt(m00) (see ``core.pose.monocular``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

GRAVITY_MPS2 = 9.81


def vec3(x: float, y: float, z: float) -> np.ndarray:
    """A float64 3-vector."""
    return np.array([x, y, z], dtype=np.float64)


@dataclass(frozen=True, slots=True)
class Frame:
    """One camera image.

    image: HxWx3 uint8 BGR. t_capture_s: when the exposure happened (camera clock, s).
    t_delivered_s: when the image reached the software (>= t_capture_s). seq: frame counter.
    """

    image: np.ndarray
    t_capture_s: float
    seq: int
    t_delivered_s: float | None = None


@dataclass(frozen=True, slots=True)
class BallFeatures:
    """Features of one pixel set (seed eqs. 1-4), pixel units, image frame (col, row)."""

    m00: float
    col_c: float
    row_c: float
    w_bb_px: float
    h_bb_px: float


@dataclass(frozen=True, slots=True)
class BallMeasurement:
    """A ball position estimated from one image, relative to the lens, camera frame (m).
    quality: the share of the ball's disc in view (a border-cut ball); sigma_scale: the
    measurement path's depth-error multiplier (``predictor.meas_sigma_scale_*``). The noise
    model's sigma_Y is multiplied by sigma_scale / quality."""

    t_capture_s: float
    xyz_camera: np.ndarray
    quality: float = 1.0
    seq: int = -1
    sigma_scale: float = 1.0


@dataclass(frozen=True, slots=True)
class BallObservation:
    """A ball position in the robot frame (camera measurement + lens position at capture)."""

    t_capture_s: float
    xyz_robot: np.ndarray
    sigma_m: float = 0.05


class RobotStatus(StrEnum):
    OK = "ok"
    PARKED = "parked"
    FAULT = "fault"
    ESTOP = "estop"


@dataclass(frozen=True, slots=True)
class RobotState:
    """What the robot reports: paddle centre position in the robot frame at ``t_s``."""

    t_s: float
    xyz_robot: np.ndarray
    status: RobotStatus = RobotStatus.OK
    fault_code: int = 0
    stroke_active: bool = False


@dataclass(frozen=True, slots=True)
class Setpoint:
    """A paddle-centre position setpoint in the robot frame (m), issued at ``t_s``."""

    x_m: float
    y_m: float
    z_m: float
    t_s: float = 0.0

    def as_array(self) -> np.ndarray:
        return vec3(self.x_m, self.y_m, self.z_m)


@dataclass(frozen=True, slots=True)
class HitCommand:
    """Start the pre-programmed stroke at ``t_start_s`` (robot clock)."""

    t_start_s: float


@dataclass(frozen=True, slots=True)
class Impact:
    """A predicted crossing of the impact plane Y = 0 (robot frame, s, m).

    covariance: 2x2 covariance of (x, z) at impact, m^2, or None when unknown.
    bounces: predicted bounce points (t, x, y, z) before the impact.
    """

    x_m: float
    z_m: float
    t_s: float
    covariance: np.ndarray | None = None
    bounces: tuple[tuple[float, float, float, float], ...] = field(default_factory=tuple)
