"""Camera-vs-robot delay from tracks recorded while the robot moves (truth: the camera's
delivery latency) and from identification."""

import numpy as np
import pytest

from core.calib.delay import TrackRecord, delay_from_identification, delay_from_tracks
from core.sim.launcher import Launcher

LAT = 0.135


def robot_at(t):
    # the robot sways while the balls come (feedback = actual position here)
    return np.array([0.15 * np.sin(2 * np.pi * 1.3 * t), 0.0,
                     0.2 + 0.1 * np.sin(2 * np.pi * 0.9 * t + 1.0)])


@pytest.fixture(scope="module")
def records():
    from core.config import load_config

    cfg = load_config()
    rng = np.random.default_rng(2)
    off = np.array(cfg.camera.lens_offset_m)
    recs = []
    t_start = 0.0
    for tr in Launcher(cfg, seed=7).tracks(6):
        keep = tr.xyz_m[:, 1] > 0.3
        t_cap = tr.t_s[keep][::4] + t_start  # 50 Hz frames
        ball = tr.xyz_m[keep][::4]
        # only before the bounce: the procedure fits one flight
        dz = np.diff(ball[:, 2])
        kinks = np.flatnonzero((dz[:-1] < 0) & (dz[1:] > 0))
        if kinks.size:
            t_cap, ball = t_cap[:kinks[0] + 1], ball[:kinks[0] + 1]
        if len(t_cap) < 6:
            continue
        m = ball - np.array([robot_at(t) for t in t_cap]) - off
        m += rng.normal(0, 0.002, m.shape)
        recs.append(TrackRecord(t_s=t_cap + LAT, xyz_camera=m))
        t_start += 3.0
    return cfg, recs


def test_delay_from_tracks_within_10_ms(records):
    cfg, recs = records
    res = delay_from_tracks(recs, robot_at, lens_offset_m=cfg.camera.lens_offset_m)
    assert res.accepted, res.reason
    assert res.value == pytest.approx(LAT, abs=0.010)


def test_still_robot_refused(records):
    cfg, recs = records
    res = delay_from_tracks(recs, lambda t: np.array([0.0, 0.0, 0.2]),
                            lens_offset_m=cfg.camera.lens_offset_m)
    assert not res.accepted and "not observable" in res.reason


def test_from_identification():
    r = delay_from_identification(0.170, 0.035)
    assert r.accepted and r.value == pytest.approx(0.135)
    bad = delay_from_identification(0.030, 0.035)
    assert not bad.accepted and "implausible" in bad.reason


def _sweep_reports(t0=0.0, t1=12.0, period=0.014, moving=True):
    t = np.arange(t0, t1, period)
    a = 1.0 if moving else 0.0
    xyz = np.stack([a * 0.3 * np.sin(2 * np.pi * 0.6 * t), np.zeros_like(t),
                    0.2 + a * 0.15 * np.sin(2 * np.pi * 0.83 * t)], axis=1)
    return np.column_stack([t, xyz])


def _fixes_for(cfg, reports, delay_s, noise_m=0.0, seed=0):
    """The lens where the product's own model puts it for ``delay_s``: the markers' fixes
    of a camera whose true delay is ``delay_s``, 50 Hz."""
    from core.predict.measurements import RobotHistory, lens_at

    hist = RobotHistory(maxlen_s=100.0)
    for r in reports:
        hist.add(float(r[0]), r[1:])
    rng = np.random.default_rng(seed)
    out = []
    for t in np.arange(reports[0, 0] + 0.5, reports[-1, 0], 0.02):
        lens = lens_at(t - delay_s, hist, cfg)
        out.append([t, *(lens + rng.normal(0.0, noise_m, 3))])
    return np.array(out)


def test_the_markers_delay_is_recovered_whatever_the_product_believes(rig):
    from core.calib.delay import delay_from_markers

    rep = _sweep_reports()
    fixes = _fixes_for(rig, rep, 0.153, noise_m=0.001)
    rig.predictor.camera_robot_delay_s = 0.05  # not used: the scan finds it
    res = delay_from_markers(fixes, rep, rig)
    assert res.accepted, res.reason
    assert res.value == pytest.approx(0.153, abs=0.002)
    assert res.quality < 0.003 and res.details["n_fixes"] == 400


def test_the_markers_delay_of_a_still_robot_is_not_observable(rig):
    from core.calib.delay import delay_from_markers

    rep = _sweep_reports(moving=False)
    res = delay_from_markers(_fixes_for(rig, rep, 0.14, noise_m=0.001), rep, rig)
    assert not res.accepted and "not observable" in res.reason


def test_bad_sweep_data_is_refused_with_the_reason(rig):
    from core.calib.delay import delay_from_markers
    from core.calib.result import CalibrationError

    rep = _sweep_reports()
    fixes = _fixes_for(rig, rep, 0.14)
    with pytest.raises(CalibrationError, match="only 5 image"):
        delay_from_markers(fixes[:5], rep, rig)
    with pytest.raises(CalibrationError, match="only 3 robot report"):
        delay_from_markers(fixes, rep[:3], rig)
    bad = fixes.copy()
    bad[7, 2] = np.nan
    with pytest.raises(CalibrationError, match="not finite"):
        delay_from_markers(bad, rep, rig)
