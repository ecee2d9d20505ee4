"""The session's estimate of the table's restitution and friction from observed rebounds."""

from __future__ import annotations

import pytest

from core.config import EkfConfig, load_config
from core.predict.bounce_learning import BounceLearning, ReboundSummary, table_priors


def test_no_rebound_gives_the_literature_priors():
    e = EkfConfig()
    assert BounceLearning().estimate(e) == (e.restitution_prior, e.friction_prior)


def test_the_estimate_is_the_prior_weighted_running_mean():
    e = EkfConfig()  # prior 0.90 / 0.20 counted 3 times
    b = BounceLearning()
    b.add(0.86, 0.26)
    b.add(0.84, None)  # rolled: says nothing about the friction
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


def test_the_summary_is_the_observations_medians_without_the_prior():
    b = BounceLearning()
    assert b.summary() == ReboundSummary(0, None, None, 0, None, None)
    b.add(0.80, 0.30)
    s = b.summary()
    assert (s.rebounds, s.restitution_median, s.restitution_se) == (1, 0.80, None)
    for e, mu in ((0.86, None), (0.90, 0.20), (0.84, 0.26), (0.88, None)):
        b.add(e, mu)
    s = b.summary()
    # e: 0.80 0.84 0.86 0.88 0.90 -> median 0.86, MAD 0.02; mu: 0.20 0.26 0.30 -> 0.26, 0.04
    assert (s.rebounds, s.slipping) == (5, 3)
    assert s.restitution_median == pytest.approx(0.86)
    assert s.restitution_se == pytest.approx(1.2533 * 1.4826 * 0.02 / 5 ** 0.5)
    assert s.friction_median == pytest.approx(0.26)
    assert s.friction_se == pytest.approx(1.2533 * 1.4826 * 0.04 / 3 ** 0.5)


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
