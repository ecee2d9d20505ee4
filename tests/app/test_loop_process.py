"""app/loop_process.py: the never-blocking outbox and the command gate."""

from __future__ import annotations

import json
import multiprocessing as mp
import queue
import threading
import time

from app.loop_process import CommandGate, Outbox
from core.telemetry import EStop, Mode, SetMode, Shutdown, Telemetry


def tel(i: int) -> Telemetry:
    return Telemetry(seq=i, t_s=i * 0.02, mode=Mode.IDLE)


def test_outbox_never_blocks_and_drops_the_oldest_telemetry():
    recv, send = mp.Pipe(duplex=False)
    box = Outbox(send, telemetry_slots=4)
    t0 = time.perf_counter()
    for i in range(20000):  # nobody reads: the OS pipe fills, the sender thread blocks
        box.post("telemetry", tel(i))
    box.post("hit", {"ball": 1})
    dt = time.perf_counter() - t0
    assert dt < 5.0  # 20k appends; a blocking channel would hang here forever
    assert box.dropped > 0 and box.posted == 20001
    # what arrives is in order, the event is not lost, and the newest telemetry is there
    seqs, kinds = [], set()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and recv.poll(0.5):
        msg = json.loads(recv.recv_bytes())
        kinds.add(msg["type"])
        if msg["type"] == "telemetry":
            seqs.append(msg["data"]["seq"])
        if seqs and seqs[-1] == 19999 and "hit" in kinds:
            break
    assert "hit" in kinds and seqs[-1] == 19999 and seqs == sorted(seqs)
    assert len(seqs) < 20000
    box.close()


class Recorder:
    def __init__(self):
        self.calls: list[tuple[str, object]] = []

    def handle(self, cmd):
        self.calls.append((threading.current_thread().name, cmd))
        if isinstance(cmd, SetMode) and cmd.mode == Mode.EKF:
            raise ValueError("ekf refused for the test")
        if isinstance(cmd, SetMode) and cmd.mode == Mode.POLY:
            raise OSError(36, "File name too long")


def _gate():
    """A command gate over a Recorder: (the reply pipe's end, inbox, recorder, gate)."""
    recv, send = mp.Pipe(duplex=False)
    inbox: queue.Queue = queue.Queue()
    rt = Recorder()
    return recv, inbox, rt, CommandGate(rt, inbox, Outbox(send))


def _replies(recv, n: int) -> list[dict]:
    """The first ``n`` replies the gate posted (waiting up to 1 s for each)."""
    replies = []
    while len(replies) < n and recv.poll(1.0):
        msg = json.loads(recv.recv_bytes())
        if msg["type"] == "reply":
            replies.append(msg["data"])
    return replies


def test_command_gate_applies_commands_on_the_waiting_thread_and_keeps_pace():
    recv, inbox, rt, gate = _gate()
    inbox.put((1, SetMode(mode=Mode.KALMAN)))
    inbox.put((2, SetMode(mode=Mode.EKF)))
    threading.Timer(0.05, lambda: inbox.put((3, EStop()))).start()
    t0 = time.monotonic()
    assert gate.wait(0.2) is False
    assert time.monotonic() - t0 >= 0.19  # pacing kept although commands arrived
    assert [c for _, c in rt.calls] == [SetMode(mode=Mode.KALMAN), SetMode(mode=Mode.EKF),
                                        EStop()]
    assert {name for name, _ in rt.calls} == {threading.current_thread().name}
    replies = _replies(recv, 3)
    assert [r["ok"] for r in replies] == [True, False, True]
    assert "ekf refused" in replies[1]["error"]
    inbox.put((4, Shutdown()))
    assert gate.is_set() is True


def test_a_command_that_fails_otherwise_is_refused_and_the_gate_goes_on():
    """An OSError from a config's over-long path ended the loop process before (503, the
    robot stopped by its watchdog, the mode lost): any exception is a refusal, named."""
    recv, inbox, _rt, gate = _gate()
    inbox.put((1, SetMode(mode=Mode.POLY)))
    inbox.put((2, SetMode(mode=Mode.KALMAN)))
    assert gate.wait(0.05) is False
    replies = _replies(recv, 2)
    assert [r["ok"] for r in replies] == [False, True]
    assert replies[0]["error"] == "OSError: [Errno 36] File name too long"


def test_outbox_keeps_post_order_across_kinds():
    # a reply must not overtake the telemetry of the frame before the command
    recv, send = mp.Pipe(duplex=False)
    box = Outbox(send)
    box.post("telemetry", tel(1))
    box.post("reply", {"id": 1, "ok": True})
    box.post("telemetry", tel(2))
    kinds = [json.loads(recv.recv_bytes())["type"] for _ in range(3)]
    assert kinds == ["telemetry", "reply", "telemetry"]
    box.close()
