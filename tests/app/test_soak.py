"""Soak: the appliance plays on the simulated rig (real runtime, prediction mode) with
browsers connected - WebSocket telemetry clients and an MJPEG viewer - for PONGBOT_SOAK_S
seconds (default 120 s, the CI version; ``make soak`` runs the long version). Prints memory growth,
loop overruns and dropped telemetry; asserts no crash (no restart, loop alive, telemetry
flowing to the end) and bounded memory."""

from __future__ import annotations

import os
import threading
import time
import urllib.request

import pytest
from app_helpers import ServedApp, free_port, make_settings, wait_for

from app.api import create_app
from core.config import load_config

SOAK_S = float(os.environ.get("PONGBOT_SOAK_S", "120"))
#: RSS growth allowed over the soak (MiB): generous for CPython's allocator warming up,
#: far below what a per-frame leak (50 Hz x minutes) produces
MAX_GROWTH_MB = 40.0 + 0.05 * SOAK_S


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def ws_client(url: str, stop: threading.Event, counts: dict, key: str) -> None:
    from websockets.sync.client import connect

    with connect(url, max_size=2**22) as ws:
        while not stop.is_set():
            try:
                raw = ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            if raw.startswith('{"type":"telemetry"'):
                counts[key] = counts.get(key, 0) + 1


def mjpeg_viewer(url: str, stop: threading.Event, counts: dict) -> None:
    with urllib.request.urlopen(url, timeout=10) as r:
        while not stop.is_set():
            chunk = r.read(65536)
            if not chunk:
                break
            counts["mjpeg_frames"] = counts.get("mjpeg_frames", 0) + chunk.count(b"--frame")


@pytest.mark.slow
def test_soak(tmp_path):
    app = create_app(make_settings(tmp_path, scene=True, viser_port=free_port()),
                     load_config())
    with ServedApp(app) as served:
        sup = app.state.supervisor
        wait_for(lambda: sup.latest_telemetry is not None, 60)
        r = urllib.request.Request(f"{served.url}/api/mode", method="PUT",
                                   data=b'{"mode": "kalman"}',
                                   headers={"Content-Type": "application/json",
                                            "X-Operator-Token": app.state.settings
                                            .operator_token})
        assert urllib.request.urlopen(r, timeout=10).status == 200
        stop = threading.Event()
        counts: dict = {}
        ws_url = served.url.replace("http", "ws") + "/ws/telemetry"
        threads = [threading.Thread(target=ws_client, args=(ws_url, stop, counts, f"ws{i}"),
                                    daemon=True) for i in range(3)]
        threads.append(threading.Thread(target=mjpeg_viewer, daemon=True, args=(
            f"{served.url}/api/preview.mjpg", stop, counts)))
        for t in threads:
            t.start()
        time.sleep(min(5.0, SOAK_S / 4))  # warm-up: imports, allocator, first balls
        pid = sup.status()["process"]["pid"]
        loop0, main0 = rss_mb(pid), rss_mb(os.getpid())
        st0 = sup.latest_status
        drop0 = sup.channel.loop_dropped
        tel0 = sup.channel.telemetry_received
        t0 = time.monotonic()
        samples = []
        while time.monotonic() - t0 < SOAK_S:
            time.sleep(min(5.0, SOAK_S / 6))
            proc = sup.status()["process"]
            assert proc["alive"] and proc["pid"] == pid and sup.restarts == 0, (
                f"the loop process died or restarted: {sup.last_exit}; {sup.last_fault}")
            samples.append(round(rss_mb(pid), 1))
        elapsed = time.monotonic() - t0
        st1 = sup.latest_status
        loop1, main1 = rss_mb(pid), rss_mb(os.getpid())
        tel = sup.channel.telemetry_received - tel0
        stop.set()
        for t in threads:
            t.join(5)
        hits = sup.hits.summary()
        print(f"\nsoak {elapsed:.0f} s on '{app.state.supervisor.config.name}': "
              f"{tel / elapsed:.1f} Hz telemetry, balls {hits['balls']}, hits {hits['hits']}")
        print(f"  loop RSS {loop0:.1f} -> {loop1:.1f} MiB ({loop1 - loop0:+.1f}); samples "
              f"{samples}; main RSS {main0:.1f} -> {main1:.1f} MiB ({main1 - main0:+.1f})")
        print(f"  loop overruns {st0.overruns if st0 else '?'} -> "
              f"{st1.overruns if st1 else '?'}; frames {st1.frames if st1 else '?'}")
        print(f"  dropped telemetry: in the loop {sup.channel.loop_dropped - drop0}, "
              f"per WebSocket client {app.state.hub.dropped_total}; clients received "
              f"{ {k: v for k, v in counts.items()} }")
        assert sup.restarts == 0 and sup.state == "running"
        assert app.state.scene.updates > 5 * elapsed  # the 3-D scene kept up too
        assert tel / elapsed > 10  # telemetry kept flowing
        assert all(counts.get(f"ws{i}", 0) > 5 * elapsed for i in range(3))
        assert counts.get("mjpeg_frames", 0) > 0
        assert loop1 - loop0 < MAX_GROWTH_MB, f"loop RSS grew {loop1 - loop0:.1f} MiB"
        assert main1 - main0 < MAX_GROWTH_MB, f"main RSS grew {main1 - main0:.1f} MiB"
