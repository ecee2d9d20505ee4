"""Fan-out of loop messages to WebSocket clients, "latest wins" per client.

The supervisor's reader thread calls ``publish(kind, raw_json)``; the hub hands the message
to the event loop (``call_soon_threadsafe``) which puts it in every client's small queue.
A client that cannot keep up loses its *oldest* queued messages (counted in ``dropped``),
never slows the reader, the other clients or the loop process. Telemetry is thinned per
client to at most ``max_hz``.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from dataclasses import dataclass, field


@dataclass(eq=False)
class Client:
    queue: asyncio.Queue = field(default_factory=lambda: asyncio.Queue(maxsize=8))
    last_telemetry: float = 0.0
    sent: int = 0
    dropped: int = 0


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
            if c.queue.full():
                with contextlib.suppress(asyncio.QueueEmpty):
                    c.queue.get_nowait()
                c.dropped += 1
                self.dropped_total += 1
            c.queue.put_nowait(raw)

    def add(self) -> Client:
        c = Client()
        self.clients.add(c)
        return c

    def remove(self, c: Client) -> None:
        self.clients.discard(c)

    def stats(self) -> dict:
        return {"clients": len(self.clients), "published": self.published,
                "dropped": self.dropped_total}
