"""The table's restitution and friction as the session learns them from observed rebounds.

Each rebound the EKF watches gives an observed restitution e_i = -v_z' / v_z and a friction
reading x_i = |dv_t| / ((1 + e_i) |v_z|). The restitution's estimate is the running mean
with the literature prior counted w0 times, kept inside the literature bounds:

    e_hat = clamp((w0 e_prior + sum_i e_i) / (w0 + n), e_min, e_max)

The friction readings are not all the friction: a contact that slipped throughout reads
x_i = mu (Coulomb: |dv_t| = mu J_n), one that ended rolling reads x_i = 2/5 |v_c| / J_n < mu
(``core.predict.bounce``). Which one it was depends on the spin before the bounce, which the
EKF hardly knows (its lift state's uncertainty is 1-2 m/s at the contact point, the size of
v_c itself), so the readings are fitted as a mixture instead (``fit_friction``): the
slipping ones normal about mu, the rolling ones anywhere below it (uniform over [0, mu],
blurred by the same scatter):

    p(x) = pi N(x; mu, sigma^2) + (1 - pi) [Phi((mu - x) / sigma) - Phi(-x / sigma)] / mu

by maximum likelihood. Its mu and the slipping contacts' effective count
n_s = sum_i P(slipping | x_i) take the mean's place:

    mu_hat = clamp((w0 mu_prior + n_s mu) / (w0 + n_s), mu_min, mu_max)

On exact observations of 150 launcher shots (rebounds seen everywhere, the EKF's own spin
test then in force) a third of the contacts the spin test passed had ended rolling; they
read 0.00-0.17 and pulled the readings' mean to 0.19 and their median to 0.251 for a table
of 0.25; the mixture reads 0.258 (the slipping contacts' own readings are 0.245-0.27).

Everything is over the newest ``window`` rebounds (the prior: ``table_priors``, the
calibrated table bounce where one is stored, else the literature's). The observations
belong to the table and the ball, not to one flight or one predictor: one
``BounceLearning`` lives as long as the loop (it survives a new ball, a mode switch and a
config apply) and is shared by every EKF the loop builds. The priors and bounds are read
at each estimate, so a config apply that changes them re-weighs the same observations.

``summary()`` is what the table-bounce calibration (``core.calib.table_bounce``) stores,
without the prior: the restitutions' median and its standard error, se = 1.2533 * 1.4826 MAD
/ sqrt(n) (a median's, for normal scatter); the mixture's mu, se = sigma / sqrt(n_s), and
n_s rounded as the slipping contacts.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.special import ndtr

from core.config import EkfConfig, RigConfig

DEFAULT_WINDOW = 200  # rebounds: a booth hour at one ball every ~20 s
#: The friction mixture's mu grid (``fit_friction``), refined ten times finer about its best.
FRICTION_MU_STEP = 0.005
#: The slipping readings' scatter is not fitted below this (an exact rebound's still varies).
FRICTION_SIGMA_FLOOR = 0.005
#: EM iterations per candidate mu at most.
FRICTION_EM_ITERATIONS = 40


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
    slipping: int  # rebounds whose contact slipped throughout (the mixture's n_s, rounded)
    friction: float | None  # the slipping contacts' mu (``fit_friction``)
    friction_se: float | None


@dataclass(frozen=True)
class FrictionFit:
    """The friction readings' mixture (module docstring): mu and sigma of the slipping
    contacts' readings, their share pi and effective count n_s."""

    mu: float
    sigma: float
    slip_share: float
    slipping: float

    @property
    def se(self) -> float:
        """Standard error of mu: sigma / sqrt(n_s)."""
        return self.sigma / math.sqrt(max(self.slipping, 1.0))


