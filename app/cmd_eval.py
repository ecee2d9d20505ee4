"""``pongbot eval TRACKS.csv --mode M [--mode M ...]``: replay track files through the full
chain on simulated time, score the hits and print the summary (``core.eval``)."""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

from app.arg_types import seed
from core.config import load_config
from core.eval import (
    EVAL_MODES,
    SESSION_SHOTS,
    evaluate,
    format_summary,
    progress_bar,
    report_json,
    summarize,
)
from core.io.atomic import atomic_write_text, check_writable
from core.io.tracks import read_tracks
from core.telemetry import Mode


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("tracks", help="track file (SPEC section 9 CSV: track_id,t,x,y,z)")
    p.add_argument("--mode", action="append", choices=[m.value for m in EVAL_MODES],
                   help="mode to evaluate (repeatable; default: all four)")
    p.add_argument("--seed", type=seed, default=0, help="render/noise seed (deterministic)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes")
    p.add_argument("--limit", type=int, default=None, help="only the first N tracks")
    p.add_argument("--session", type=int, default=SESSION_SHOTS, metavar="N",
                   help="shots played in a row on one table: what the product learns about "
                        "the table (the EKF's bounce) carries from shot to shot within a "
                        "session; 1 = every shot alone")
    p.add_argument("--json", dest="json_out", default=None, help="write all results here")
    p.add_argument("--plots", default=None, help="write PNG plots into this directory")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    tracks = read_tracks(args.tracks)  # TrackFileError names the line and the reason
    if args.limit is not None:
        if args.limit < 1:
            raise ValueError("--limit must be at least 1")
        tracks = tracks[: args.limit]
    if args.jobs < 1:
        raise ValueError("--jobs must be at least 1")
    if args.session < 1:
        raise ValueError("--session must be at least 1 shot")
    if args.json_out:  # found out now, not after the whole run
        check_writable(args.json_out, "--json")
    if args.plots:
        check_writable(Path(args.plots) / "probe.png", "--plots")
    modes = [Mode(m) for m in (args.mode or [m.value for m in EVAL_MODES])]
    modes = list(dict.fromkeys(modes))
    print(f"eval: {len(tracks)} track(s) from {args.tracks}, modes "
          f"{', '.join(m.value for m in modes)}, seed {args.seed}, {args.jobs} job(s), "
          f"sessions of {args.session} shot(s)", file=sys.stderr)
    rep = evaluate(cfg, tracks, modes, seed=args.seed, jobs=args.jobs,
                   progress=None if args.quiet else progress_bar(),
                   session_shots=args.session)
    summary = summarize(rep)
    print(format_summary(summary))
    if args.json_out:
        atomic_write_text(args.json_out, json.dumps(report_json(rep), indent=1))
        print(f"results written to {args.json_out}")
    if args.plots:
        for p in write_plots(rep, args.plots):
            print(f"plot: {p}")
    failed = sum(d["timed_out"] for d in summary["modes"].values())
    if failed:  # the figures count them as misses: say so in the exit code too
        print(f"eval: {failed} run(s) failed (see above); they are counted as misses",
              file=sys.stderr)
        return 1
    return 0


def write_plots(rep, out_dir: str | Path, n_examples: int = 4) -> list[Path]:
    """PNGs: prediction error against time to impact per mode, and example tracks with
    their predicted impacts (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    edges = np.arange(0.0, 0.72, 0.04)
    fig, ax = plt.subplots(figsize=(8, 5))
    for m in rep.modes:
        errs = [e for r in rep.results[m] if r.reachable for e in r.pred_errors]
        if not errs:
            continue
        a = np.array(errs)
        tti, err = a[:, 0], np.hypot(a[:, 1], a[:, 2])
        mid, med, q1, q3 = [], [], [], []
        for lo, hi in itertools.pairwise(edges):
            sel = err[(tti >= lo) & (tti < hi)]
            if sel.size >= 3:
                mid.append((lo + hi) / 2)
                med.append(np.median(sel))
                q1.append(np.percentile(sel, 25))
                q3.append(np.percentile(sel, 75))
        if mid:
            ax.plot(mid, med, marker="o", label=m)
            ax.fill_between(mid, q1, q3, alpha=0.15)
    ax.axhline(0.10, color="k", ls=":", lw=1, label="paddle half-size")
    ax.set_xlabel("time before impact t* - t (s)")
    ax.set_ylabel("impact-point error |(dx, dz)| (m), median and IQR")
    ax.set_yscale("log")
    ax.invert_xaxis()
    ax.legend()
    ax.set_title("Impact-prediction error against time to impact")
    p = out / "prediction_error_vs_time.png"
    fig.savefig(p, dpi=110, bbox_inches="tight")
    plt.close(fig)
    paths.append(p)

    first = rep.modes[0]
    ex = [r for r in rep.results[first] if r.reachable and r.pred_errors][:n_examples]
    if ex:
        fig, axes = plt.subplots(len(ex), 2, figsize=(11, 3.2 * len(ex)), squeeze=False)
        for row, r0 in zip(axes, ex, strict=True):
            for m in rep.modes:
                r = next(x for x in rep.results[m] if x.track_id == r0.track_id)
                if r.pred_errors:
                    a = np.array(r.pred_errors)
                    row[0].plot(r.x_cross_m + a[:, 1], r.z_cross_m + a[:, 2], marker=".",
                                label=f"{m} ({'hit' if r.hit else 'miss'})")
                    row[1].plot(a[:, 0], np.hypot(a[:, 1], a[:, 2]), marker=".", label=m)
            row[0].plot([r0.x_cross_m], [r0.z_cross_m], "k*", ms=14, label="true impact")
            h = 0.1
            row[0].add_patch(plt.Rectangle((r0.x_cross_m - h, r0.z_cross_m - h), 2 * h, 2 * h,
                                           fill=False, ls="--", color="k"))
            row[0].set_title(f"track {r0.track_id}: predicted impacts (x, z)")
            row[0].set_xlabel("x (m)")
            row[0].set_ylabel("z (m)")
            row[0].legend(fontsize=7)
            row[1].set_title("error vs time to impact")
            row[1].set_xlabel("t* - t (s)")
            row[1].set_ylabel("|error| (m)")
            row[1].invert_xaxis()
            row[1].set_yscale("log")
        fig.tight_layout()
        p = out / "example_tracks.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)
    return paths
