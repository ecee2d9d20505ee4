"""The table's restitution and friction as the session learns them from observed rebounds.

Each rebound the EKF watches gives an observed restitution e_i = -v_z' / v_z (and, when the
contact slipped throughout, a friction mu_i = |dv_t| / ((1 + e_i) |v_z|)); the estimate is
the running mean with the literature prior counted w0 times, kept inside the literature
bounds:

    e_hat = clamp((w0 e_prior + sum_i e_i) / (w0 + n), e_min, e_max)     (the same for mu)

over the newest ``window`` rebounds (the prior: ``table_priors``, the calibrated table
bounce where one is stored, else the literature's). The observations belong to the table
and the ball, not to one flight or one predictor: one ``BounceLearning`` lives as long as
the loop (it survives a new ball, a mode switch and a config apply) and is shared by every
EKF the loop builds. The priors and bounds are read at each estimate, so a config apply
that changes them re-weighs the same observations.

``summary()`` is what the table-bounce calibration (``core.calib.table_bounce``) stores:
the observations' medians and their standard errors, se = 1.2533 * 1.4826 MAD / sqrt(n)
(a median's, for normal scatter), without the prior.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass, field

from core.config import EkfConfig, RigConfig

DEFAULT_WINDOW = 200  # rebounds: a booth hour at one ball every ~20 s


def table_priors(cfg: RigConfig) -> EkfConfig:
    """``predictor.ekf`` with the calibrated table bounce (``calibration.table_bounce``, kept
    inside the EKF's bounds) as its restitution and friction priors; as it is without one."""
    ecfg = cfg.predictor.ekf
    if cfg.calibration.table_bounce is None:
        return ecfg
    e, mu = cfg.calibration.table_bounce
    return ecfg.model_copy(update={
        "restitution_prior": min(max(e, ecfg.restitution_min), ecfg.restitution_max),
        "friction_prior": min(max(mu, ecfg.friction_min), ecfg.friction_max)})


@dataclass(frozen=True)
class ReboundSummary:
    """The session's observed rebounds without the prior: counts, medians and the medians'
    standard errors (None with fewer than two observations)."""

    rebounds: int
    restitution_median: float | None
    restitution_se: float | None
    slipping: int  # rebounds whose contact slipped throughout: the friction's
    friction_median: float | None
    friction_se: float | None


@dataclass
class BounceLearning:
    """Observed rebounds of this session (newest ``window``) and the estimate from them."""

    window: int = DEFAULT_WINDOW
    e_obs: deque[float] = field(default_factory=deque)
    mu_obs: deque[float] = field(default_factory=deque)

    def __post_init__(self) -> None:
        if self.window < 1:
            raise ValueError(f"BounceLearning: window must be >= 1 rebound, got {self.window}")
        self.e_obs = deque(self.e_obs, maxlen=self.window)
        self.mu_obs = deque(self.mu_obs, maxlen=self.window)

    @property
    def n_rebounds(self) -> int:
        return len(self.e_obs)

    def add(self, e_observed: float, mu_observed: float | None) -> None:
        """One observed rebound (``mu_observed`` None: the contact did not slip throughout,
        so it says nothing about the friction)."""
        self.e_obs.append(float(e_observed))
        if mu_observed is not None:
            self.mu_obs.append(float(mu_observed))

    def estimate(self, ecfg: EkfConfig) -> tuple[float, float]:
        """(e_hat, mu_hat) from the prior, the observations and the bounds of ``ecfg``."""
        if not ecfg.learn_bounce:
            return ecfg.restitution_prior, ecfg.friction_prior
        return (_mean(ecfg.restitution_prior, ecfg.bounce_prior_weight, self.e_obs,
                      ecfg.restitution_min, ecfg.restitution_max),
                _mean(ecfg.friction_prior, ecfg.bounce_prior_weight, self.mu_obs,
                      ecfg.friction_min, ecfg.friction_max))

    def summary(self) -> ReboundSummary:
        """The observations' medians and standard errors (module docstring)."""
        return ReboundSummary(len(self.e_obs), *_median_se(self.e_obs),
                              len(self.mu_obs), *_median_se(self.mu_obs))


def _median_se(obs: deque[float]) -> tuple[float | None, float | None]:
    """(median, 1.2533 * 1.4826 MAD / sqrt(n)); Nones without observations, se None with one."""
    if not obs:
        return None, None
    med = statistics.median(obs)
    if len(obs) < 2:
        return med, None
    mad = statistics.median(abs(x - med) for x in obs)
    return med, 1.2533 * 1.4826 * mad / math.sqrt(len(obs))


def _mean(prior: float, w0: float, obs: deque[float], lo: float, hi: float) -> float:
    """clamp((w0 prior + sum obs) / (w0 + n), lo, hi); the prior itself when n = 0."""
    if not obs:
        return prior
    return min(max((w0 * prior + sum(obs)) / (w0 + len(obs)), lo), hi)
