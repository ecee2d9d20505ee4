"""app/hub.py: latest-wins fan-out; a slow client loses its oldest messages only."""

from __future__ import annotations

import asyncio

from app.hub import TelemetryHub


def test_slow_client_drops_oldest_fast_client_gets_all():
    async def main():
        hub = TelemetryHub(max_hz=1e6)
        hub.bind(asyncio.get_running_loop())
        slow, fast = hub.add(), hub.add()
        got = []
        for i in range(50):
            hub.publish("telemetry", f"m{i}")
            await asyncio.sleep(0)
            got.append(await fast.queue.get())
        assert got == [f"m{i}" for i in range(50)]
        left = [slow.queue.get_nowait() for _ in range(slow.queue.qsize())]
        assert left == [f"m{i}" for i in range(42, 50)]  # the newest 8
        assert slow.dropped == 42 and fast.dropped == 0
        hub.remove(slow)
        assert hub.stats()["clients"] == 1

    asyncio.run(main())


def test_telemetry_is_thinned_but_events_are_not():
    async def main():
        hub = TelemetryHub(max_hz=10)
        hub.bind(asyncio.get_running_loop())
        c = hub.add()
        for i in range(5):
            hub.publish("telemetry", f"t{i}")
            hub.publish("hit", f"h{i}")
        await asyncio.sleep(0.01)
        items = [c.queue.get_nowait() for _ in range(c.queue.qsize())]
        assert [x for x in items if x.startswith("t")] == ["t0"]
        assert [x for x in items if x.startswith("h")] == [f"h{i}" for i in range(5)]

    asyncio.run(main())


def test_publish_without_clients_or_loop_is_a_no_op():
    hub = TelemetryHub()
    hub.publish("telemetry", "x")  # not bound: nothing happens, nothing raises
    assert hub.published == 0
