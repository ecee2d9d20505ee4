"""app/priority.py: the loop's nice value and, under the kernel's session groups
(autogroup), a session of its own whose group is raised too; refusals named."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
from pathlib import Path

from app.priority import autogroup_active, group_nice_of, priority_of

ROOT = Path(__file__).resolve().parents[2]

#: Run in a child (raise_priority changes the calling process for good): optionally give up
#: root first, raise by 5, report what changed.
_CHILD = """
import json, os, sys
from app.priority import priority_of, raise_priority
if sys.argv[1] == "drop" and os.geteuid() == 0:
    os.setuid(65534)
before = priority_of(os.getpid())
sid0 = os.getsid(0)
notes = raise_priority(5)
after = priority_of(os.getpid())
print(json.dumps({"notes": notes, "before": [before.nice, before.group_nice],
                  "after": [after.nice, after.group_nice],
                  "own_session": os.getsid(0) == os.getpid() != sid0}))
"""


def _raise_in_child(mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD, mode], cwd=ROOT, check=True,
                         capture_output=True, text=True, timeout=60)
    return json.loads(out.stdout)


def _refused(got: dict) -> None:
    assert got["notes"] == ["nice -5: Operation not permitted (needs root or CAP_SYS_NICE)"]
    assert got["after"] == got["before"] and not got["own_session"]


def _may_lower_by(n: int) -> bool:
    """Root, or an RLIMIT_NICE that allows nice (current - n) (ceiling 20 - rlim_cur)."""
    soft = resource.getrlimit(resource.RLIMIT_NICE)[0]
    allowed = soft == resource.RLIM_INFINITY or 20 - soft <= os.nice(0) - n
    return os.geteuid() == 0 or allowed


def test_a_raise_lowers_the_nice_value_and_gives_the_loop_its_own_raised_session_group():
    got = _raise_in_child("keep")
    if not _may_lower_by(5):  # CI without root: the refusal, named, and nothing changed
        _refused(got)
        return
    assert got["notes"] == []
    assert got["after"][0] == got["before"][0] - 5
    if autogroup_active():
        # nice alone weighs only within the session: the group is what the browser sees
        assert got["own_session"] and got["after"][1] == -5
    else:
        assert got["after"][1] is None
    _refused(_raise_in_child("drop"))  # root given up first: refused the same way


def test_priority_of_reads_this_process_and_its_group():
    got = priority_of(os.getpid())
    assert got.nice == os.getpriority(os.PRIO_PROCESS, 0)
    if autogroup_active():
        text = Path("/proc/self/autogroup").read_text()  # "/autogroup-<id> nice <n>"
        # empty in the kernel's default group (the CI runner: no session started since init)
        assert got.group_nice == (int(text.split()[-1]) if text.strip() else None)
    else:
        assert got.group_nice is None
    assert priority_of(2 ** 22 + 12345) == type(got)(None, None)  # no such process


def test_an_autogroup_text_reads_as_its_group_nice_and_anything_else_as_none():
    assert group_nice_of("/autogroup-2186 nice 0\n") == 0
    assert group_nice_of("/autogroup-7 nice -10\n") == -10
    for text in ("", "\n", "/autogroup-7 nice\n", "/autogroup-7 nice x\n", "nice -10\n",
                 "/autogroup-7 nice -10 extra\n"):
        assert group_nice_of(text) is None, text


def test_a_process_in_the_kernels_default_group_has_no_group_nice(tmp_path, monkeypatch):
    """What the CI runner showed: autogroup on, and /proc/self/autogroup empty."""
    import app.priority as priority

    empty = tmp_path / "autogroup"
    empty.write_text("")
    monkeypatch.setattr(priority, "_autogroup", lambda pid: empty)
    monkeypatch.setattr(priority, "autogroup_active", lambda: True)
    got = priority.priority_of(os.getpid())
    assert got == priority.Priority(os.getpriority(os.PRIO_PROCESS, 0), None)


#: Run in a child: optionally give up root first, put the main thread under SCHED_FIFO 7,
#: then report its policy and a thread started afterwards.
_RT_CHILD = """
import json, os, sys, threading
from app.priority import priority_of, realtime_thread
if sys.argv[1] == "drop" and os.geteuid() == 0:
    os.setuid(65534)
notes = realtime_thread(int(sys.argv[2]))
seen = {}
def later():
    seen["policy"] = os.sched_getscheduler(0)  # (no SCHED_RESET_ON_FORK flag either)
    seen["nice"] = os.getpriority(os.PRIO_PROCESS, 0)
t = threading.Thread(target=later)
t.start()
t.join()
got = priority_of(os.getpid())
print(json.dumps({"notes": notes, "policy": os.sched_getscheduler(0),
                  "reset_on_fork": os.SCHED_RESET_ON_FORK,
                  "rt": got.rt_priority, "later": seen,
                  "fifo": os.SCHED_FIFO, "other": os.SCHED_OTHER}))
"""


def _rt_in_child(mode: str, priority: int) -> dict:
    out = subprocess.run([sys.executable, "-c", _RT_CHILD, mode, str(priority)], cwd=ROOT,
                         check=True, capture_output=True, text=True, timeout=60)
    return json.loads(out.stdout)


def test_the_tick_thread_goes_real_time_and_what_it_starts_later_does_not():
    got = _rt_in_child("keep", 7)
    if got["notes"]:  # no capability or no real-time budget here: named, nothing changed
        assert got["notes"][0].startswith("SCHED_FIFO 7: ")
        assert got["policy"] == got["other"] and got["rt"] is None
        return
    assert got["policy"] == got["fifo"] | got["reset_on_fork"] and got["rt"] == 7
    # SCHED_RESET_ON_FORK: a thread started afterwards runs under the normal policy
    assert got["later"]["policy"] == got["other"]
    assert got["later"]["nice"] >= 0


def test_a_real_time_thread_is_refused_without_the_capability_and_nothing_changes():
    got = _rt_in_child("drop", 7)
    assert got["notes"] == ["SCHED_FIFO 7: Operation not permitted (needs root or "
                            "CAP_SYS_NICE, and a real-time budget in the process's cgroup "
                            "where the kernel groups real-time tasks)"]
    assert got["policy"] == got["other"] and got["rt"] is None


def test_priority_zero_leaves_the_normal_policy():
    got = _rt_in_child("keep", 0)
    assert got["notes"] == [] and got["policy"] == got["other"] and got["rt"] is None
