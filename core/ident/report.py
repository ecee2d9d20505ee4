"""Analysis of a white-noise recording and its report (SPEC section 7, seed appendix C).

Per identified axis:

    S        = S_wz / S_ww                     sensitivity of the P = C loop (seed eq. 50)
    H_tot    = (1 - S) / (C S)                 the plant seen by the tracking controller (51)
    H_robot  = S_wr / S_wu                     setpoint -> robot feedback (52)
    H_camera = S_wc / S_wu                     setpoint -> camera position (55)

With the robot-clock experiment (core.ident.experiment) H_robot and H_camera are corrected
for its setpoint ramp and report alignment, and H_tot is taken as H_camera / (1 - H_robot)
from them: the same (1 - S)/(C S) for a loop u = r + z run with per-tick setpoints (the
loop the tracking controller runs), whereas this experiment's own S contains its ramp.

Fits: H_robot and H_camera (below the rod resonance) by second order + delay; the rod
resonance as the peak of |H_camera / H_robot|; the camera-vs-robot delay from the phase
slope of H_camera / H_robot (and, for comparison, the difference of the two fitted delays).
Closed loops: the tracking PD as the loop runs it (config ``control``: P scaled by
``tracking_scale``, backward-difference derivative at the camera rate) on H_tot and
the robot PID on H_robot, H_cl = H C / (1 + H C), each fitted by second order + delay over
its low-frequency band, with the open-loop margins of H C.

``model_responses`` gives the same quantities for the product's robot model (config
``robot_model``: what the product believes, set by applying an identification; never the
``robot`` section, which is the physical robot / the simulator's truth) with the product's
camera-vs-robot delay (``predictor.camera_robot_delay_s``), drawn on the Bode plots and
compared in the report.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.config import RigConfig
from core.control.robot_pid import DEFAULT_ROLLOFF
from core.ident.experiment import Recording
from core.ident.fits import (
    closed_loop,
    find_resonance,
    fit_delay,
    fit_second_order,
    pd_controller_discrete,
    position_feedback_closed_loop,
    robot_pid_lead,
    second_order_response,
)
from core.ident.margins import loop_margins
from core.ident.spectra import (
    FrequencyResponse,
    SpectralSettings,
    coherence,
    frequency_response,
    n_averages,
)
from core.io.atomic import atomic_write_text

#: The band of the second-order + delay fits (the seed reads the slopes, the -90 deg at the
#: 1.5 Hz corner and the delays there, below the 7.5 Hz rod resonance).
FIT_BAND_HZ = (0.1, 3.0)
#: H_robot (no rod in it) is fitted over a wider band: its delay and wn trade off less.
ROBOT_FIT_BAND_HZ = (0.1, 6.0)
RESONANCE_BAND_HZ = (4.0, 12.0)
#: The seed's Fig. 27 plots the coherence gamma_wu^2 over the whole measured range: from
#: "the lowest observable frequency" 50/1024 = 4.9e-2 Hz to the 25 Hz Nyquist frequency.
SEED_COHERENCE_BAND_HZ = (0.045, 25.0)
#: Where each coherence is checked (tests/core/ident/test_experiment.py): gamma_wu^2 over
#: the seed's whole band; gamma_wr^2 and gamma_wc^2 up to 10 Hz (the seed reads H_robot and
#: H_camera up to past the 7.5 Hz resonance; above it |H| < -30 dB); gamma_wz^2 of S from
#: its third bin: S has a zero at DC, and with a 1024-sample Hann window its lowest two bins
#: are biased low (~0.2-0.9) even for a noise-free LTI loop of any length (the window's
#: main lobe spans +-2 bins, over which |S| rises from 0; test_spectra.py shows it).
COHERENCE_BANDS_HZ = {"u": SEED_COHERENCE_BAND_HZ, "S": (0.14, 25.0),
                      "H_robot": (0.045, 10.0), "H_camera": (0.045, 10.0)}
CLOSED_LOOP_BAND_HZ = (0.05, 2.0)
#: The robot PID loop is faster (seed: wn 3.3 Hz): fitted up to 6 Hz.
ROBOT_LOOP_BAND_HZ = (0.05, 6.0)


@dataclass
class AxisResult:
    axis: str
    responses: dict[str, FrequencyResponse]
    numbers: dict = field(default_factory=dict)
    #: gamma_wu^2 (the seed's Fig. 27) on the responses' frequencies
    coherence_u: np.ndarray | None = None


def model_responses(cfg: RigConfig, f_hz: np.ndarray) -> dict[str, np.ndarray]:
    """H_robot, H_camera, H_tot of the product's robot model (``cfg.robot_model``) and
    camera-vs-robot delay (``cfg.predictor.camera_robot_delay_s``), as the experiment sees
    them: the setpoint is held for a camera period, which adds the hold's half-period
    delay, ZOH(f) = sinc(f T) e^(-j pi f T), to the model's plant delay."""
    rc = cfg.robot_model
    s = 2j * np.pi * f_hz
    t_cam = cfg.camera.frame_period_s
    h_r = second_order_response(f_hz, rc.plant_wn_hz, rc.plant_zeta, rc.plant_delay_s)
    h_r = h_r * np.sinc(f_hz * t_cam) * np.exp(-1j * np.pi * f_hz * t_cam)
    wr = 2 * np.pi * rc.rod_resonance_hz
    rod = wr**2 / (s**2 + 2 * rc.rod_zeta * wr * s + wr**2)
    h_c = h_r * rod * np.exp(-s * cfg.predictor.camera_robot_delay_s)
    return {"H_robot": h_r, "H_camera": h_c, "H_tot": h_c / (1.0 - h_r)}


