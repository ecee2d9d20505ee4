"""``pongbot bench telemetry``: the appliance's telemetry path and what browsers cost the loop.

Runs the real appliance (supervisor + loop process on the configured rig, FastAPI served by
uvicorn on a free port, no 3-D scene) and measures:

* **latency loop -> client**: WebSocket clients in a separate process stamp every telemetry
  message on arrival; latency = t_arrival - t_post, where t_post is the loop process's
  ``time.monotonic()`` when it handed the record to its outbox (CLOCK_MONOTONIC is
  system-wide, so the two stamps compare directly). Target p95 <= 100 ms.
* **frame budget with 5 clients vs none**: the loop's own per-frame work
  (``timings_ms["frame_to_can"]``: frame in -> setpoint on the bus) collected from every
  telemetry record, in alternating phases without clients and with 5 connected clients
  (A/B/A/B... so machine noise hits both alike). ratio = mean(5 clients) / mean(none);
  target within 5 % (ratio <= 1.05). This is the in-run baseline.
* **loop process resident memory** (RSS, MiB) at the end, and telemetry dropped on the way.

Nothing is asserted: the figures are printed (and returned) for the report.
"""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing as mp
import statistics
import threading
import time

import numpy as np

from core.config import RigConfig


def _clients_main(url: str, n: int, duration_s: float, out) -> None:
    """Process entry: n WebSocket clients for duration_s; put their latencies (ms) in out."""
    import websockets

    async def one(lat: list) -> None:
        async with websockets.connect(url, max_size=2**22) as ws:
            end = time.monotonic() + duration_s
            while time.monotonic() < end:
                try:
                    raw = await asyncio.wait_for(ws.recv(), timeout=1.0)
                except TimeoutError:
                    continue
                now = time.monotonic()
                # the envelope starts {"type":"telemetry","t_post":<s>,...}: read just that
                # (a browser sits on another machine; here the clients share the loop's CPU,
                # so they stay as cheap as a client can be)
                head = raw[:64]
                if head.startswith('{"type":"telemetry","t_post":'):
                    t_post = float(head[29:head.index(",", 29)])
                    lat.append((now - t_post) * 1e3)

    async def main() -> list:
        lats: list[list] = [[] for _ in range(n)]
        await asyncio.gather(*(one(x) for x in lats))
        return lats

    out.put(asyncio.run(main()))


