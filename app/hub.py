"""Fan-out of loop messages to WebSocket clients: the newest telemetry per client, every
event in order, and a bounded number of messages in flight to each.

The supervisor's reader thread calls ``publish(kind, raw_json)``; the hub hands the message
to the event loop (``call_soon_threadsafe``), which puts it in every client's outbox. An
outbox holds at most one telemetry record, the newest (an older one still waiting is
replaced and counted in ``dropped``), and up to ``MAX_EVENTS`` events (hit, status,
appliance) in order (beyond that the oldest is dropped). Telemetry is thinned per client to
at most ``max_hz``. Nothing here ever slows the reader, the other clients or the loop.

Flow control: a socket's kernel buffers hold seconds of telemetry, so a client that reads
slowly (a tablet on the booth's Wi-Fi) would read old records long after newer ones exist,
and no queue on this side would notice. A client that acknowledges what it has read (the
page sends ``{"ack": n}``, n = messages received on this connection) gets at most
``WINDOW`` unacknowledged messages: while the window is full its outbox keeps only the
newest telemetry, so what it reads next is at most ``WINDOW`` messages old.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import deque
from dataclasses import dataclass, field

#: messages sent to an acknowledging client and not yet acknowledged, at most
WINDOW = 4
#: events (hit, status, appliance) an outbox holds before it drops the oldest
MAX_EVENTS = 32


@dataclass(eq=False)
class Client:
    """One WebSocket client's outbox and its flow-control window."""

    windowed: bool = False  #: acknowledges what it reads (see the module doc)
    last_telemetry: float = 0.0
    sent: int = 0
    acked: int = 0
    dropped: int = 0
    _items: deque = field(default_factory=deque)  # (kind, raw) in arrival order
    _ready: asyncio.Event = field(default_factory=asyncio.Event)
    _acks: asyncio.Event = field(default_factory=asyncio.Event)

    def put(self, kind: str, raw: str) -> None:
        """Queue one message: a telemetry record replaces the one still waiting."""
        telemetry = kind == "telemetry"
        if telemetry or sum(1 for k, _ in self._items if k != "telemetry") >= MAX_EVENTS:
            self._drop_oldest(telemetry)
        self._items.append((kind, raw))
        self._ready.set()

    def _drop_oldest(self, telemetry: bool) -> None:
        """Drop the oldest waiting telemetry record (or event), if there is one."""
        for i, (k, _) in enumerate(self._items):
            if (k == "telemetry") == telemetry:
                del self._items[i]
                self.dropped += 1
                return

    def qsize(self) -> int:
        return len(self._items)

    def get_nowait(self) -> str:
        if not self._items:
            raise asyncio.QueueEmpty
        raw = self._items.popleft()[1]
        if not self._items:
            self._ready.clear()
        return raw

    async def get(self) -> str:
        while not self._items:
            await self._ready.wait()
        return self.get_nowait()

    def ack(self, n: int) -> None:
        """The client has read ``n`` messages of this connection (never more than sent)."""
        n = min(int(n), self.sent)
        if n > self.acked:
            self.acked = n
            self._acks.set()

    def window_open(self) -> bool:
        return not self.windowed or self.sent - self.acked < WINDOW

    async def wait_window(self) -> None:
        while True:
            self._acks.clear()
            if self.window_open():
                return
            await self._acks.wait()


class TelemetryHub:
    def __init__(self, max_hz: float = 60.0):
        self.min_interval_s = 1.0 / max_hz
        self.clients: set[Client] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self.published = 0
        self.dropped_total = 0

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    def publish(self, kind: str, raw: str) -> None:
        """Thread-safe; never blocks."""
        loop = self._loop
        if loop is None or not self.clients or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(self._fanout, kind, raw)

    def _fanout(self, kind: str, raw: str) -> None:
        self.published += 1
        now = time.monotonic()
        for c in list(self.clients):
            if kind == "telemetry":
                if now - c.last_telemetry < self.min_interval_s:
                    continue
                c.last_telemetry = now
            before = c.dropped
            c.put(kind, raw)
            self.dropped_total += c.dropped - before

    def add(self, windowed: bool = False) -> Client:
        c = Client(windowed=windowed)
        self.clients.add(c)
        return c

    def remove(self, c: Client) -> None:
        self.clients.discard(c)

    def stats(self) -> dict:
        return {"clients": len(self.clients), "published": self.published,
                "dropped": self.dropped_total}
