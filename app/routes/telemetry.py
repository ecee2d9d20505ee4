"""Live telemetry: WebSocket /ws/telemetry (every loop message, latest wins per client) and
GET /api/telemetry (the newest telemetry record)."""

from __future__ import annotations

import asyncio
import contextlib
import json

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.responses import Response
from pydantic import TypeAdapter, ValidationError

from app.hub import Client
from app.routes.deps import SupervisorDep
from core.io import json_text

router = APIRouter(tags=["telemetry"])


@router.get("/api/telemetry", responses={200: {"content": {"application/json": {}}},
                                         204: {"description": "no telemetry yet"}})
def latest(sup: SupervisorDep) -> Response:
    """The newest message as sent on the WebSocket: {type, t_post, data}."""
    raw = sup.latest_telemetry_json
    if raw is None:
        return Response(status_code=204)
    return Response(raw, media_type="application/json")


#: the query's ack as FastAPI reads a bool (1/0, true/false, yes/no, on/off, ...)
_FLAG = TypeAdapter(bool)


@router.websocket("/ws/telemetry")
async def ws_telemetry(ws: WebSocket, ack: str = "0") -> None:
    """Messages are JSON ``{"type": telemetry|hit|status|appliance, "t_post": s, "data"}``;
    ``t_post`` is the loop's ``time.monotonic()`` when it posted the record.

    ``?ack=1``: the client acknowledges what it has read by sending ``{"ack": n}`` (n =
    messages received on this connection) and gets at most ``app.hub.WINDOW`` messages
    ahead of its acknowledgements, so a slow reader reads fresh telemetry, not a backlog.
    Anything else it sends is answered with ``{"type": "error", "data": {"error": ...}}``.
    A bad ``ack`` closes the connection with code 1008 and the reason (a refused handshake
    would be a bare HTTP 403, which reads as a missing permission)."""
    hub = ws.app.state.hub
    await ws.accept()
    try:
        windowed = _FLAG.validate_python(ack)
    except ValidationError:
        # (a close reason is at most 123 bytes: the value in ASCII, cut to 60 characters)
        await ws.close(code=1008, reason=f"ack={ascii(ack)[:60]}: expected 1 or 0 (true / "
                                         "false)")
        return
    client = hub.add(windowed=windowed)
    sup = ws.app.state.supervisor
    if sup.latest_telemetry_json:
        client.put("telemetry", sup.latest_telemetry_json)

    async def drain_incoming() -> None:  # acknowledgements; notices disconnects
        with contextlib.suppress(WebSocketDisconnect, RuntimeError):
            while True:
                # receive(), not receive_text(): that raises KeyError on a binary frame,
                # which would end this reader and drop the client
                msg = await ws.receive()
                if msg["type"] == "websocket.disconnect":
                    return
                text = msg.get("text")
                problem = BINARY_FRAME if text is None else read_ack(text, client)
                if problem:  # answered in order with the rest (one sender per socket)
                    client.put("error", json.dumps(
                        {"type": "error", "t_post": None, "data": {"error": problem}}))

    reader = asyncio.create_task(drain_incoming())
    try:
        while not reader.done():
            try:
                await asyncio.wait_for(client.wait_window(), timeout=1.0)
                raw = await asyncio.wait_for(client.get(), timeout=1.0)
            except TimeoutError:
                continue
            await ws.send_text(raw)
            client.sent += 1
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        hub.remove(client)
        reader.cancel()


#: the answer to a binary frame (acknowledgements are text frames)
BINARY_FRAME = "expected a text frame with JSON {\"ack\": n}, not a binary frame"


def read_ack(text: str, client: Client) -> str | None:
    """Apply one ``{"ack": n}`` message to ``client``; the problem with it, if any."""
    try:
        msg = json_text.loads(text)
    except ValueError:
        return "expected JSON {\"ack\": n}"
    n = msg.get("ack") if isinstance(msg, dict) and set(msg) == {"ack"} else None
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        return "expected {\"ack\": n} with n a non-negative integer"
    if not client.windowed:
        return "acknowledgements need ?ack=1 on the connection"
    client.ack(n)
    return None


def appliance_message(status: dict) -> str:
    return json.dumps({"type": "appliance", "t_post": None, "data": status}, default=str)
