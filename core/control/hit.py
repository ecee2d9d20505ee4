"""The hit command, timed from the predicted impact time and the stroke latency (SPEC 4).

The pre-programmed stroke reaches the ball ``stroke_latency_s`` after its start, so the
stroke must start at

    t_start = t_impact - stroke_latency_s

The loop only gets a chance to act once per camera frame, so the command is issued on the
last frame before it would be too late (t_start < now + frame_period) with ``t_start_s`` in
the robot clock; the robot starts the stroke then (or at once if t_start is already past).
One command per ball: ``reset()`` re-arms for the next one.

The hit-command timing error reported by the evaluation is t_hit - t*, with
t_hit = t_start + stroke_latency_s the moment the stroke strikes and t* the true crossing.
"""

from __future__ import annotations

from core.frames import HitCommand, Impact


class HitTimer:
    """Decides, once per frame, whether to send the hit command for the current ball."""

    def __init__(self, stroke_latency_s: float, frame_period_s: float) -> None:
        self.stroke_latency_s = float(stroke_latency_s)
        self.frame_period_s = float(frame_period_s)
        self._armed = True
        self.last: HitCommand | None = None

    @property
    def armed(self) -> bool:
        return self._armed

    def reset(self) -> None:
        """Re-arm for the next ball."""
        self._armed = True
        self.last = None

    def strike_time(self, cmd: HitCommand) -> float:
        """t_hit = t_start + stroke latency: when the stroke meets the impact plane."""
        return cmd.t_start_s + self.stroke_latency_s

    def update(self, impact: Impact | None, now_s: float) -> HitCommand | None:
        """The command to send now, or None (not yet, already sent, or nothing to hit)."""
        if not self._armed or impact is None or impact.t_s <= now_s:
            return None
        # t_start = t_impact - stroke latency
        t_start = impact.t_s - self.stroke_latency_s
        if t_start >= now_s + self.frame_period_s:
            return None  # the next frame is still early enough: wait for a better estimate
        self._armed = False
        self.last = HitCommand(t_start_s=max(t_start, now_s))
        return self.last
