"""The predictor interface and the update cycle shared by the three predictors.

A predictor takes ball observations in the robot frame (``core.predict.measurements``) one at a
time and returns the predicted crossing of the impact plane Y = 0 (``core.frames.Impact``).

Update cycle (``Predictor.update``):
    1. a non-finite observation raises ValueError and changes nothing; an observation not
       newer than the last one is ignored (returns the previous impact);
    2. after ``predictor.new_ball_gap_s`` without an accepted observation the filter starts
       over (a new ball) -- unless the predictor resumes (``resume_gap_s() > 0``, the EKF):
       then an observation within ``resume_gap_s()`` of the last accepted one that passes
       the innovation gate against the filter's own prediction continues the same ball (a
       lob above the camera's view, a ball hidden for a while). ``reset()`` (the loop's new
       ball) keeps the filter as such a candidate too;
    3. outlier rejection: each predictor proposes one or more predicted measurements z_hat
       with innovation covariance S (hypotheses, e.g. "bounced" / "not bounced"); the best
       is tested by the innovation gate (``core.predict.outliers``); a rejected observation
       does not update the filter, and ``max_consecutive_rejections`` in a row re-initialise
       it from the latest observation;
    4. the accepted observation updates the filter and the impact is predicted again, once
       ``predictor.min_measurements`` observations of this ball have been accepted.

Table height for the ball centre: Z_table = calibration.table_z_m + ball.radius_m (the
calibrated surface plus the ball radius; the ball centre can never be lower).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, replace

import numpy as np

from core.config import RigConfig
from core.frames import BallObservation, Impact
from core.predict.outliers import InnovationGate, mahalanobis2


def z_table_centre_m(cfg: RigConfig) -> float:
    """Lowest ball-centre height: Z_table = calibrated table surface + ball radius."""
    return float(cfg.calibration.table_z_m + cfg.ball.radius_m)


@dataclass
class Hypothesis:
    """A predicted measurement: z_hat (3,), innovation covariance S (3x3), a tag the
    predictor uses to remember how it was obtained."""

    z_hat: np.ndarray
    s: np.ndarray
    tag: object = None


class Predictor(ABC):
    """Common state and the gated update cycle; subclasses implement the filter."""

    name: str = "base"

    def __init__(self, cfg: RigConfig) -> None:
        self.cfg = cfg
        self.z_table_m = z_table_centre_m(cfg)
        p = cfg.predictor
        self.gate = InnovationGate(p.gate_sigma, p.max_consecutive_rejections, p.gate_enabled)
        self.n_updates = 0
        self.n_reinit = 0
        self._impact: Impact | None = None
        self._t_seen: float | None = None
        self._t_accepted: float | None = None
        self._resume_from: float | None = None
        self._start_over()

    # ------------------------------------------------------------------ public API
    @property
    def rejected(self) -> int:
        """Observations rejected as outliers since the last reset()."""
        return self.gate.rejected

    @property
    def impact(self) -> Impact | None:
        return self._impact

    def reset(self) -> None:
        """Forget the ball and the counters. A predictor that resumes (``resume_gap_s()``)
        keeps its filter as a candidate: the next observation continues it only if it comes
        within ``resume_gap_s()`` of the last accepted one and passes the gate against it;
        anything else (an older observation, another ball) starts over."""
        t_acc = self._t_accepted
        self.gate = InnovationGate(self.cfg.predictor.gate_sigma,
                                   self.cfg.predictor.max_consecutive_rejections,
                                   self.cfg.predictor.gate_enabled)
        self.n_updates = 0
        self.n_reinit = 0
        self._impact = None
        self._t_seen = None
        self._t_accepted = None
        self._resume_from = t_acc if (self.resume_gap_s() > 0 and self.gate.enabled) else None
        if self._resume_from is None:
            self._start_over()

    def resume_gap_s(self) -> float:
        """Longest gap after which the same ball may be resumed (0: never; the seed's
        predictors start over after ``predictor.new_ball_gap_s``)."""
        return 0.0

    def _continues(self, obs: BallObservation, xyz: np.ndarray, t_from: float | None) -> bool:
        """Whether ``obs`` continues the ball of the current filter after a gap: recent
        enough, and inside the innovation gate of the filter's own prediction."""
        if t_from is None or not 0.0 < obs.t_capture_s - t_from <= self.resume_gap_s():
            return False
        if not self.gate.enabled:
            return False
        hyps = self._hypotheses(obs)
        if not hyps:
            return False
        d2 = min(mahalanobis2(xyz - h.z_hat, h.s) for h in hyps)
        return bool(d2 <= self.gate.gate_sigma ** 2)

    def update(self, obs: BallObservation) -> Impact | None:
        """Feed one observation; return the current impact prediction (or None)."""
        xyz = np.asarray(obs.xyz_robot, dtype=np.float64).reshape(-1)
        if xyz.size != 3 or not np.all(np.isfinite(xyz)) or not np.isfinite(obs.t_capture_s):
            raise ValueError(f"{self.name}: observation must be a finite 3-vector with a finite "
                             f"time, got t={obs.t_capture_s} xyz={obs.xyz_robot}")
        if not (np.isfinite(obs.sigma_m) and obs.sigma_m > 0):
            raise ValueError(f"{self.name}: observation sigma_m must be > 0, got {obs.sigma_m}")
        t = float(obs.t_capture_s)
        if self._t_seen is not None and t <= self._t_seen:
            return self._impact
        self._t_seen = t
        if not isinstance(obs.xyz_robot, np.ndarray) or obs.xyz_robot.dtype != np.float64:
            obs = replace(obs, xyz_robot=xyz)
        if self._resume_from is not None:  # after reset(): the same ball, or a new one?
            t_from, self._resume_from = self._resume_from, None
            if not self._continues(obs, xyz, t_from):
                self._start_over()
        elif self._t_accepted is not None and t - self._t_accepted > \
                self.cfg.predictor.new_ball_gap_s and \
                not self._continues(obs, xyz, self._t_accepted):
            self._start_over()
            self._impact = None
        self.n_updates += 1
        hyps = self._hypotheses(obs)
        tag = None
        if hyps:
            d2 = [mahalanobis2(xyz - h.z_hat, h.s) for h in hyps]
            best = int(np.argmin(d2))
            h = hyps[best]
            decision = self.gate.check(xyz - h.z_hat, h.s)
            if not decision.accept:
                if not decision.reinit:
                    return self._impact
                self.n_reinit += 1
                self._start_over()
                h = Hypothesis(xyz, np.eye(3), None)
            tag = h.tag
        self._ingest(obs, tag)
        self._n_accepted += 1
        self._t_accepted = t
        enough = self._n_accepted >= self.min_measurements()
        self._impact = self._predict_impact() if enough else None
        return self._impact

    def min_measurements(self) -> int:
        """Accepted observations of a ball before the first impact prediction."""
        return self.cfg.predictor.min_measurements

    def _start_over(self) -> None:
        self._n_accepted = 0
        self._restart()

    def predicted_path(self, n: int = 30) -> list[tuple[float, float, float]]:
        """n points of the predicted trajectory from the latest observation time to the
        predicted impact (Y = 0); [] without a prediction."""
        if self._impact is None or self._t_accepted is None or n < 2:
            return []
        ts = np.linspace(self._t_accepted, self._impact.t_s, int(n))
        pts = self._trajectory(ts)
        return [(float(a), float(b), float(c)) for a, b, c in pts]

    # ------------------------------------------------------------------ subclass hooks
    @abstractmethod
    def _restart(self) -> None:
        """Drop the filter state (keep counters)."""

    @abstractmethod
    def _hypotheses(self, obs: BallObservation) -> list[Hypothesis]:
        """Predicted measurements at obs.t_capture_s ([] while not initialised)."""

    @abstractmethod
    def _ingest(self, obs: BallObservation, tag: object) -> None:
        """Update the filter with an accepted observation (tag: the hypothesis used)."""

    @abstractmethod
    def _predict_impact(self) -> Impact | None:
        """Predict the crossing of Y = 0 from the current state."""

    @abstractmethod
    def _trajectory(self, ts: np.ndarray) -> np.ndarray:
        """Predicted ball centre (len(ts), 3) at the times ts (>= latest observation)."""


def make_predictor(mode, cfg: RigConfig, bounce_learning=None) -> Predictor:
    """Predictor for a mode: "kalman" (seed Kalman + discrete predictor), "poly" (seed
    polynomial fit + continuous predictor), "ekf" (drag- and spin-aware EKF; it learns the
    table's bounce into ``bounce_learning``, a ``core.predict.bounce_learning.BounceLearning``
    shared with the predictors built before it, when one is given)."""
    from core.predict.ekf import EkfPredictor
    from core.predict.kalman import KalmanPredictor
    from core.predict.polyfit import PolyPredictor

    key = str(getattr(mode, "value", mode)).lower()
    table = {"kalman": KalmanPredictor, "poly": PolyPredictor, "ekf": EkfPredictor}
    if key not in table:
        raise ValueError(f"make_predictor: no predictor for mode {key!r} "
                         f"(expected one of {sorted(table)})")
    if key == "ekf":
        return EkfPredictor(cfg, learning=bounce_learning)
    return table[key](cfg)
