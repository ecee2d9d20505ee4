"""``pongbot identify --duration S --out DIR``: the white-noise identification experiment on
the simulated rig (faster than real time), Bode plots (magnitude, phase, coherence) of S,
H_tot, H_robot and H_camera with the fitted models on top, report.json and summary.txt."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from app.arg_types import noise_sigma_m, seed


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=240.0,
                   help="recorded (simulated) seconds, default 240")
    p.add_argument("--out", default="ident_out", help="output directory")
    p.add_argument("--noise", type=noise_sigma_m, default=0.02,
                   help="white-noise sigma (m), 0 < sigma <= 0.1 (as the page's)")
    p.add_argument("--axes", default="xz", choices=("x", "z", "xz"),
                   help="axes to identify: x, z or xz")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--plain-background", action="store_true",
                   help="render without the room (faster)")
    p.add_argument("--seed-timing", action="store_true",
                   help="the seed's timing: one setpoint per camera tick into the robot's "
                        "14 ms latch and the newest report (lower coherence; for comparison)")


def plot_axis(res, model: dict, out: Path) -> list[Path]:
    """One PNG per identified system: magnitude, phase, coherence + fit/model on top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from core.ident.fits import second_order_response

    paths = []
    n = res.numbers
    for name, fr in res.responses.items():
        fig, ax = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
        f = fr.f_hz
        ax[0].semilogx(f, fr.magnitude_db, "-", lw=1, label="measured")
        ax[1].semilogx(f, fr.phase_deg, "-", lw=1, label="measured")
        fit = n.get(name) if name in ("H_robot", "H_camera") else None
        if fit is not None:
            hf = second_order_response(f, fit["wn_hz"], fit["zeta"], fit["delay_s"],
                                       fit["gain"])
            lbl = (f"fit: wn {fit['wn_hz']:.2f} Hz, zeta {fit['zeta']:.2f}, "
                   f"delay {fit['delay_s'] * 1000:.0f} ms")
            ax[0].semilogx(f, 20 * np.log10(np.abs(hf)), "--", label=lbl)
            ax[1].semilogx(f, np.degrees(np.unwrap(np.angle(hf))), "--", label=lbl)
        if name in model:
            hm = model[name]
            ax[0].semilogx(f, 20 * np.log10(np.abs(hm)), ":", label="robot model (robot_model)")
            ax[1].semilogx(f, np.degrees(np.unwrap(np.angle(hm))), ":",
                           label="robot model (robot_model)")
        ax[2].semilogx(f, fr.coherence, "-", lw=1)
        ax[2].axhline(0.9, color="grey", lw=0.5)
        ax[0].set_ylabel("magnitude [dB]")
        ax[1].set_ylabel("phase [deg]")
        ax[2].set_ylabel("coherence [-]")
        ax[2].set_ylim(0, 1.05)
        ax[2].set_xlabel("frequency [Hz]")
        ax[0].legend(fontsize=7)
        ax[0].set_title(f"{name} ({res.axis.upper()})")
        for a in ax:
            a.grid(True, which="both", lw=0.3)
        fig.tight_layout()
        p = out / f"bode_{res.axis}_{name}.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        paths.append(p)
    return paths


def run(args: argparse.Namespace) -> int:
    from core.config import load_config
    from core.ident.experiment import ExperimentSettings, run_simulated
    from core.ident.report import (
        analyse_axis,
        build_report,
        model_responses,
        summary_text,
        write_report,
    )

    cfg = load_config(args.config)
    if not cfg.simulated:  # its report would carry the simulator's delays as this rig's
        raise ValueError(
            f"identify runs the experiment on the simulated rig only; {args.config} drives "
            f"real hardware (camera {cfg.camera.source.type!r}, CAN {cfg.can.interface!r}), "
            "and a real-time experiment on the robot is not built")
    if args.plain_background:
        cfg.sim.camera.render_background = False
    axes = tuple(args.axes)  # "x", "z" or "xz" (argparse's choices)
    # what would refuse the recording after the experiment, refused before it
    from core.ident.spectra import DEFAULT_NPERSEG
    from core.io.atomic import check_writable

    need_s = DEFAULT_NPERSEG / cfg.camera.rate_hz
    if not args.duration >= need_s:
        raise ValueError(f"--duration {args.duration:g} s is shorter than one "
                         f"{DEFAULT_NPERSEG}-sample window ({need_s:.1f} s at "
                         f"{cfg.camera.rate_hz:g} Hz)")
    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise FileExistsError(f"--out {args.out}: exists and is not a directory")
    check_writable(Path(args.out) / "report.json", "--out")
    st = ExperimentSettings(duration_s=args.duration, rate_hz=cfg.camera.rate_hz,
                            noise_sigma_m=args.noise, axes=axes, seed=args.seed,
                            robot_clock=not args.seed_timing)
    t0 = time.perf_counter()
    rec, rig = run_simulated(cfg, st)
    wall = time.perf_counter() - t0
    print(f"identify: {len(rec) / rec.rate_hz:.0f} s simulated in {wall:.1f} s wall "
          f"({len(rec) / rec.rate_hz / wall:.1f}x real time, {rig.frames} frames)",
          file=sys.stderr)
    results = [analyse_axis(rec, a, cfg) for a in axes]
    report = build_report(rec, results, cfg)
    out = Path(args.out)
    write_report(report, out)
    for r in results:
        plot_axis(r, model_responses(cfg, r.responses["H_robot"].f_hz), out)
    print(summary_text(report))
    print(f"wrote {out}/report.json, summary.txt and bode_*.png")
    return 0
