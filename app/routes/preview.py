"""Live preview with the vision overlays: GET /api/preview.mjpg (multipart MJPEG stream) and
GET /api/preview.jpg (one frame); GET /api/frame.png the camera's own image, lossless and
without overlays, for calibrating a real rig (``pongbot calibrate ... --image``)."""

from __future__ import annotations

import asyncio
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request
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
            # (the server is stopping: an endless response would hold the shutdown up)
            if getattr(request.app.state, "stopping", False) or await request.is_disconnected():
                break
            seq, jpeg = await asyncio.to_thread(_frame, request)
            if seq != last or seq < 0:
                last = seq
                n += 1
                yield mjpeg_part(jpeg)
            await asyncio.sleep(period if seq >= 0 else 0.5)

    return StreamingResponse(frames(), media_type="multipart/x-mixed-replace; boundary=frame",
                             headers={"Cache-Control": "no-store"})


@router.get("/frame.png", response_class=Response,
            responses={200: {"content": {"image/png": {}}},
                       503: {"description": "the loop delivers no camera frame"}})
async def camera_frame(request: Request, sup: SupervisorDep) -> Response:
    """The camera's newest image as it came (PNG, full size, no vision overlays), captured
    after the request: what the calibration procedures take on a rig with real hardware.
    (For about a second the preview shows it too, without its overlays.) Its
    ``X-Frame-Id`` names it to the colour procedure (``frame_id``), which then trains on
    this very image (the 4 newest handed out are kept)."""
    import cv2

    img = await asyncio.to_thread(sup.snapshot)
    if img is None:
        loop = (sup.latest_status.camera_state if sup.latest_status is not None
                else "unknown")
        raise HTTPException(503, detail=f"no camera frame within 2 s (loop {sup.state}, "
                                        f"camera {loop})")
    ok, png = cv2.imencode(".png", img)
    if not ok:
        raise HTTPException(500, detail="the frame could not be encoded as PNG")
    frame_id = request.app.state.stills.keep(img)
    return Response(png.tobytes(), media_type="image/png",
                    headers={"Cache-Control": "no-store", "X-Frame-Id": frame_id})