def run(cfg: RigConfig, quick: bool) -> dict:
    import uvicorn

    from app.api import create_app
    from app.settings import Settings

    phase_s = 4.0 if quick else 10.0
    pairs = 2 if quick else 3
    n_clients = 5
    import socket
    import tempfile

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    tmp = tempfile.mkdtemp(prefix="pongbot-bench-")
    settings = Settings(operator_token="bench-token-not-for-use", data_dir=tmp, scene=False,
                        port=port, dev_mode=True).resolved(cfg)
    app = create_app(settings, cfg)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port,
                                           log_level="warning", ws_ping_interval=None))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    end = time.monotonic() + 60
    while not server.started and time.monotonic() < end:
        time.sleep(0.05)
    sup = app.state.supervisor
    while sup.latest_telemetry is None and time.monotonic() < end:
        time.sleep(0.05)
    if sup.latest_telemetry is None:
        server.should_exit = True
        th.join(10)
        raise RuntimeError(f"bench telemetry: the loop produced no telemetry ({sup.status()})")
    time.sleep(1.0)  # settle

    current: list[float] = []
    lock = threading.Lock()

    def collect(kind, _raw, rec) -> None:
        if kind == "telemetry" and "frame_to_can" in rec.timings_ms:
            with lock:
                current.append(rec.timings_ms["frame_to_can"])

    sup.subscribe(collect)
    ctx = mp.get_context("spawn")
    phases: dict[str, list[float]] = {"none": [], "clients": []}
    frames = {"none": 0, "clients": 0}
    latencies: list[float] = []
    per_phase_fps: dict[str, list[float]] = {"none": [], "clients": []}
    dropped0 = sup.channel.loop_dropped
    url = f"ws://127.0.0.1:{port}/ws/telemetry"
    try:
        for _ in range(pairs):
            for phase in ("none", "clients"):
                proc = q = None
                if phase == "clients":
                    q = ctx.Queue()
                    proc = ctx.Process(target=_clients_main,
                                       args=(url, n_clients, phase_s + 1.0, q), daemon=True)
                    proc.start()
                    t_wait = time.monotonic() + 20
                    while len(app.state.hub.clients) < n_clients and time.monotonic() < t_wait:
                        time.sleep(0.05)
                with lock:
                    current.clear()
                t0 = time.monotonic()
                time.sleep(phase_s)
                with lock:
                    got = list(current)
                per_phase_fps[phase].append(len(got) / (time.monotonic() - t0))
                phases[phase].extend(got)
                frames[phase] += len(got)
                if proc is not None:
                    with contextlib.suppress(Exception):
                        for lat in q.get(timeout=30):
                            latencies.extend(lat)
                    proc.join(10)
                    t_wait = time.monotonic() + 10
                    while app.state.hub.clients and time.monotonic() < t_wait:
                        time.sleep(0.05)
        status = sup.status()
    finally:
        sup.unsubscribe(collect)
        server.should_exit = True
        th.join(20)

    def stats(a: list[float]) -> dict:
        if not a:
            return {"n": 0}
        x = np.asarray(a)
        return {"n": int(x.size), "mean_ms": float(x.mean()),
                "median_ms": float(np.median(x)), "p95_ms": float(np.percentile(x, 95))}

    none, cli = stats(phases["none"]), stats(phases["clients"])
    lat = stats(latencies)
    res = {
        "clients": n_clients,
        "phase_s": phase_s,
        "pairs": pairs,
        "latency_loop_to_client": lat,
        "latency_target_p95_ms": 100.0,
        "frame_budget_none": none,
        "frame_budget_5_clients": cli,
        "ratio_mean_5_clients_vs_none": (cli["mean_ms"] / none["mean_ms"])
        if none.get("n") and cli.get("n") else None,
        "ratio_median_5_clients_vs_none": (cli["median_ms"] / none["median_ms"])
        if none.get("n") and cli.get("n") else None,
        "telemetry_hz_none": statistics.fmean(per_phase_fps["none"]),
        "telemetry_hz_clients": statistics.fmean(per_phase_fps["clients"]),
        "loop_rss_mb": status["channel"]["loop_rss_mb"],
        "loop_rss_mb_runtime": (status["loop"] or {}).get("rss_mb"),
        "telemetry_dropped_in_loop": status["channel"]["loop_dropped"] - dropped0,
        "ws_dropped": app.state.hub.dropped_total,
        "loop_overruns": (status["loop"] or {}).get("overruns"),
        "loop_nice": status["process"].get("nice"),
    }
    print(f"  rig {cfg.name}: {res['telemetry_hz_none']:.1f} Hz telemetry (no clients), "
          f"{res['telemetry_hz_clients']:.1f} Hz (5 clients)")
    if lat.get("n"):
        print(f"  latency loop -> client: median {lat['median_ms']:.1f} ms, "
              f"p95 {lat['p95_ms']:.1f} ms (target <= 100 ms), n={lat['n']}")
    if res["ratio_mean_5_clients_vs_none"] is not None:
        print(f"  frame budget (frame -> CAN): none mean {none['mean_ms']:.2f} ms / "
              f"median {none['median_ms']:.2f}; 5 clients mean {cli['mean_ms']:.2f} ms / "
              f"median {cli['median_ms']:.2f}")
        print(f"  ratio 5 clients / none: mean {res['ratio_mean_5_clients_vs_none']:.3f}, "
              f"median {res['ratio_median_5_clients_vs_none']:.3f} (target <= 1.05)")
    print(f"  loop process nice {res['loop_nice']} (raised when allowed: PONGBOT_LOOP_PRIORITY)")
    print(f"  loop process RSS {res['loop_rss_mb']:.1f} MiB; telemetry dropped in the loop "
          f"{res['telemetry_dropped_in_loop']}, per-client drops {res['ws_dropped']}")
    return res
