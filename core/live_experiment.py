"""What the runtime (``core.runtime.RigRuntime``: one at a time) asks of a live experiment on
the rig: the white-noise identification (``core.ident.live``), the pose survey
(``core.calib.pose_survey``) and the table watch (``core.calib.table_watch``).

``state`` running | done | stopped | failed (``error`` says why); ``progress`` 0..1 and
``samples`` for the reports; ``result_dict()`` what it measured; ``tick(...)`` its work.
An experiment with ``uses_loop`` false is handed the frames and the robot state and returns
its setpoints (the loop's step is off meanwhile); one with ``uses_loop`` true lets the loop
run as ever and only ``tick(now_s)``.

The runtime ends a running experiment on an e-stop, a camera dropout and lost robot
feedback, and one that drives the robot (``uses_loop`` false) on a robot fault too
(``robot_fault_reason``): the robot brakes and holds, so it no longer goes where the
experiment sends it.
"""

from __future__ import annotations

import math

from core.io.can_protocol import FaultCode, fault_name


def robot_fault_reason(code: int, label: str) -> str:
    """Why the experiment ``label`` stops when the robot faults: it braked and holds, so
    what it does no longer follows the experiment's setpoints."""
    why = (" (our setpoints came later than robot.watchdog_s: a host stall)"
           if code == FaultCode.STALE_SETPOINT else "")
    return (f"the robot stopped on a fault, {fault_name(code)}{why}: from then on it did not "
            f"follow the {label}'s setpoints; run the {label} again")


class LiveExperiment:
    name = ""
    label = ""
    telemetry_mode = "idle"
    uses_loop = False

    def __init__(self) -> None:
        self.state = "running"
        self.error: str | None = None

    @property
    def running(self) -> bool:
        return self.state == "running"

    def stop(self) -> None:
        """End early (its result so far is what it reports)."""
        if self.running:
            self.state = "stopped"

    def fail(self, why: str) -> None:
        if self.running:
            self.state, self.error = "failed", why

    def next_due_s(self) -> float:
        """When it wants a tick between the camera's frames (never, by default)."""
        return math.inf

    def note_link_changed(self) -> None:
        """The robot link's limiter changed one of its sends (nothing to note, by
        default)."""
