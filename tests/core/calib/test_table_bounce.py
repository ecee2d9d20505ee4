"""The table-bounce calibration: the session's rebounds judged into (restitution, friction)."""

from __future__ import annotations

import pytest

from core.calib.result import CalibrationError
from core.calib.table_bounce import (
    MAX_SE_FRICTION,
    MAX_SE_RESTITUTION,
    MIN_REBOUNDS,
    MIN_SLIPPING,
    table_bounce_from_rebounds,
)
from core.config import EkfConfig
from core.predict.bounce_learning import ReboundSummary

PRIORS = EkfConfig()  # restitution 0.80..0.95, friction 0.05..0.40, priors 0.90 / 0.20


def _obs(n=10, e=0.86, se_e=0.006, slipping=8, mu=0.25, se_mu=0.01) -> ReboundSummary:
    return ReboundSummary(n, e, se_e, slipping, mu, se_mu)


def test_enough_rebounds_give_both_medians():
    res = table_bounce_from_rebounds(_obs(), PRIORS)
    assert res.accepted and res.parameter == "table_bounce"
    assert res.value == (0.86, 0.25) and res.quality == 0.006
    assert res.details["friction_measured"] and "from 8 slipping contacts" in res.reason


def test_too_few_rebounds_are_refused_by_count():
    with pytest.raises(CalibrationError, match=f"only 5 rebound.*{MIN_REBOUNDS} needed"):
        table_bounce_from_rebounds(_obs(n=MIN_REBOUNDS - 1), PRIORS)


def test_a_scattered_restitution_is_refused_by_its_standard_error():
    res = table_bounce_from_rebounds(_obs(se_e=MAX_SE_RESTITUTION * 1.5), PRIORS)
    assert not res.accepted and "poor quality" in res.reason


def test_a_restitution_outside_the_ekfs_bounds_is_refused():
    with pytest.raises(CalibrationError, match=r"0\.700 .* outside the EKF's bounds"):
        table_bounce_from_rebounds(_obs(e=0.70), PRIORS)


@pytest.mark.parametrize("change, why", [
    ({"slipping": MIN_SLIPPING - 1}, "3 slipping contact(s), 4 needed"),
    ({"se_mu": MAX_SE_FRICTION * 2}, "standard error 0.080"),
    ({"mu": 0.6}, "outside the EKF's bounds"),
])
def test_without_a_usable_friction_it_stays_at_the_prior_in_force(change, why):
    res = table_bounce_from_rebounds(_obs(**change), PRIORS)
    assert res.accepted and res.value == (0.86, PRIORS.friction_prior)
    assert why in res.reason and not res.details["friction_measured"]
    calibrated = PRIORS.model_copy(update={"friction_prior": 0.27})  # an earlier calibration
    assert table_bounce_from_rebounds(_obs(**change), calibrated).value == (0.86, 0.27)
