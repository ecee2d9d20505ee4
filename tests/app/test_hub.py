"""app/hub.py: the newest telemetry per client, every event in order, the ack window."""

from __future__ import annotations

import asyncio

import pytest

from app.hub import MAX_EVENTS, WINDOW, Client, TelemetryHub


def test_slow_client_keeps_the_newest_telemetry_fast_client_gets_all():
    async def main():
        hub = TelemetryHub(max_hz=1e6)
        hub.bind(asyncio.get_running_loop())
        slow, fast = hub.add(), hub.add()
        got = []
        for i in range(50):
            hub.publish("telemetry", f"m{i}")
            await asyncio.sleep(0)
            got.append(await fast.get())
        assert got == [f"m{i}" for i in range(50)]
        left = [slow.get_nowait() for _ in range(slow.qsize())]
        assert left == ["m49"]  # only the newest record waits
        assert slow.dropped == 49 and fast.dropped == 0
        assert hub.stats()["dropped"] == 49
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
        items = [c.get_nowait() for _ in range(c.qsize())]
        assert [x for x in items if x.startswith("t")] == ["t0"]
        assert [x for x in items if x.startswith("h")] == [f"h{i}" for i in range(5)]

    asyncio.run(main())


def test_publish_without_clients_or_loop_is_a_no_op():
    hub = TelemetryHub()
    hub.publish("telemetry", "x")  # not bound: nothing happens, nothing raises
    assert hub.published == 0


def test_events_keep_their_order_around_the_newest_telemetry():
    c = Client()
    c.put("telemetry", "t0")
    c.put("hit", "h0")
    c.put("telemetry", "t1")  # replaces t0, queued after h0
    c.put("status", "s0")
    assert [c.get_nowait() for _ in range(c.qsize())] == ["h0", "t1", "s0"]
    assert c.dropped == 1
    with pytest.raises(asyncio.QueueEmpty):
        c.get_nowait()


def test_events_beyond_the_bound_drop_the_oldest_event_not_the_telemetry():
    c = Client()
    c.put("telemetry", "t")
    for i in range(MAX_EVENTS + 3):
        c.put("hit", f"h{i}")
    items = [c.get_nowait() for _ in range(c.qsize())]
    assert items == ["t"] + [f"h{i}" for i in range(3, MAX_EVENTS + 3)]
    assert c.dropped == 3


def test_window_holds_a_windowed_client_until_it_acknowledges():
    async def main():
        c = Client(windowed=True)
        c.sent = WINDOW
        assert not c.window_open()
        waiter = asyncio.create_task(c.wait_window())
        await asyncio.sleep(0.01)
        assert not waiter.done()
        c.ack(1)
        await asyncio.wait_for(waiter, 1.0)
        c.ack(10**9)  # never beyond what was sent
        assert c.acked == WINDOW
        c.ack(0)  # never backwards
        assert c.acked == WINDOW and c.window_open()
        assert Client(windowed=False, sent=10**6).window_open()  # no window without acks

    asyncio.run(main())
