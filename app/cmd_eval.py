"""``pongbot eval TRACKS.csv --mode M [--mode M ...]``: replay track files through the full
chain on simulated time, score the hits and print the summary (``core.eval``)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from core.config import load_config
from core.eval import EVAL_MODES, evaluate, format_summary, progress_bar, report_json, summarize
from core.io.tracks import read_tracks
from core.telemetry import Mode


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("tracks", help="track file (SPEC section 9 CSV: track_id,t,x,y,z)")
    p.add_argument("--mode", action="append", choices=[m.value for m in EVAL_MODES],
                   help="mode to evaluate (repeatable; default: all four)")
    p.add_argument("--seed", type=int, default=0, help="render/noise seed (deterministic)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes")
    p.add_argument("--limit", type=int, default=None, help="only the first N tracks")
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
    modes = [Mode(m) for m in (args.mode or [m.value for m in EVAL_MODES])]
    modes = list(dict.fromkeys(modes))
    print(f"eval: {len(tracks)} track(s) from {args.tracks}, modes "
          f"{', '.join(m.value for m in modes)}, seed {args.seed}, {args.jobs} job(s)",
          file=sys.stderr)
    rep = evaluate(cfg, tracks, modes, seed=args.seed, jobs=args.jobs,
                   progress=None if args.quiet else progress_bar())
    summary = summarize(rep)
    print(format_summary(summary))
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(report_json(rep), indent=1))
        print(f"results written to {args.json_out}")
    if args.plots:
        from core.eval_plots import write_plots

        for p in write_plots(rep, cfg, args.plots):
            print(f"plot: {p}")
    return 0
