"""Debug overlay: annotations drawn on a copy."""

from __future__ import annotations

import numpy as np

from core.frames import BallFeatures
from core.vision.blobs import Blob
from core.vision.overlay import draw_overlay
from core.vision.pipeline import FocusResult, _Ref
from core.vision.tracer import Candidate, Trace, TracePoint, TracerResult


def test_overlay_draws_mask_boxes_traces_focus_and_position():
    img = np.full((120, 160, 3), 100, np.uint8)
    mask = np.zeros((60, 80), np.uint8)
    mask[10:15, 10:15] = 255
    blob = Blob(100.0, 50.0, 40.0, 45, 55, 35, 45)
    cand = Candidate(50.0, 40.0, 100.0, _Ref(blob, None))
    tr = Trace(id=3, points=[TracePoint(0.0, 40.0, 30.0, 90.0), TracePoint(0.02, 50.0, 40.0,
                                                                         100.0)])
    tr.chi2, tr.eligible = 0.4, True
    res = TracerResult(focus=tr, point=tr.last, traces=(tr,))
    focus = FocusResult(BallFeatures(100.0, 50.0, 40.0, 10.0, 10.0), 3, 0.4, 2, True, 0.02)
    out = draw_overlay(img, (mask, (0, 0), 2), [cand], res, focus, (30, 70, 20, 60),
                       np.array([0.1, 2.0, -0.05]))
    assert out.shape == img.shape and (img == 100).all()  # input untouched
    assert (out[25, 25] != 100).any()  # classified pixel tinted (mask 2x upscaled)
    assert tuple(out[20, 50]) == (0, 255, 255)  # ROI box edge, yellow
    red = (out[..., 0] == 0) & (out[..., 1] == 0) & (out[..., 2] == 255)
    assert red[30:50, 40:60].any()  # the focus ring around (50, 40)
    assert draw_overlay(img, None, [], None).shape == img.shape


def test_traces_are_drawn_where_the_moving_camera_sees_them():
    """Trace points are kept as seen from the tracer's reference lens; ``to_image`` maps them
    into this image (the lens moved since): the polyline follows the mapping."""
    img = np.full((120, 160, 3), 100, np.uint8)
    tr = Trace(id=1, points=[TracePoint(0.0, 40.0, 60.0, 90.0),
                             TracePoint(0.02, 60.0, 60.0, 90.0)])
    res = TracerResult(focus=None, point=None, traces=(tr,))
    plain = draw_overlay(img, None, [], res)
    moved = draw_overlay(img, None, [], res, to_image=lambda c, r, m: (c + 50.0, r + 30.0))
    grey_or_green = (150, 150, 150)
    assert tuple(plain[60, 50]) == grey_or_green and tuple(moved[60, 50]) == (100, 100, 100)
    assert tuple(moved[90, 100]) == grey_or_green
