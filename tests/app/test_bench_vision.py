"""Smaller versions of the vision benchmark's accuracy targets on rendered rallies, and the
timing report's structure (no timed assertions: speed is the benchmark's business)."""

from __future__ import annotations

import pytest

from app.bench.vision import evaluate_rallies, rally_frames, time_pipelines
from core.config import load_config


@pytest.fixture(scope="module")
def acc():
    return evaluate_rallies(load_config(), 10, seed=11)


def test_focus_found_quickly(acc):
    assert acc["rallies_with_ball_in_view"] >= 9
    # (4 images = the seed's minimum trace length; the bench prints the 300-rally figures)
    assert acc["focus_within_4"] >= 0.8 and acc["focus_within_5"] >= 0.9
    assert acc["focus_never"] <= 1
    # the same over the rallies whose ball qualifies in >= 4 images (printed beside it)
    assert 0 <= acc["rallies_in_view_under_4"] < acc["rallies_with_ball_in_view"]
    assert acc["focus_within_4_of_seen4"] >= 0.8


def test_focus_not_on_distractors(acc):
    assert acc["frames_with_distractor_in_view"] > 0  # they were there
    assert acc["distractor_focus_frame_rate"] <= 0.01
    assert acc["off_ball_focus_frame_rate"] <= 0.02


def test_pose_error_small_and_corrections_help(acc):
    pe = acc["pose_error_rel"]
    assert pe["n"] > 100
    assert pe["median"] <= 0.025 and pe["p95"] <= 0.08
    assert pe["median"] < acc["pose_error_rel_seed"]["median"]


def test_timing_report_structure():
    cfg = load_config()
    frames = next(iter(rally_frames(cfg, 1, seed=3)))[1][:12]
    t = time_pipelines(cfg, frames, reps=1)
    for k in ("ours_full_frame", "ours_roi", "simple_blob_detector", "hough_circles",
              "inrange_findcontours"):
        assert t[k]["n"] > 0 and t[k]["median_ms"] > 0
    assert t["ratio_full_vs_sbd"] > 0
