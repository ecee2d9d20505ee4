"""Debug overlay for the operator's live preview: an annotated copy of the camera image.

Drawn: classified pixels (magenta tint; from the last mask, decimated or ROI), the ROI box
(yellow), every candidate pixel set (thin cyan box), every trace (polyline, green when
eligible for focus, grey otherwise, with its chi-square), the focus (red circle of the
ball's equivalent radius) and, when given, the estimated position (text, metres).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from core.vision.tracer import Candidate, TracerResult


def draw_overlay(
    image: np.ndarray,
    mask_info: tuple[np.ndarray, tuple[int, int], int] | None,
    candidates: list[Candidate],
    result: TracerResult | None,
    focus=None,
    roi_box: tuple[int, int, int, int] | None = None,
    xyz_camera: np.ndarray | None = None,
    to_image: Callable[[float, float, float], tuple[float, float]] | None = None,
) -> np.ndarray:
    """Annotated BGR copy of ``image`` (never modifies the input). ``to_image(col, row,
    m00)``: where a trace point (kept as seen from the tracer's reference lens position)
    lies in this image (the pipeline's lens-motion mapping); None: as stored."""
    def place(p) -> tuple[float, float]:
        return (p.col, p.row) if to_image is None else to_image(p.col, p.row, p.m00)

    out = image.copy()
    h, w = out.shape[:2]
    if mask_info is not None:
        mask, (c0, r0), step = mask_info
        if step > 1:
            big = cv2.resize(mask, (mask.shape[1] * step, mask.shape[0] * step),
                             interpolation=cv2.INTER_NEAREST)[: h - r0, : w - c0]
        else:
            big = mask
        hh, ww = big.shape[:2]
        sel = out[r0:r0 + hh, c0:c0 + ww]
        on = big > 0
        sel[on] = (0.5 * sel[on] + 0.5 * np.array([255, 0, 255])).astype(np.uint8)
    if roi_box is not None:
        c0, c1, r0, r1 = roi_box
        cv2.rectangle(out, (c0, r0), (c1 - 1, r1 - 1), (0, 255, 255), 1)
    for c in candidates:
        b = getattr(c.ref, "blob", None)
        if b is not None:
            cv2.rectangle(out, (b.col_min, b.row_min), (b.col_max, b.row_max), (255, 255, 0), 1)
    if result is not None:
        for tr in result.traces:
            pts = np.array([place(p) for p in tr.points], np.float64)
            if len(pts) >= 2:
                colour = (0, 200, 0) if tr.eligible else (150, 150, 150)
                cv2.polylines(out, [np.rint(pts).astype(np.int32)], False, colour, 1)
            if math.isfinite(tr.chi2):
                pc, pr = place(tr.last)
                cv2.putText(out, f"{tr.id}:{tr.chi2:.1f}", (int(pc) + 6, int(pr) - 6),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1)
    if focus is not None:
        f = focus.features
        rad = max(2, round(math.sqrt(f.m00 / math.pi)))
        cv2.circle(out, (round(f.col_c), round(f.row_c)), rad, (0, 0, 255), 2)
        txt = f"focus #{focus.trace_id} chi2 {focus.chi2:.2f}"
        if xyz_camera is not None:
            x, y, z = (float(v) for v in xyz_camera)
            txt += f"  X {x:+.2f} Y {y:.2f} Z {z:+.2f} m"
        cv2.putText(out, txt, (8, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 255), 1)
    return out
