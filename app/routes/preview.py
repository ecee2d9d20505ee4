"""Live preview with the vision overlays: GET /api/preview.mjpg (multipart MJPEG stream) and
GET /api/preview.jpg (one frame)."""

from __future__ import annotations

import asyncio
from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response, StreamingResponse

from app.preview import mjpeg_part, placeholder_jpeg
from app.routes.deps import SupervisorDep

router = APIRouter(prefix="/api", tags=["preview"])


def _frame(request: Request) -> tuple[int, bytes]:
    sup = request.app.state.supervisor
    sup.want_preview()
    got = request.app.state.mjpeg.latest()
    if got is None:
        return -1, placeholder_jpeg(f"loop {sup.state}: waiting for frames")
    return got


@router.get("/preview.jpg", response_class=Response,
            responses={200: {"content": {"image/jpeg": {}}}})
async def snapshot(request: Request, _sup: SupervisorDep) -> Response:
    seq, jpeg = await asyncio.to_thread(_frame, request)
    return Response(jpeg, media_type="image/jpeg", headers={"X-Frame-Seq": str(seq),
                                                            "Cache-Control": "no-store"})


@router.get("/preview.mjpg", response_class=StreamingResponse,
            responses={200: {"content": {"multipart/x-mixed-replace; boundary=frame": {}}}})
async def stream(request: Request, _sup: SupervisorDep,
                 max_frames: Annotated[int | None, Query(ge=1)] = None) -> StreamingResponse:
    """Newest frame wins: a slow viewer skips frames; the loop never waits for it."""
    period = 1.0 / request.app.state.settings.preview_hz

    async def frames():
        last, n = None, 0
        while max_frames is None or n < max_frames:
            if await request.is_disconnected():
                break
            seq, jpeg = await asyncio.to_thread(_frame, request)
            if seq != last or seq < 0:
                last = seq
                n += 1
                yield mjpeg_part(jpeg)
            await asyncio.sleep(period if seq >= 0 else 0.5)

    return StreamingResponse(frames(), media_type="multipart/x-mixed-replace; boundary=frame",
                             headers={"Cache-Control": "no-store"})
