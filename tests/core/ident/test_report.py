"""The identification report's proposals: what it suggests to the operator, and what not."""

from __future__ import annotations

import pytest


def test_a_delay_the_delay_procedure_refuses_is_withheld_not_proposed():
    """A phase slope through noise reads anything (an unwrapping turn once gave -76 ms in a
    25 s real-time run): the report proposes the camera-robot delay only when the delay
    procedure accepts it, and says why not otherwise; the robot model is still proposed."""
    from core.config import load_config
    from core.ident.report import AxisResult, proposals, withheld

    def axis(name, delay_s, rms_deg=1.0):
        return AxisResult(axis=name, responses={}, numbers={
            "camera_robot_delay_s": delay_s,
            "camera_robot_delay_fit": {"rms_deg": rms_deg, "band_hz": [0.1, 3.0]},
            "H_robot": {"wn_hz": 1.5, "zeta": 0.5, "delay_s": 0.035}})

    cfg = load_config()
    good = [axis("x", 0.141), axis("z", 0.143)]
    assert proposals(good, cfg)["predictor.camera_robot_delay_s"] == pytest.approx(0.142)
    assert withheld(good) == {}
    for bad in ([axis("x", -0.076)], [axis("x", 0.141), axis("z", 0.19)],
                [axis("x", 0.141, rms_deg=60.0)]):
        p = proposals(bad, cfg)
        assert "predictor.camera_robot_delay_s" not in p
        assert "predictor.camera_robot_delay_intervals" not in p
        assert "robot_model.plant_wn_hz" in p
        assert "the delay procedure refuses it" in withheld(bad)["predictor.camera_robot_delay_s"]
    assert "outside" in withheld([axis("x", -0.076)])["predictor.camera_robot_delay_s"]


def test_the_summary_names_a_withheld_proposal():
    from core.ident.report import summary_text

    rep = {"experiment": {"samples": 1250, "rate_hz": 50.0, "duration_s": 25.0, "p_gain": 0.3,
                          "dropouts": 0, "outliers": 0, "clamped": 0, "fit_band_hz": [0.1, 3.0]},
           "withheld": {"predictor.camera_robot_delay_s": "the delay procedure refuses it: x"},
           "axes": {}, "model": {}}
    assert "WARNING: predictor.camera_robot_delay_s not proposed: the delay procedure " \
        "refuses it: x" in summary_text(rep)
