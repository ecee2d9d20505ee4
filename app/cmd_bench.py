"""``pongbot bench NAME [--quick] [--json OUT]``: run one benchmark, or ``all``.

Benchmarks live in ``app/bench/<name>.py`` and are listed in ``BENCHES``.
"""

from __future__ import annotations

import argparse
import importlib
import json

from core.config import load_config
from core.io.atomic import atomic_write_text, check_writable

BENCHES: dict[str, str] = {
    "render": "app.bench.render",
    "vision": "app.bench.vision",
    "can": "app.bench.can",
    "loop": "app.bench.loop",
    "telemetry": "app.bench.telemetry",
    "predict": "app.bench.predict",
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", choices=[*BENCHES, "all"], help="which benchmark")
    p.add_argument("--quick", action="store_true", help="fewer repetitions (for tests/CI)")
    p.add_argument("--json", dest="json_out", default=None, help="also write results here")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    if args.json_out:  # found out now, not after the benchmarks ran
        check_writable(args.json_out, "--json")
    names = list(BENCHES) if args.name == "all" else [args.name]
    results = {}
    for name in names:
        mod = importlib.import_module(BENCHES[name])
        print(f"== bench {name} ==")
        results[name] = mod.run(cfg, quick=args.quick)
    if args.json_out:
        atomic_write_text(args.json_out, json.dumps(results, indent=2, default=float))
    return 0
