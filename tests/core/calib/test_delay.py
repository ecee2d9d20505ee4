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
