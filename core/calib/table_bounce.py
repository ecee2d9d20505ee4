"""The table's restitution and friction from the rebounds the EKF watched (the table-bounce
procedure): stored as ``calibration.table_bounce``, they are the EKF's priors from then on
(``core.predict.bounce_learning.table_priors``), so a restarted appliance starts from the
table it learned instead of the literature's.

The value comes from the observations alone, without the prior (``ReboundSummary``, from
``core.predict.ekf``'s in-flight learner: each rebound's e_i = -v_z' / v_z and friction
reading |dv_t| / ((1 + e_i) |v_z|)):

    e = median(e_i),  se_e = 1.2533 * 1.4826 MAD(e_i) / sqrt(n)

accepted with at least ``MIN_REBOUNDS`` rebounds, se_e <= ``MAX_SE_RESTITUTION`` (the
quality) and e inside the EKF's bounds (``predictor.ekf.restitution_min .. _max``). The
friction is the readings' slip/roll mixture's mu (``core.predict.bounce_learning.
fit_friction``: the contacts that slipped throughout read mu, those that ended rolling
less), taken from ``MIN_SLIPPING`` slipping contacts with a standard error
(sigma / sqrt(n_slipping)) up to ``MAX_SE_FRICTION`` inside ``friction_min .. _max``; with
fewer (or a wider scatter) it stays at the prior the EKF uses now, and the result says so.
"""

from __future__ import annotations

from core.calib.result import CalibrationError, CalibrationResult, judge
from core.config import EkfConfig
from core.predict.bounce_learning import ReboundSummary

PARAMETER = "table_bounce"
MIN_REBOUNDS = 6
MIN_SLIPPING = 4
MAX_SE_RESTITUTION = 0.02
MAX_SE_FRICTION = 0.04


def table_bounce_from_rebounds(obs: ReboundSummary, priors: EkfConfig) -> CalibrationResult:
    """(restitution, friction) from a session's rebounds (module docstring); ``priors``: the
    EKF's configuration in force (``table_priors``: bounds and the friction kept without
    enough slipping contacts). Too few rebounds raise ``CalibrationError``."""
    if obs.rebounds < MIN_REBOUNDS or obs.restitution_median is None:
        raise CalibrationError(
            f"only {obs.rebounds} rebound(s) watched this session, {MIN_REBOUNDS} needed: "
            "play balls in ekf mode (about one shot in ten bounces in the camera's view)")
    e, se_e = obs.restitution_median, obs.restitution_se
    lo, hi = priors.restitution_min, priors.restitution_max
    if not lo <= e <= hi:
        raise CalibrationError(f"restitution {e:.3f} from {obs.rebounds} rebounds is outside "
                               f"the EKF's bounds [{lo:g}, {hi:g}] (predictor.ekf)")
    mu, mu_note, measured = _friction(obs, priors)
    return judge(PARAMETER, (e, mu), se_e, quality_unit="standard error of e",
                 max_quality=MAX_SE_RESTITUTION,
                 summary=f"e {e:.3f} from {obs.rebounds} rebounds; {mu_note}",
                 details={"rebounds": obs.rebounds, "restitution_se": se_e,
                          "slipping": obs.slipping, "friction_se": obs.friction_se,
                          "friction_measured": measured})


def _friction(obs: ReboundSummary, priors: EkfConfig) -> tuple[float, str, bool]:
    """(mu, what it is, measured): the slipping contacts' friction, or the prior in force
    and why."""
    mu, se = obs.friction, obs.friction_se
    if obs.slipping < MIN_SLIPPING or mu is None or se is None:
        why = f"{obs.slipping} slipping contact(s), {MIN_SLIPPING} needed"
    elif se > MAX_SE_FRICTION:
        why = f"standard error {se:.3f} > {MAX_SE_FRICTION:g}"
    elif not priors.friction_min <= mu <= priors.friction_max:
        why = (f"{mu:.3f} is outside the EKF's bounds [{priors.friction_min:g}, "
               f"{priors.friction_max:g}]")
    else:
        return mu, f"mu {mu:.3f} from {obs.slipping} slipping contacts", True
    return (priors.friction_prior,
            f"mu kept at {priors.friction_prior:.3f} (the prior in force): {why}", False)
