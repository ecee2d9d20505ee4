"""The white-noise experiment on the simulator with known dynamics (issue 7 acceptance).

Two rigs:
* ``IdealCameraRig``: the simulated robot (core.sim.robot) with a perfect camera (the true
  lens position at capture, delivered after the latency) -- isolates the method.
* ``SimIdentRig``: rendered frames through the product's vision + pose chain, a shorter run
  (60 s simulated, plain background) -- the full chain with its occlusions and noise.

Coherence (issue 7: "above 0.9 in the band the seed shows"): the seed's Fig. 27 plots
gamma_wu^2 over its whole measured range, 4.9e-2 Hz ("the lowest observable frequency") to
the 25 Hz Nyquist frequency (core.ident.report.SEED_COHERENCE_BAND_HZ). Every bin there must
be above 0.9; so must H_robot's and H_camera's up to 10 Hz and S's from its third bin
(``COHERENCE_BANDS_HZ``). Run the seed's way (one setpoint per 20 ms tick into the robot's
14 ms latch, the newest report) they are not: the test below shows the cause.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.config import load_config
from core.ident.experiment import (
    ExperimentSettings,
    WhiteNoiseExperiment,
    _interpolated_report,
    box_muller,
)
from core.ident.report import (
    COHERENCE_BANDS_HZ,
    SEED_COHERENCE_BAND_HZ,
    analyse_axis,
    model_numbers,
)

SPEC_H_ROBOT_DELAY_S = 0.035  # SPEC section 1: H_robot delay found by identification
SPEC_CAMERA_PATH_DELAY_S = 0.170  # SPEC section 1: total camera-path delay


def expected_camera_robot_delay(cfg) -> float:
    t = cfg.camera.frame_period_s
    # frame quantisation of the latency + actuator lag behind the report - the report's age
    return (math.ceil(cfg.camera.latency_s / t - 1e-9) * t + cfg.robot.motor_lag_s
            - cfg.robot.feedback_period_s / 2)


class IdealCameraRig:
    def __init__(self, cfg, ball):
        from core.sim.robot import RobotModel

        self.robot = RobotModel(cfg)
        self.ball = np.asarray(ball)
        self.T = cfg.camera.frame_period_s
        self.lat = cfg.camera.latency_s
        self.k = 0
        self.pending = []

    def advance(self, t):
        while self.k * self.T <= t + 1e-9:
            tc = self.k * self.T
            self.robot.advance(tc)
            self.pending.append((tc + self.lat, self.ball - self.robot.lens_at(tc)))
            self.k += 1
        self.robot.advance(t)

    def measure(self, t):
        m = None
        while self.pending and self.pending[0][0] <= t + 1e-9:
            m = self.pending.pop(0)[1]
        return m

    def feedback(self, t):
        fp = self.robot.cfg.robot.feedback_period_s  # the newest periodic (CAN) report
        return self.robot.feedback_at(math.floor(t / fp + 1e-9) * fp)

    def feedback_delayed(self, t, lag):
        return _interpolated_report(self.robot, self.robot.cfg.robot.feedback_period_s, t, lag)

    def command(self, sp, t):
        self.robot.command(sp, t)


def coherence_min(res, name: str, band: tuple[float, float]) -> float:
    """Lowest coherence of one system (``u`` = gamma_wu^2, the seed's Fig. 27) in band."""
    fr = res.responses["S"] if name == "u" else res.responses[name]
    g = res.coherence_u if name == "u" else fr.coherence
    m = fr.band(*band)
    return float(g[m].min())


@pytest.fixture(scope="module")
def ideal():
    cfg = load_config()
    rig = IdealCameraRig(cfg, None)
    rig.ball = rig.robot.lens_xyz + np.array([0.0, 1.0, 0.0])
    st = ExperimentSettings(duration_s=120, seed=3)
    rec = WhiteNoiseExperiment(rig, st, cfg).run()
    return cfg, rec, {a: analyse_axis(rec, a, cfg) for a in st.axes}


@pytest.fixture(scope="module")
def full_chain():
    from core.ident.experiment import run_simulated

    cfg = load_config()
    cfg.sim.camera.render_background = False
    st = ExperimentSettings(duration_s=60, seed=4, axes=("x",))
    rec, rig = run_simulated(cfg, st)
    return cfg, rec, rig, analyse_axis(rec, "x", cfg)


def test_box_muller_is_gaussian_white():
    rng = np.random.default_rng(0)
    w = np.array([box_muller(rng, 2.0) for _ in range(20000)])
    assert w.std() == pytest.approx(2.0, rel=0.03)
    assert abs(np.corrcoef(w[:-1], w[1:])[0, 1]) < 0.03


@pytest.mark.parametrize("axis", ["x", "z"])
def test_ideal_camera_identification_matches_the_simulated_plant(ideal, axis):
    cfg, rec, res = ideal
    n = res[axis].numbers
    # robot delay within +-10 ms of SPEC section 1's identified 35 ms, and of the delay the
    # experiment should see (the step-measured plant delay plus its own half-period hold)
    assert n["H_robot"]["delay_s"] == pytest.approx(SPEC_H_ROBOT_DELAY_S, abs=0.010)
    assert n["H_robot"]["delay_s"] == pytest.approx(
        cfg.robot.plant_delay_s + cfg.camera.frame_period_s / 2, abs=0.010)
    assert n["H_robot"]["wn_hz"] == pytest.approx(cfg.robot.plant_wn_hz, rel=0.10)
    # the rod resonance within +-0.5 Hz
    assert n["rod_resonance"]["f_hz"] == pytest.approx(cfg.robot.rod_resonance_hz, abs=0.5)
    # coherence: every bin above 0.9 -- gamma_wu^2 (the seed's Fig. 27) over the seed's
    # whole band 0.049-25 Hz, H_robot/H_camera up to 10 Hz, S from its third bin
    assert COHERENCE_BANDS_HZ["u"] == SEED_COHERENCE_BAND_HZ
    for k, band in COHERENCE_BANDS_HZ.items():
        assert n["coherence"][k]["band_hz"] == list(band)
        assert n["coherence"][k]["min"] > 0.9, k
        assert coherence_min(res[axis], k, band) > 0.9, k
    # closed loops: wn of the robot PID loop (second order, the seed's 3.3 Hz loop) within
    # 10 % of the same fit on the configured model
    mod = model_numbers(cfg, axis, res[axis].responses["H_robot"].f_hz)
    assert not n["robot_loop"]["fit"]["degenerate"]
    assert n["robot_loop"]["fit"]["wn_hz"] == pytest.approx(
        mod["robot_loop"]["fit"]["wn_hz"], rel=0.10)
    # the tracking loop with the configured (scaled) PD is overdamped, not second order:
    # compare its margins instead
    tm, mm = n["tracking_loop"]["margins"], mod["tracking_loop"]["margins"]
    assert tm["gain_margin_db"] == pytest.approx(mm["gain_margin_db"], abs=1.5)
    assert tm["phase_margin_deg"] == pytest.approx(mm["phase_margin_deg"], abs=10)
    assert tm["phase_crossover_hz"] == pytest.approx(mm["phase_crossover_hz"], rel=0.1)
    assert n["camera_robot_delay_s"] == pytest.approx(expected_camera_robot_delay(cfg),
                                                      abs=0.010)
    assert rec.dropouts == 0


def test_full_chain_identification(full_chain):
    cfg, rec, rig, res = full_chain
    n = res.numbers
    assert rig.frames >= len(rec)
    assert rec.dropouts < 0.1 * len(rec)
    # coherence through the rendered camera + vision chain, with the simulated room's
    # occluders (occlusion_rate 0.02: ~7 % of the frames, bursts of ~100 ms; c is
    # interpolated over them): gamma_wu^2 over the seed's whole band, H_robot to 10 Hz, S
    # from its third bin; H_camera to 3 Hz (above, a line over a 100 ms gap misses the
    # 7.5 Hz rod motion: 0.7-0.9 at 3-10 Hz; without occluders it stays > 0.96 to 10 Hz)
    assert rec.dropouts > 0.03 * len(rec)  # the occluders are on
    # the tracking PD's margins on the identified H_tot, as for the model
    tm = n["tracking_loop"]["margins"]
    mm = model_numbers(cfg, "x", res.responses["H_robot"].f_hz)["tracking_loop"]["margins"]
    assert tm["gain_margin_db"] == pytest.approx(mm["gain_margin_db"], abs=1.5)
    assert tm["phase_margin_deg"] == pytest.approx(mm["phase_margin_deg"], abs=10)
    for k, band in (("u", SEED_COHERENCE_BAND_HZ), ("H_robot", COHERENCE_BANDS_HZ["H_robot"]),
                    ("S", COHERENCE_BANDS_HZ["S"]), ("H_camera", (0.045, 3.0))):
        assert coherence_min(res, k, band) > 0.9, k
    assert n["H_robot"]["delay_s"] == pytest.approx(SPEC_H_ROBOT_DELAY_S, abs=0.010)
    # the camera path (robot + camera-vs-robot delay): SPEC section 1's 170 ms, within
    # 15 ms. The experiment reads frames on its 50 Hz tick, so the 135 ms latency is seen
    # as 140 ms (as the seed's predictor rounds it); the actuator's 7 ms lag behind the
    # report and the report's mean age (half the 14 ms period) cancel
    # (expected_camera_robot_delay): ~35 + 140 = ~175 ms (seed 4: 34.7 + 141.6 ms).
    assert n["H_robot"]["delay_s"] + n["camera_robot_delay_s"] == pytest.approx(
        SPEC_CAMERA_PATH_DELAY_S, abs=0.015)
    assert n["rod_resonance"]["f_hz"] == pytest.approx(cfg.robot.rod_resonance_hz, abs=0.5)
    mod = model_numbers(cfg, "x", res.responses["H_robot"].f_hz)
    # 60 s (20 averages) through the vision chain: the closed-loop wn within 10 %
    # (seeds 0-5 give 1-6 %)
    assert n["robot_loop"]["fit"]["wn_hz"] == pytest.approx(
        mod["robot_loop"]["fit"]["wn_hz"], rel=0.10)
    # camera vs robot: the delivery latency rounded up to whole frames (the newest frame
    # delivered by a step was captured 7 periods = 140 ms earlier) + the actuator's lag
    # behind the reported position - the age of the periodic report
    assert n["camera_robot_delay_s"] == pytest.approx(expected_camera_robot_delay(cfg),
                                                      abs=0.010)


def test_the_seed_timing_is_what_caps_the_coherence():
    """The cause: one setpoint per 20 ms tick latched by the 14 ms robot cycle (and the
    newest report of varying age) is a periodically time-varying delay; on the same rig,
    same noise, it leaves gamma_wu^2 and H_robot's coherence below 0.9 in the band and S's
    at 0.6 around 0.1-0.2 Hz. Ramping the setpoints onto the robot cycle and aligning r
    (``robot_clock``) removes it."""
    cfg = load_config()
    out = {}
    for rc in (False, True):
        rig = IdealCameraRig(cfg, None)
        rig.ball = rig.robot.lens_xyz + np.array([0.0, 1.0, 0.0])
        st = ExperimentSettings(duration_s=60, seed=5, axes=("x",), robot_clock=rc)
        out[rc] = analyse_axis(WhiteNoiseExperiment(rig, st, cfg).run(), "x", cfg)
    for k in ("u", "H_robot", "H_camera"):
        band = COHERENCE_BANDS_HZ[k]
        assert coherence_min(out[False], k, band) < 0.88, k
        assert coherence_min(out[True], k, band) > 0.9, k
    assert coherence_min(out[False], "S", (0.14, 0.25)) < 0.8
    assert coherence_min(out[True], "S", (0.14, 0.25)) > 0.9
    # both ways identify the same robot (the analysis removes the ramp's known lag)
    assert out[True].numbers["H_robot"]["delay_s"] == pytest.approx(
        out[False].numbers["H_robot"]["delay_s"], abs=0.004)


def test_step_driven_experiment_progress_and_early_stop():
    cfg = load_config()
    rig = IdealCameraRig(cfg, None)
    rig.ball = rig.robot.lens_xyz + np.array([0.0, 1.0, 0.0])
    exp = WhiteNoiseExperiment(rig, ExperimentSettings(duration_s=10, settle_s=0.5), cfg)
    for _ in range(100):
        exp.step()
    assert 0 < exp.progress < 1
    exp.stop()
    assert exp.done and not exp.step()
    assert len(exp.rec) == 100 - 25


def test_ball_out_of_view_is_refused():
    cfg = load_config()

    class Blind(IdealCameraRig):
        def measure(self, t):
            return None

    rig = Blind(cfg, np.zeros(3))
    exp = WhiteNoiseExperiment(rig, ExperimentSettings(duration_s=5, settle_s=0.1), cfg)
    with pytest.raises(RuntimeError, match="not in view"):
        exp.run()


def test_bad_settings_refused():
    with pytest.raises(ValueError, match="axes"):
        ExperimentSettings(axes=("y",))
    with pytest.raises(ValueError, match="p_gain"):
        ExperimentSettings(p_gain=0)


class _DelayRig:
    """A discrete rig with known dynamics, on the experiment's camera ticks: the robot
    reports the previous tick's setpoint (H_robot = q^-1) and the camera sees the setpoint
    of two ticks before (H_camera = q^-2). With u = r + z the plant the P loop closes is
    H_tot(q) = q^-2 / (1 - q^-1)."""

    def __init__(self):
        self.home = np.array([0.0, 0.0, 0.2])
        self.ball = self.home + np.array([0.0, 1.0, 0.0])
        self.sent = []

    def _u(self, ticks_back):
        return self.sent[-ticks_back] if len(self.sent) >= ticks_back else self.home

    def advance(self, t):
        pass

    def measure(self, t):
        return self.ball - self._u(2)

    def feedback(self, t):
        return self._u(1)

    def feedback_delayed(self, t, lag):
        raise AssertionError("not used with robot_clock=False")

    def command(self, sp, t):
        self.sent.append(np.asarray(sp, dtype=float).copy())


class _NoFit:
    delay_s = 0.0

    def as_dict(self):
        return {}


def test_h_tot_is_one_minus_s_over_c_s_with_the_seeds_c_of_025(monkeypatch):
    """SPEC section 7: a P = 0.25 loop; S = S_wz / S_ww, H_tot = (1 - S) / (C S) with
    C = 0.25 (the seed's timing: one setpoint per tick, so the analysis uses this form)."""
    # the second-order fits (seconds on this rig's pure delays) are not under test here
    monkeypatch.setattr("core.ident.report.fit_second_order", lambda *a, **k: _NoFit())
    cfg = load_config()
    assert ExperimentSettings().p_gain == 0.25
    # (no outlier gate: this rig has no outliers, and the noise steps it by up to ~8 cm)
    st = ExperimentSettings(duration_s=60, seed=1, axes=("x",), robot_clock=False, gate_m=1.0)
    rec = WhiteNoiseExperiment(_DelayRig(), st, cfg).run()
    assert rec.p_gain == 0.25 and rec.ramp_period_s == 0 and rec.dropouts == 0
    d = rec.arrays("x")
    # the controller: z = C e + w with e = m = -c
    np.testing.assert_allclose(d["z"] - d["w"], -0.25 * d["c"], atol=1e-12)
    res = analyse_axis(rec, "x", cfg)
    s, h_tot = res.responses["S"], res.responses["H_tot"]
    np.testing.assert_allclose(h_tot.h, (1.0 - s.h) / (0.25 * s.h), rtol=1e-12)
    # ... and it is the rig's plant (a noise-free LTI loop: exact but for the Welch
    # estimate's bias near the integrator's pole at DC)
    q = np.exp(2j * np.pi * h_tot.f_hz / st.rate_hz)
    true = q**-2 / (1.0 - q**-1)
    m = h_tot.band(0.5, 24.0)
    np.testing.assert_allclose(h_tot.h[m], true[m], rtol=0.05)


def test_an_outlier_is_counted_as_an_outlier_not_also_as_a_dropout():
    """A measurement the gate refuses is held like a dropout but counted once: the report's
    dropout count was every outlier again."""

    class OneOutlier(_DelayRig):
        n = 0

        def measure(self, t):
            self.n += 1
            m = super().measure(t)
            return m + np.array([0.5, 0.0, 0.0]) if self.n == 80 else m

    cfg = load_config()
    st = ExperimentSettings(duration_s=2, settle_s=0.2, seed=1, axes=("x",),
                            robot_clock=False, noise_sigma_m=0.002)
    rec = WhiteNoiseExperiment(OneOutlier(), st, cfg).run()
    assert rec.outliers == 1 and rec.dropouts == 0
    assert len(rec.held) == 1
