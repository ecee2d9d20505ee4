"""The evaluation: Wilson intervals, tracks through the full chain, oracle, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from core.config import load_config
from core.eval import (
    _Worker,
    evaluate,
    format_summary,
    format_targets,
    oracle_track,
    run_track,
    sessions,
    summarize,
    wilson_interval,
)
from core.io.tracks import Track
from core.predict.bounce_learning import table_priors
from core.sim.launcher import Launcher
from core.telemetry import Mode


def test_the_targets_are_printed_with_their_verdicts():
    s = {"modes": {"ekf": {"vs_oracle": 0.93, "median_pred_error_200ms_m": 0.036,
                           "median_pred_error_200ms_capture_m": 0.029}},
         "speed_x": 8.1}
    t = format_targets(s)
    assert "0.930 x (NOT met / met)" in t[0]
    assert "3.6 cm in loop time (NOT met), 2.9 cm from capture (met)" in t[1]
    assert "8.1 x (NOT met)" in t[2]
    assert len(format_targets({"modes": {}, "speed_x": None})) == 1  # no ekf: speed only


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def tracks(cfg):
    """Seeded launcher shots of one scenario (not chosen by their results): central
    crossings with more than 0.75 s of flight, which a robot with the rig's dynamics and a
    135 ms camera latency has time to reach."""
    out = []
    for tr in Launcher(cfg, 1).tracks(40):
        c = tr.crossing()
        if (c is not None and abs(c.x_m) < 0.5 and 0.0 < c.z_m < 0.4
                and c.t_s - tr.t_s[0] > 0.75):
            out.append(tr)
    assert len(out) >= 3
    return out[:3]


@pytest.fixture(scope="module")
def report(cfg, tracks):
    return evaluate(cfg, tracks, [Mode.EKF, Mode.TRACKING], seed=2)


def test_chain_hits_reachable_tracks_and_oracle_bounds_it(report):
    s = summarize(report)
    assert s["reachable"] == 3
    assert s["oracle"]["hits"] >= 2  # a robot told the truth reaches these shots
    ekf = s["modes"]["ekf"]
    assert ekf["hits"] >= 1
    # the ceiling (best plan) bounds the chain and the product's controller told the truth
    assert s["oracle_controller"]["hits"] <= s["oracle"]["hits"]
    assert all(d["hits"] <= s["oracle"]["hits"] for d in s["modes"].values())
    for o in report.oracle:
        if o.reached is False and o.reachable:
            assert not o.controller_reached
    assert ekf["hit_commands"] >= 2
    assert ekf["median_hit_timing_error_s"] is not None
    assert abs(ekf["median_hit_timing_error_s"]) < 0.1
    assert ekf["median_pred_error_200ms_m"] is not None
    text = format_summary(s)
    assert "oracle" in text and "ekf" in text and "95% CI" in text


def test_tracking_mode_cannot_follow_the_ball(report):
    """SPEC: the tracking loop (PD on the camera error, 170 ms camera path) lags the ball:
    at the crossing the paddle is far from it, where the predictor gets there."""
    trk = report.results["tracking"]
    ekf = report.results["ekf"]
    err_t = np.median([max(abs(r.dx_m), abs(r.dz_m)) for r in trk])
    err_e = np.median([max(abs(r.dx_m), abs(r.dz_m)) for r in ekf])
    assert err_t > 0.10
    assert err_t > err_e
    assert sum(r.hit for r in trk) <= sum(r.hit for r in ekf)


def test_deterministic_with_the_seed(cfg, tracks, report):
    again = run_track(cfg, tracks[0], Mode.EKF, seed=2, worker=_Worker(cfg))
    first = report.results["ekf"][0]
    assert again.dx_m == first.dx_m and again.dz_m == first.dz_m
    assert again.pred_errors == first.pred_errors


def test_unreachable_track_is_excluded(cfg):
    t = np.arange(0, 0.6, 0.005)
    xyz = np.column_stack([np.full_like(t, 1.2), 2.5 - 5 * t, np.full_like(t, 0.2)])
    o = oracle_track(cfg, Track(99, t, xyz), seed=0)
    assert not o.reachable and not o.reached


def test_the_summary_leaves_unreachable_tracks_out_of_every_hit_rate():
    """An unreachable track the paddle happened to hit counts for no mode and not for the
    oracle: the rates are over the reachable tracks only."""
    from core.eval import EvalReport, OracleResult, TrackResult

    res = [TrackResult(1, "poly", True, True, hit=True, dx_m=0.01, dz_m=0.0),
           TrackResult(2, "poly", True, True, hit=False, dx_m=0.3, dz_m=0.0),
           TrackResult(3, "poly", True, False, hit=True, dx_m=0.02, dz_m=0.0)]
    oracle = [OracleResult(1, True, True, 0.1), OracleResult(2, True, False, 0.1),
              OracleResult(3, False, True, 0.1, parked_hit=True)]
    s = summarize(EvalReport(["poly"], {"poly": res}, oracle, wall_s=1.0, jobs=1))
    assert (s["tracks"], s["reachable"], s["unreachable"]) == (3, 2, 1)
    assert (s["oracle"]["hits"], s["oracle"]["rate"]) == (1, 0.5)
    assert s["parked"]["hits"] == 0
    d = s["modes"]["poly"]
    assert (d["hits"], d["reachable"], d["rate"], d["vs_oracle"]) == (1, 2, 0.5, 1.0)
    assert d["median_abs_dx_m"] == pytest.approx(0.155)  # tracks 1 and 2 only


def test_same_results_whatever_the_number_of_processes(cfg, tracks):
    """Each track's randomness comes from (seed, track id) and the shared hall is fixed, so
    --jobs cannot change a result."""
    one = evaluate(cfg, tracks[:2], [Mode.POLY], seed=5, jobs=1)
    two = evaluate(cfg, list(reversed(tracks[:2])), [Mode.POLY], seed=5, jobs=2)
    a = {r.track_id: (r.dx_m, r.dz_m, r.pred_errors) for r in one.results["poly"]}
    b = {r.track_id: (r.dx_m, r.dz_m, r.pred_errors) for r in two.results["poly"]}
    assert a == b


def test_sessions_cut_the_file_in_order():
    assert sessions(list(range(7)), 3) == [[0, 1, 2], [3, 4, 5], [6]]
    assert sessions(list(range(2)), 1) == [[0], [1]]
    with pytest.raises(ValueError, match="session_shots must be >= 1"):
        sessions([1], 0)


def test_a_session_carries_the_table_learned_from_shot_to_shot(cfg, tracks):
    """run_track starts the EKF from the session's BounceLearning (a table seen to bounce
    low changes the predictions), reports what it started from and leaves its own rebound
    in it; the other modes learn nothing."""
    from core.predict.bounce_learning import BounceLearning

    low = BounceLearning()
    for _ in range(20):
        low.add(0.81, 0.35)
    w = _Worker(cfg)
    warm = run_track(cfg, tracks[0], Mode.EKF, seed=2, worker=w, bounce_learning=low)
    cold = run_track(cfg, tracks[0], Mode.EKF, seed=2, worker=w)
    priors = table_priors(cfg)  # the calibrated table bounce
    assert warm.bounce_start == (*low.estimate(priors), 20)
    assert cold.bounce_start == (priors.restitution_prior, priors.friction_prior, 0)
    assert warm.pred_errors != cold.pred_errors
    assert low.n_rebounds >= 20
    assert run_track(cfg, tracks[0], Mode.POLY, seed=2, worker=w).bounce_start is None


def test_sessions_give_the_same_results_whatever_the_number_of_processes(cfg, tracks):
    """A session's shots run in file order in one process: --jobs cannot change a result,
    and each shot starts from what the shots before it in its session left."""
    one = evaluate(cfg, tracks, [Mode.EKF], seed=5, jobs=1, session_shots=2)
    two = evaluate(cfg, tracks, [Mode.EKF], seed=5, jobs=2, session_shots=2)
    assert [(r.track_id, r.dx_m, r.dz_m, r.pred_errors, r.bounce_start)
            for r in one.results["ekf"]] == \
        [(r.track_id, r.dx_m, r.dz_m, r.pred_errors, r.bounce_start)
         for r in two.results["ekf"]]
    starts = [r.bounce_start for r in one.results["ekf"]]
    prior = (table_priors(cfg).restitution_prior, table_priors(cfg).friction_prior, 0)
    assert starts[0] == prior and starts[2] == prior  # sessions [0, 1] and [2]
    learned = summarize(one)["modes"]["ekf"]["bounce_learned"]
    assert learned["sessions"] == 2 and learned["prior"] == list(prior[:2])
    assert learned["restitution"] == pytest.approx(np.median([starts[1][0], prior[0]]))
    assert "table bounce learned in sessions of 2 shot(s)" in format_summary(summarize(one))
    alone = evaluate(cfg, tracks[:2], [Mode.EKF], seed=5, jobs=1, session_shots=1)
    assert [r.bounce_start for r in alone.results["ekf"]] == [prior, prior]
    assert alone.results["ekf"][0].pred_errors == one.results["ekf"][0].pred_errors


def test_a_reused_worker_gives_a_fresh_workers_results(cfg, tracks):
    """The worker reuses its renderer and vision pipeline across tracks (reset per run): a
    track run after others gives exactly what a fresh worker gives."""
    w = _Worker(cfg)
    run_track(cfg, tracks[1], Mode.EKF, seed=4, worker=w)
    oracle_track(cfg, tracks[2], seed=4, worker=w)
    reused = run_track(cfg, tracks[0], Mode.EKF, seed=4, worker=w)
    fresh = run_track(cfg, tracks[0], Mode.EKF, seed=4, worker=_Worker(cfg))
    for k in ("hit", "dx_m", "dz_m", "hit_timing_error_s", "first_focus_s", "n_focus",
              "pred_errors", "ball_track"):
        assert getattr(reused, k) == getattr(fresh, k), k
    assert oracle_track(cfg, tracks[0], seed=4, worker=w) == \
        oracle_track(cfg, tracks[0], seed=4, worker=_Worker(cfg))


def test_summary_prints_the_speed_per_core(report):
    s = summarize(report)
    assert s["speed_x"] > 0 and s["speed_cpu_x"] > 0
    assert all(r.cpu_s > 0 for rs in report.results.values() for r in rs)
    assert "simulated-to-wall speed per core" in format_summary(s)