def fill_held(c: np.ndarray, held: list[int]) -> np.ndarray:
    """c with the samples that held the last good measurement (dropouts, outliers)
    replaced by the straight line between the good measurements on either side (np.interp;
    the ends hold the nearest good one). Offline, after the experiment."""
    if not held:
        return c
    idx = np.asarray(held, dtype=int)
    idx = idx[(idx >= 0) & (idx < c.size)]
    good = np.setdiff1d(np.arange(c.size), idx)
    if good.size == 0:
        return c
    out = c.copy()
    out[idx] = np.interp(idx, good, c[good])
    return out


def experiment_corrections(rec: Recording, f_hz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(setpoint, feedback) factors that turn the robot-clock experiment's responses into
    the seed design's (core.ident.experiment docstring), 1 when the experiment ran the
    seed's way:

        setpoint: ramp (sinc^2(fT) e^(-j2 pi f T)) sampled and held on the robot cycle Tc
                  (sinc(f Tc) e^(-j2 pi f Tc)) instead of the per-tick hold with its mean
                  half-cycle latch wait (sinc(fT) e^(-j pi f T) e^(-j pi f Tc)):
                  C_u = e^(j pi f (T + Tc)) / (sinc(fT) sinc(f Tc))
        feedback: r interpolated between reports (Tf apart) at t - Tf (sinc^2(f Tf)
                  e^(-j2 pi f Tf)) instead of the newest report (sinc(f Tf) e^(-j pi f Tf)):
                  C_r = e^(j pi f Tf) / sinc(f Tf)
    """
    f = np.asarray(f_hz, dtype=np.float64)
    one = np.ones_like(f, dtype=complex)
    c_set, c_fb = one, one
    if rec.ramp_period_s > 0:
        t, tc = rec.ramp_period_s, rec.ramp_cycle_s
        c_set = np.exp(1j * np.pi * f * (t + tc)) / (np.sinc(f * t) * np.sinc(f * tc))
    if rec.feedback_period_s > 0:
        tf = rec.feedback_period_s
        c_fb = np.exp(1j * np.pi * f * tf) / np.sinc(f * tf)
    return c_set, c_fb


def _coh_stats(fr: FrequencyResponse, band: tuple[float, float]) -> dict:
    m = fr.band(*band)
    g = fr.coherence[m]
    return {"band_hz": list(band), "min": float(g.min()), "mean": float(g.mean()),
            "fraction_above_0.9": float(np.mean(g > 0.9))}


def _robot_controller(f: np.ndarray, ctl) -> np.ndarray:
    """The robot PID as the product runs it (core.control.robot_pid: fed-back position plus
    a lead; the seed's I term is off there, see its docstring)."""
    return robot_pid_lead(f, ctl.pid_p, ctl.pid_d_hz, DEFAULT_ROLLOFF)


def closed_loop_numbers(f: np.ndarray, h: np.ndarray, c: np.ndarray, name: str,
                        band: tuple[float, float] = CLOSED_LOOP_BAND_HZ, *,
                        position_feedback: bool = False) -> dict:
    """Second-order fit and margins of the loop closed around plant h with controller c:
    unity feedback H C / (1 + H C), or with ``position_feedback`` the robot PID's form
    H C / (1 - H + H C) (loop gain H (C - 1))."""
    if position_feedback:
        cl, loop = position_feedback_closed_loop(h, c), h * (c - 1.0)
    else:
        cl, loop = closed_loop(h, c), h * c
    fr = FrequencyResponse(name, f, cl, np.ones_like(f))
    fit = fit_second_order(fr, band)
    out = {"fit": fit.as_dict()}
    try:
        out["margins"] = loop_margins(f, loop).as_dict()
    except ValueError as err:
        out["margins"] = {"error": str(err)}
    return out


def analyse_axis(rec: Recording, axis: str, cfg: RigConfig,
                 st: SpectralSettings | None = None) -> AxisResult:
    st = st or SpectralSettings(fs_hz=rec.rate_hz)
    d = rec.arrays(axis)
    w, z, u, r, c = d["w"], d["z"], d["u"], d["r"], fill_held(d["c"], rec.held)
    sens = frequency_response(w, w, z, st, "S")
    cg = rec.p_gain
    h_tot = FrequencyResponse("H_tot", sens.f_hz, (1.0 - sens.h) / (cg * sens.h),
                              sens.coherence)
    h_rob = frequency_response(w, u, r, st, "H_robot")
    h_cam = frequency_response(w, u, c, st, "H_camera")
    f = h_rob.f_hz
    # the experiment's own (known) setpoint ramp and report alignment, removed so the
    # responses compare with the seed's per-tick setpoint / newest-report design
    c_set, c_fb = experiment_corrections(rec, f)
    h_rob = FrequencyResponse("H_robot", f, h_rob.h * c_set * c_fb, h_rob.coherence)
    h_cam = FrequencyResponse("H_camera", f, h_cam.h * c_set, h_cam.coherence)
    _, g_wu = coherence(w, u, st)
    coh_u = FrequencyResponse("u", f, np.ones_like(f, dtype=complex), g_wu[1:])
    if rec.ramp_period_s > 0:
        h_tot = FrequencyResponse("H_tot", f, h_cam.h / (1.0 - h_rob.h),
                                  np.minimum(h_cam.coherence, h_rob.coherence))
    num: dict = {"n_samples": len(w), "resolution_hz": st.resolution_hz,
                 "coherence": {k: _coh_stats(v, COHERENCE_BANDS_HZ[k])
                               for k, v in (("u", coh_u), ("S", sens), ("H_robot", h_rob),
                                            ("H_camera", h_cam))},
                 "experiment_lags_s": {"setpoint": rec.setpoint_lag_s,
                                       "feedback": rec.feedback_lag_s}}
    fr_fit = fit_second_order(h_rob, ROBOT_FIT_BAND_HZ)
    fc_fit = fit_second_order(h_cam, FIT_BAND_HZ)
    num["H_robot"] = fr_fit.as_dict()
    num["H_camera"] = fc_fit.as_dict()
    try:
        num["rod_resonance"] = find_resonance(h_cam, RESONANCE_BAND_HZ,
                                              reference=h_rob.h).as_dict()
    except ValueError as err:
        num["rod_resonance"] = {"error": str(err)}
    num["camera_robot_delay_fits_s"] = fc_fit.delay_s - fr_fit.delay_s
    # the extra delay of the camera path directly: the phase slope of H_camera / H_robot
    # (the robot dynamics cancel; below the rod resonance only a pure delay remains)
    ratio = FrequencyResponse("H_camera/H_robot", f, h_cam.h / h_rob.h,
                              np.minimum(h_cam.coherence, h_rob.coherence))
    dfit = fit_delay(ratio, FIT_BAND_HZ)
    num["camera_robot_delay_s"] = dfit.delay_s
    # the whole camera path: robot delay + the extra (the H_camera second-order fit is
    # pulled by the rod resonance; this is the more robust figure)
    num["camera_path_delay_s"] = fr_fit.delay_s + dfit.delay_s
    num["camera_robot_delay_fit"] = dfit.as_dict()
    ctl = cfg.control
    p, dh = _tracking_gains(cfg, axis)
    # closed loops on the coherent part of the identified responses
    m = (f <= 10.0)
    num["tracking_loop"] = closed_loop_numbers(
        f[m], h_tot.h[m], pd_controller_discrete(f[m], p, dh, 1.0 / rec.rate_hz), "tracking")
    num["tracking_loop"]["controller"] = {"P": p, "D_hz": dh}
    num["robot_loop"] = closed_loop_numbers(
        f[m], h_rob.h[m], _robot_controller(f[m], ctl), "robot PID", ROBOT_LOOP_BAND_HZ,
        position_feedback=True)
    return AxisResult(axis, {"S": sens, "H_tot": h_tot, "H_robot": h_rob,
                             "H_camera": h_cam}, num, coh_u.coherence)


def _tracking_gains(cfg: RigConfig, axis: str) -> tuple[float, float]:
    """(effective P = tracking_scale * P, D corner) of the tracking PD for ``axis``."""
    ctl = cfg.control
    p, dh = ((ctl.tracking_p_x, ctl.tracking_d_hz_x) if axis == "x"
             else (ctl.tracking_p_z, ctl.tracking_d_hz_z))
    return ctl.tracking_scale * p, dh


def model_numbers(cfg: RigConfig, axis: str, f: np.ndarray) -> dict:
    """The closed-loop fits of the product's robot model (what identification should find
    if the model is right)."""
    mr = model_responses(cfg, f)
    rm = cfg.robot_model
    ctl = cfg.control
    p, dh = _tracking_gains(cfg, axis)
    m = f <= 10.0
    return {
        "tracking_loop": closed_loop_numbers(
            f[m], mr["H_tot"][m], pd_controller_discrete(f[m], p, dh,
                                                         cfg.camera.frame_period_s),
            "tracking model"),
        "robot_loop": closed_loop_numbers(
            f[m], mr["H_robot"][m], _robot_controller(f[m], ctl), "robot model",
            ROBOT_LOOP_BAND_HZ, position_feedback=True),
        "H_robot": {"wn_hz": rm.plant_wn_hz, "zeta": rm.plant_zeta,
                    "delay_s": rm.plant_delay_s},
        "rod_resonance_hz": rm.rod_resonance_hz,
        "camera_path_delay_s": rm.plant_delay_s + cfg.predictor.camera_robot_delay_s,
        "robot_model_version": rm.version,
    }


def _clean(o):
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, (np.floating, float)):
        v = float(o)
        return v if math.isfinite(v) else str(v)
    if isinstance(o, np.integer):
        return int(o)
    return o


#: proposal keys that are information only (no config field of their own)
INFO_ONLY = frozenset({"predictor.camera_robot_delay_intervals"})


def proposals(results: list[AxisResult], cfg: RigConfig) -> dict:
    """Config values the identification suggests (mean over the identified axes), for the
    operator to confirm: the predictor's camera-vs-robot delay and the product's robot
    model (``robot_model``; applying it never changes the physical ``robot``). The
    camera-robot delay is also given rounded to whole camera intervals (the seed: 135 ms ->
    7 intervals = 140 ms); it is proposed only when the delay procedure would accept it
    (``withheld`` says why not)."""
    if not results:
        return {}
    t = cfg.camera.frame_period_s
    hr = [r.numbers["H_robot"] for r in results]
    out = {}
    judged = _judge_delay(results)
    if judged.accepted:
        d = float(judged.value)
        out = {"predictor.camera_robot_delay_s": d,
               "predictor.camera_robot_delay_intervals": round(d / t)}
    return {
        **out,
        "robot_model.plant_wn_hz": float(np.mean([h["wn_hz"] for h in hr])),
        "robot_model.plant_zeta": float(np.mean([h["zeta"] for h in hr])),
        # the identified delay includes the experiment's own half-period setpoint hold
        "robot_model.plant_delay_s": float(np.mean([h["delay_s"] for h in hr])) - t / 2,
    }


def _judge_delay(results: list[AxisResult]):
    """The camera-robot delay as the delay procedure judges it (``core.calib.delay.
    delay_from_report``: the phase slopes' mean within its bounds, the axes' spread and the
    fit residual as its quality)."""
    from core.calib.delay import delay_from_report

    return delay_from_report({"axes": {r.axis: r.numbers for r in results}})


def withheld(results: list[AxisResult]) -> dict:
    """Proposals not made, and why: the camera-robot delay when its judgement refuses it
    (a phase slope through noise, e.g. an unwrapping turn, reads anything, negative too)."""
    if not results:
        return {}
    judged = _judge_delay(results)
    return {} if judged.accepted else {
        "predictor.camera_robot_delay_s": f"the delay procedure refuses it: {judged.reason}"}


def model_section(cfg: RigConfig, results: list[AxisResult]) -> dict:
    """The report's ``model`` part: ``model_numbers`` per identified axis for the product's
    robot model in ``cfg`` (recomputed when the operator applies another one)."""
    f = results[0].responses["H_robot"].f_hz if results else np.array([])
    return _clean({r.axis: model_numbers(cfg, r.axis, f) for r in results})


#: Welch averages below which the report warns: the coherence of k averages is biased
#: towards 1 (identically 1 for one; mean 0.73 for unrelated signals at 25 s, 3 averages)
MIN_TRUSTED_AVERAGES = 10


def build_report(rec: Recording, results: list[AxisResult], cfg: RigConfig) -> dict:
    return _clean({
        "proposals": proposals(results, cfg),
        "withheld": withheld(results),
        "experiment": {"rate_hz": rec.rate_hz, "p_gain": rec.p_gain, "samples": len(rec),
                       "averages": n_averages(len(rec), SpectralSettings(fs_hz=rec.rate_hz)),
                       "duration_s": len(rec) / rec.rate_hz, "dropouts": rec.dropouts,
                       "outliers": rec.outliers, "clamped": rec.clamped,
                       "limited": rec.limited, "link_changed": rec.link_changed,
                       "held": len(rec.held), "robot_clock": rec.ramp_period_s > 0,
                       "fit_band_hz": list(FIT_BAND_HZ)},
        "axes": {r.axis: r.numbers for r in results},
        "model": model_section(cfg, results),
    })


def summary_text(report: dict) -> str:
    e = report["experiment"]
    lines = [f"White-noise identification: {e['samples']} samples at {e['rate_hz']:g} Hz "
             f"({e['duration_s']:.0f} s), P = {e['p_gain']:g}; dropouts {e['dropouts']}, "
             f"outliers {e['outliers']}, clamped {e['clamped']} (c interpolated over "
             f"{e.get('held', 0)} held samples); setpoints "
             + ("ramped on the robot cycle, r aligned to a fixed report age"
                if e.get("robot_clock") else "once per tick, r = the newest report"),
             f"fits over {e['fit_band_hz'][0]:g}-{e['fit_band_hz'][1]:g} Hz (H_robot "
             f"{ROBOT_FIT_BAND_HZ[0]:g}-{ROBOT_FIT_BAND_HZ[1]:g} Hz)"]
    k = e.get("averages")
    if k is not None and k < MIN_TRUSTED_AVERAGES:
        st = SpectralSettings(fs_hz=e["rate_hz"])
        need_s = (st.nperseg + (MIN_TRUSTED_AVERAGES - 1) * (st.nperseg - st.noverlap)) \
            / e["rate_hz"]
        lines.append(f"WARNING: {k} Welch average(s) only: the coherence is biased towards 1 "
                     f"(with one it is 1 whatever the signals) and the fits rest on few "
                     f"averages; record at least {need_s:.0f} s for {MIN_TRUSTED_AVERAGES}")
    for key, why in (report.get("withheld") or {}).items():
        lines.append(f"WARNING: {key} not proposed: {why}")
    if e.get("limited"):
        lines.append(f"setpoints rate / acceleration limited before sending: {e['limited']} "
                     "samples (u recorded as sent)")
    if e.get("link_changed"):
        lines.append(f"WARNING: the robot link's safety limiter changed {e['link_changed']} "
                     "sends: u is not exactly what the robot got (lower noise_sigma_m)")
    for ax, n in report["axes"].items():
        mod = report["model"][ax]
        hr, hc = n["H_robot"], n["H_camera"]
        res = n["rod_resonance"]
        coh = n["coherence"]
        tl, rl = n["tracking_loop"], n["robot_loop"]
        lines += [
            f"[{ax.upper()}]",
            f"  H_robot : wn {hr['wn_hz']:.2f} Hz, zeta {hr['zeta']:.2f}, delay "
            f"{hr['delay_s'] * 1000:.1f} ms   (model {mod['H_robot']['wn_hz']:g} Hz, "
            f"{mod['H_robot']['zeta']:g}, {mod['H_robot']['delay_s'] * 1000:.0f} ms)",
            f"  H_camera: camera-path delay {n['camera_path_delay_s'] * 1000:.1f} ms (model "
            f"{mod['camera_path_delay_s'] * 1000:.0f} ms); second-order fit wn "
            f"{hc['wn_hz']:.2f} Hz, zeta {hc['zeta']:.2f}, delay {hc['delay_s'] * 1000:.1f} ms",
            "  rod resonance: " + (f"{res['f_hz']:.2f} Hz, {res['peak_db']:.1f} dB"
                                   if "f_hz" in res else res.get("error", "?"))
            + f"   (model {mod['rod_resonance_hz']:g} Hz)",
            f"  camera-robot delay: {n['camera_robot_delay_s'] * 1000:.1f} ms (phase slope of "
            f"H_camera/H_robot; difference of the fits "
            f"{n['camera_robot_delay_fits_s'] * 1000:.1f} ms)",
            "  coherence min/mean/share > 0.9 (gamma_w.^2; u = the seed's Fig. 27): "
            + ", ".join(
                f"{k} {v['band_hz'][0]:g}-{v['band_hz'][1]:g} Hz {v['min']:.2f}/"
                f"{v['mean']:.2f}/{v['fraction_above_0.9']:.0%}"
                for k, v in coh.items()),
            f"  tracking loop PD P={tl['controller']['P']:.3g} D={tl['controller']['D_hz']:g} "
            "Hz: closed loop " + _fit_text(tl["fit"], mod["tracking_loop"]["fit"]),
            "    margins: " + _margins_text(tl["margins"]),
            "  robot PID loop: closed loop " + _fit_text(rl["fit"], mod["robot_loop"]["fit"]),
            "    margins: " + _margins_text(rl["margins"]),
        ]
    prop = report.get("proposals") or {}
    if prop:
        lines.append("proposed config (apply on confirmation): " + ", ".join(
            f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}"
            for k, v in prop.items() if k not in INFO_ONLY))
        for k in INFO_ONLY & prop.keys():
            lines.append(f"  (for information: {k.split('.')[-1]} = {prop[k]})")
    return "\n".join(lines)


def _fit_text(fit: dict, model: dict) -> str:
    if fit.get("degenerate"):
        return "not second order (overdamped / first-order-like); see the margins"
    return (f"wn {fit['wn_hz']:.2f} Hz, zeta {fit['zeta']:.2f}, delay "
            f"{fit['delay_s'] * 1000:.0f} ms (model wn {model['wn_hz']:.2f} Hz)")


def _margins_text(m: dict) -> str:
    if "error" in m:
        return m["error"]
    def g(k: str) -> str:
        v = m[k]
        return f"{v:.2f}" if isinstance(v, float) else str(v)

    return (f"crossover {g('crossover_hz')} Hz, PM {g('phase_margin_deg')} deg, GM "
            f"{g('gain_margin_db')} dB, modulus margin {g('modulus_margin')} "
            f"(Ms {g('sensitivity_peak_db')} dB)")


def write_report(report: dict, out_dir: str | Path) -> tuple[Path, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pj = out / "report.json"
    ps = out / "summary.txt"
    atomic_write_text(pj, json.dumps(report, indent=2))
    atomic_write_text(ps, summary_text(report) + "\n")
    return pj, ps
