"""Live telemetry: WebSocket /ws/telemetry (every loop message, latest wins per client) and
GET /api/telemetry (the newest telemetry record)."""

from __future__ import annotations

import asyncio
import contextlib
import json

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.responses import Response

from app.routes.deps import SupervisorDep

router = APIRouter(tags=["telemetry"])


@router.get("/api/telemetry", responses={200: {"content": {"application/json": {}}},
                                         204: {"description": "no telemetry yet"}})
def latest(sup: SupervisorDep) -> Response:
    """The newest message as sent on the WebSocket: {type, t_post, data}."""
    raw = sup.latest_telemetry_json
    if raw is None:
        return Response(status_code=204)
    return Response(raw, media_type="application/json")


@router.websocket("/ws/telemetry")
async def ws_telemetry(ws: WebSocket) -> None:
    """Messages are JSON ``{"type": telemetry|hit|status|appliance, "t_post": s, "data"}``;
    ``t_post`` is the loop's ``time.monotonic()`` when it posted the record."""
    hub = ws.app.state.hub
    await ws.accept()
    client = hub.add()
    sup = ws.app.state.supervisor
    if sup.latest_telemetry_json:
        client.queue.put_nowait(sup.latest_telemetry_json)

    async def drain_incoming() -> None:  # notice disconnects; clients send nothing we need
        with contextlib.suppress(WebSocketDisconnect, RuntimeError):
            while True:
                await ws.receive_text()

    reader = asyncio.create_task(drain_incoming())
    try:
        while not reader.done():
            try:
                raw = await asyncio.wait_for(client.queue.get(), timeout=1.0)
            except TimeoutError:
                continue
            await ws.send_text(raw)
            client.sent += 1
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        hub.remove(client)
        reader.cancel()


def appliance_message(status: dict) -> str:
    return json.dumps({"type": "appliance", "t_post": None, "data": status}, default=str)
