"""The loop process's CPU priority: raise it, and read what a process got.

``raise_priority(n)`` gives the calling process nice -n (its threads inherit it) and, where
the kernel schedules by session groups (autogroup, ``/proc/sys/kernel/sched_autogroup_enabled``
= 1, the default of Debian's kernels), a session of its own whose group is at nice -n too.
The kernel applies session groups only to tasks outside CPU-controlled cgroups; in a
container the container's CPU weight decides against the browser instead.

Why the group: with autogroup a task's nice value weighs only against the tasks of its own
session; the sessions' groups share the CPUs by their group nice, 0 unless set. The browser
runs in a session of its own, so a loop at nice -10 still got no more CPU than the browser
did. On the 2-core box with the operator page open the tick thread waited up to 151 ms in
the run queue (``/proc/<tid>/schedstat``), past the robot's 100 ms setpoint watchdog
(``robot.watchdog_s``), which stopped the robot with STALE_SETPOINT.

``realtime_thread(p)`` then puts the tick thread alone under SCHED_FIFO at priority p when
asked (``PONGBOT_LOOP_RT_PRIORITY``; off by default: on the simulated rig the robot node,
a thread of the loop process, faulted HEARTBEAT_LOSS more often under it): the loop
process's other threads (the CAN receiver, the simulated robot node, the outbox) keep
nice -n under the normal policy.

Lowering a nice value needs root or CAP_SYS_NICE; without it nothing changes and the
returned notes say why. Leaving the session also leaves the terminal's process group: the
loop ignores Ctrl-C anyway (the supervisor stops it), and SIGTERM from a service manager is
sent to the process itself.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path

AUTOGROUP_ENABLED = Path("/proc/sys/kernel/sched_autogroup_enabled")


@dataclass(frozen=True)
class Priority:
    """What a process runs at: its nice value and its session group's (None: the kernel
    does not group by session, or the process is gone); ``rt_priority``: its main thread's
    SCHED_FIFO / SCHED_RR priority (None: the normal policy, or gone)."""

    nice: int | None
    group_nice: int | None
    rt_priority: int | None = None


def _autogroup(pid: int | str) -> Path:
    return Path(f"/proc/{pid}/autogroup")


def autogroup_active() -> bool:
    try:
        return AUTOGROUP_ENABLED.read_text().strip() == "1"
    except OSError:
        return False


def group_nice_of(text: str) -> int | None:
    """The group nice in a ``/proc/<pid>/autogroup`` text ("/autogroup-<id> nice <n>");
    None for anything else. The file reads empty for a process still in the kernel's
    default group, one none of whose ancestors since init started a session (setsid): it
    then weighs by its own nice value among the sessions' groups, and has no group nice."""
    words = text.split()
    if len(words) != 3 or not words[0].startswith("/autogroup-") or words[1] != "nice":
        return None
    try:
        return int(words[2])
    except ValueError:
        return None


def priority_of(pid: int) -> Priority:
    """The nice value of ``pid`` and of its session group (None: no group, see
    ``group_nice_of``)."""
    try:
        nice = os.getpriority(os.PRIO_PROCESS, pid)
    except OSError:
        return Priority(None, None)
    group = rt = None
    if autogroup_active():
        with contextlib.suppress(OSError):  # gone meanwhile
            group = group_nice_of(_autogroup(pid).read_text())
    with contextlib.suppress(OSError):
        policy = os.sched_getscheduler(pid) & ~os.SCHED_RESET_ON_FORK
        if policy in (os.SCHED_FIFO, os.SCHED_RR):
            rt = os.sched_getparam(pid).sched_priority
    return Priority(nice, group, rt)


def raise_priority(n: int) -> list[str]:
    """nice -n for this process and, under autogroup, a session of its own at group nice
    -n (see the module docstring). Returns what could not be done, one note each ([] when
    all of it was)."""
    notes: list[str] = []
    if n <= 0:
        return notes
    try:
        os.nice(-n)
    except OSError as err:
        notes.append(f"nice -{n}: {err.strerror} (needs root or CAP_SYS_NICE)")
        return notes  # without the capability the group's nice cannot be lowered either
    if not autogroup_active():
        return notes
    try:
        os.setsid()
    except OSError as err:  # already a session or process-group leader: keep that group
        notes.append(f"a session of its own: {err.strerror}")
    try:
        _autogroup("self").write_text(f"{-n}\n")
    except OSError as err:
        notes.append(f"session group nice -{n}: {err.strerror} (its CPU share is the "
                     "session's, as much as the browser's)")
    return notes


def realtime_thread(priority: int) -> list[str]:
    """The calling thread to SCHED_FIFO at ``priority`` (1-99; 0: nothing), with
    SCHED_RESET_ON_FORK: threads and processes it starts later run under the normal policy
    (at nice 0). Returns what could not be done, one note each ([] when done).

    Why: at nice -10 in a session group of its own the tick thread still waited up to
    43-86 ms in the run queue with the browser busy (``/proc/<tid>/schedstat``), most of
    the robot's 100 ms setpoint watchdog; under SCHED_FIFO it waits for no normal task.
    The kernel's real-time throttling (``/proc/sys/kernel/sched_rt_runtime_us``, 95 % of
    each second by default) keeps a runaway tick from freezing the box; on two or more
    cores the other core stays free for the web side anyway."""
    if priority <= 0:
        return []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK,
                              os.sched_param(priority))
    except OSError as err:
        return [f"SCHED_FIFO {priority}: {err.strerror} (needs root or CAP_SYS_NICE, and "
                "a real-time budget in the process's cgroup where the kernel groups "
                "real-time tasks)"]
    return []

