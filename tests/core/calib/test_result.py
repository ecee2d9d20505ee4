import math

from core.calib.result import CalibrationError, CalibrationResult, judge, refuse_on_error


def test_judge_accepts_and_refuses_with_reasons():
    ok = judge("p", 1.0, 0.1, quality_unit="m", max_quality=1.0, bounds=(0, 2))
    assert ok.accepted and ok.reason == "ok"
    assert "implausible" in judge("p", 5.0, 0.1, quality_unit="m", max_quality=1,
                                  bounds=(0, 2)).reason
    assert "poor quality" in judge("p", 1.0, 3.0, quality_unit="m", max_quality=1).reason
    assert "not finite" in judge("p", (1.0, math.nan), 0.0, quality_unit="m",
                                 max_quality=1).reason


def test_refuse_on_error_turns_errors_into_refusals():
    def bad() -> CalibrationResult:
        raise CalibrationError("no checkerboard found")

    r = refuse_on_error("kappa", bad)
    assert not r.accepted and r.reason == "no checkerboard found"
    assert r.as_dict()["parameter"] == "kappa"
    assert "REFUSED" in r.summary()
