"""The session's estimate of the table's restitution and friction from observed rebounds."""

from __future__ import annotations

import pytest

from core.config import EkfConfig, load_config
from core.predict.bounce_learning import (
    FRICTION_SIGMA_FLOOR,
    BounceLearning,
    ReboundSummary,
    fit_friction,
    table_priors,
)


def test_no_rebound_gives_the_literature_priors():
    e = EkfConfig()
    assert BounceLearning().estimate(e) == (e.restitution_prior, e.friction_prior)


def test_the_estimate_is_the_prior_weighted_running_mean():
    e = EkfConfig()  # prior 0.90 / 0.20 counted 3 times
    b = BounceLearning()
    b.add(0.86, 0.26)
    b.add(0.84, None)  # no reading: says nothing about the friction
    e_hat, mu_hat = b.estimate(e)
    assert e_hat == pytest.approx((3 * 0.90 + 0.86 + 0.84) / 5)
    assert mu_hat == pytest.approx((3 * 0.20 + 0.26) / 4)
    assert b.n_rebounds == 2


def test_the_estimate_stays_inside_the_literature_bounds():
    e = EkfConfig()
    b = BounceLearning()
    for _ in range(50):
        b.add(0.55, 0.9)
    assert b.estimate(e) == (e.restitution_min, e.friction_max)


def test_only_the_newest_window_counts():
    e = EkfConfig(bounce_prior_weight=1e-9)
    b = BounceLearning(window=3)
    for v in (0.81, 0.82, 0.86, 0.87, 0.88):
        b.add(v, None)
    assert b.n_rebounds == 3
    assert b.estimate(e)[0] == pytest.approx((0.86 + 0.87 + 0.88) / 3)


def test_learning_off_gives_the_priors_whatever_was_seen():
    b = BounceLearning()
    b.add(0.82, 0.3)
    e = EkfConfig(learn_bounce=False)
    assert b.estimate(e) == (e.restitution_prior, e.friction_prior)


def test_an_empty_window_is_refused():
    with pytest.raises(ValueError, match="window must be >= 1"):
        BounceLearning(window=0)


def test_the_summary_is_the_observations_alone_without_the_prior():
    b = BounceLearning()
    assert b.summary() == ReboundSummary(0, None, None, 0, None, None)
    b.add(0.80, 0.30)
    s = b.summary()
    assert (s.rebounds, s.restitution_median, s.restitution_se) == (1, 0.80, None)
    assert (s.slipping, s.friction, s.friction_se) == (1, pytest.approx(0.30), None)
    for e, mu in ((0.86, None), (0.90, 0.20), (0.84, 0.26), (0.88, None)):
        b.add(e, mu)
    s = b.summary()
    # e: 0.80 0.84 0.86 0.88 0.90 -> median 0.86, MAD 0.02
    assert s.rebounds == 5
    assert s.restitution_median == pytest.approx(0.86)
    assert s.restitution_se == pytest.approx(1.2533 * 1.4826 * 0.02 / 5 ** 0.5)
    fit = fit_friction([0.30, 0.20, 0.26])
    assert (s.friction, s.friction_se, s.slipping) == (fit.mu, fit.se, round(fit.slipping))


# 14 contacts that slipped throughout on a table of mu = 0.25 (readings scattered 0.01) and 7
# that ended rolling, each reading its own rolling limit below mu
SLIPPED = [0.25 + 0.01 * q for q in (-1.5, -1.1, -0.8, -0.6, -0.4, -0.2, -0.05,
                                     0.05, 0.2, 0.4, 0.6, 0.8, 1.1, 1.5)]
ROLLED = [0.02, 0.05, 0.07, 0.11, 0.14, 0.17, 0.2]


def test_contacts_that_ended_rolling_do_not_pull_the_friction_down():
    """A rolling contact reads less than mu (2/5 |v_c| / J_n). The readings' mean is 0.21
    and their median 0.24 here; the mixture gives the slipping cluster's mu and counts
    its contacts."""
    import statistics

    fit = fit_friction(SLIPPED + ROLLED)
    readings = SLIPPED + ROLLED
    assert statistics.mean(readings) < 0.22 and statistics.median(readings) < 0.245
    assert fit.mu == pytest.approx(0.25, abs=0.002)
    assert fit.sigma == pytest.approx(statistics.pstdev(SLIPPED), rel=0.15)
    assert len(SLIPPED) - 1.5 < fit.slipping <= len(SLIPPED)  # the outer ones in part
    assert fit.se == pytest.approx(fit.sigma / fit.slipping ** 0.5)
    b = BounceLearning()
    for mu in ROLLED + SLIPPED:
        b.add(0.88, mu)
    e = EkfConfig()  # the prior 0.20 counted 3 times against the ~14 slipping contacts
    assert b.estimate(e)[1] == pytest.approx((3 * 0.20 + fit.slipping * fit.mu)
                                             / (3 + fit.slipping))
    assert b.summary().slipping == round(fit.slipping)


def test_the_friction_mixture_of_no_reading_is_none_and_of_equal_readings_their_value():
    assert fit_friction([]) is None
    fit = fit_friction([0.27] * 5)
    assert fit.mu == pytest.approx(0.27) and round(fit.slipping) == 5
    assert fit.sigma == FRICTION_SIGMA_FLOOR


def test_a_calibrated_table_bounce_is_the_prior_inside_the_bounds():
    cfg = load_config()
    cfg.calibration.table_bounce = None
    assert table_priors(cfg) is cfg.predictor.ekf  # none stored: the literature's
    cfg.calibration.table_bounce = (0.86, 0.26)
    e = table_priors(cfg)
    assert (e.restitution_prior, e.friction_prior) == (0.86, 0.26)
    assert cfg.predictor.ekf.restitution_prior == 0.90  # the config itself is unchanged
    assert BounceLearning().estimate(e) == (0.86, 0.26)  # before the first rebound
    cfg.calibration.table_bounce = (0.99, 0.01)  # a hand-edited file beyond the bounds
    e = table_priors(cfg)
    assert (e.restitution_prior, e.friction_prior) == (e.restitution_max, e.friction_min)


def test_a_non_finite_rebound_or_reading_is_dropped_not_averaged_in():
    e = EkfConfig()
    b = BounceLearning()
    b.add(0.86, 0.26)
    before = b.estimate(e)
    b.add(float("nan"), 0.25)  # the rebound's fit failed: nothing of it counts
    b.add(0.86, float("inf"))  # its restitution counts, the reading does not
    assert b.n_rebounds == 2 and list(b.mu_obs) == [0.26]
    e_hat, mu_hat = b.estimate(e)
    assert mu_hat == pytest.approx(before[1])
    assert e_hat == pytest.approx((3 * e.restitution_prior + 2 * 0.86) / 5)