def _log_parts(x: np.ndarray, mu: np.ndarray, sigma: np.ndarray, share: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """(log pi N(x; mu, sigma^2), log (1 - pi) g(x)) per candidate row and reading."""
    log_n = -0.5 * ((x - mu) / sigma) ** 2 - np.log(sigma) - 0.5 * math.log(2 * math.pi)
    g = (ndtr((mu - x) / sigma) - ndtr(-x / sigma)) / mu
    return np.log(share) + log_n, np.log1p(-share) + np.log(np.maximum(g, 1e-300))


def _mixture_em(x: np.ndarray, mus: np.ndarray) -> tuple[np.ndarray, ...]:
    """For each candidate mu (rows), EM over (pi, sigma) of the mixture with mu held:
    E: r_i = pi N_i / (pi N_i + (1 - pi) g_i); M: pi = mean r, sigma^2 = sum r (x - mu)^2 /
    sum r (at least ``FRICTION_SIGMA_FLOOR``). Returns (log-likelihood, pi, sigma, sum r)
    per row."""
    mu = mus[:, None]
    sigma = np.maximum(np.sqrt(np.mean((x - mu) ** 2, axis=1, keepdims=True)),
                       FRICTION_SIGMA_FLOOR)
    share = np.full_like(mu, 0.8)
    for _ in range(FRICTION_EM_ITERATIONS):
        a, b = _log_parts(x, mu, sigma, share)
        r = np.exp(a - np.logaddexp(a, b))
        n_s = np.maximum(r.sum(axis=1, keepdims=True), 1e-12)
        share_new = np.clip(n_s / x.size, 1e-6, 1.0 - 1e-9)
        sigma_new = np.maximum(np.sqrt((r * (x - mu) ** 2).sum(axis=1, keepdims=True) / n_s),
                               FRICTION_SIGMA_FLOOR)
        done = np.all(np.abs(share_new - share) < 1e-9) and \
            np.all(np.abs(sigma_new - sigma) < 1e-9)
        share, sigma = share_new, sigma_new
        if done:
            break
    a, b = _log_parts(x, mu, sigma, share)
    ll = np.logaddexp(a, b)
    return ll.sum(axis=1), share[:, 0], sigma[:, 0], np.exp(a - ll).sum(axis=1)


def fit_friction(readings) -> FrictionFit | None:
    """The friction readings' mixture (module docstring) by maximum likelihood:

        p(x) = pi N(x; mu, sigma^2) + (1 - pi) g(x),
        g(x) = [Phi((mu - x) / sigma) - Phi(-x / sigma)] / mu

    (g: uniform over [0, mu], blurred by the same scatter: a rolling contact reads less than
    mu, which is what tells the slipping cluster, the highest, from a chance cluster of
    rolling ones). The likelihood is profiled over mu: for each mu on a grid from the
    readings' lower quartile to their highest (``FRICTION_MU_STEP``, then one ten times
    finer about the best), EM fits pi and sigma (``_mixture_em``); the best mu wins. Costs
    ~2 ms for 20 readings, ~15 ms for the full window of 200, once per rebound (cached by
    ``BounceLearning.friction_fit``). None without readings."""
    x = np.asarray(list(readings), dtype=np.float64)
    if x.size == 0:
        return None
    # the slipping readings are the highest, so mu lies above their lower quartile
    lo = max(float(np.quantile(x, 0.25)), FRICTION_MU_STEP)
    hi = max(float(x.max()), lo)
    mus = np.arange(lo, hi + FRICTION_MU_STEP, FRICTION_MU_STEP)
    ll, *_ = _mixture_em(x, mus)
    best = float(mus[int(np.argmax(ll))])
    fine = np.linspace(max(best - FRICTION_MU_STEP, FRICTION_MU_STEP / 10),
                       best + FRICTION_MU_STEP, 21)
    ll, share, sigma, n_s = _mixture_em(x, fine)
    k = int(np.argmax(ll))
    return FrictionFit(mu=float(fine[k]), sigma=float(sigma[k]), slip_share=float(share[k]),
                       slipping=float(n_s[k]))


@dataclass
class BounceLearning:
    """Observed rebounds of this session (newest ``window``) and the estimate from them."""

    window: int = DEFAULT_WINDOW
    e_obs: deque[float] = field(default_factory=deque)
    mu_obs: deque[float] = field(default_factory=deque)
    _fit: tuple | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.window < 1:
            raise ValueError(f"BounceLearning: window must be >= 1 rebound, got {self.window}")
        self.e_obs = deque(self.e_obs, maxlen=self.window)
        self.mu_obs = deque(self.mu_obs, maxlen=self.window)

    @property
    def n_rebounds(self) -> int:
        return len(self.e_obs)

    def add(self, e_observed: float, mu_observed: float | None) -> None:
        """One observed rebound: its restitution and friction reading |dv_t| / J_n (None:
        none, the rebound says nothing about the friction). A non-finite restitution drops
        the rebound, a non-finite reading the reading: one bad fit must not make every
        later estimate NaN."""
        if not math.isfinite(e_observed):
            return
        self.e_obs.append(float(e_observed))
        if mu_observed is not None and math.isfinite(mu_observed):
            self.mu_obs.append(float(mu_observed))

    def friction_fit(self) -> FrictionFit | None:
        """``fit_friction`` of the readings in the window (kept while they are the same)."""
        key = tuple(self.mu_obs)
        if self._fit is None or self._fit[0] != key:
            self._fit = (key, fit_friction(key))
        return self._fit[1]

    def estimate(self, ecfg: EkfConfig) -> tuple[float, float]:
        """(e_hat, mu_hat) from the prior, the observations and the bounds of ``ecfg``."""
        if not ecfg.learn_bounce:
            return ecfg.restitution_prior, ecfg.friction_prior
        e_hat = _mean(ecfg.restitution_prior, ecfg.bounce_prior_weight, self.e_obs,
                      ecfg.restitution_min, ecfg.restitution_max)
        fit = self.friction_fit()
        if fit is None:
            return e_hat, ecfg.friction_prior
        w0 = ecfg.bounce_prior_weight
        mu = (w0 * ecfg.friction_prior + fit.slipping * fit.mu) / (w0 + fit.slipping)
        return e_hat, min(max(mu, ecfg.friction_min), ecfg.friction_max)

    def summary(self) -> ReboundSummary:
        """The rebounds without the prior: the restitutions' median and its standard error,
        the friction mixture's mu, its standard error (None from one reading) and slipping
        contacts (module docstring)."""
        fit = self.friction_fit()
        if fit is None:
            return ReboundSummary(len(self.e_obs), *_median_se(self.e_obs), 0, None, None)
        return ReboundSummary(len(self.e_obs), *_median_se(self.e_obs),
                              round(fit.slipping), fit.mu,
                              fit.se if len(self.mu_obs) >= 2 else None)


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
