"""app/routes/telemetry.py over a real socket (uvicorn, kernel buffers): a reader that
acknowledges (``?ack=1``, as the page does) reads fresh telemetry after a stall, not the
backlog; bad acknowledgements are answered with an error message naming the problem."""

from __future__ import annotations

import json
import time

import pytest
from app_helpers import FAKE_RUNTIME, ServedApp, make_settings, wait_for

from app.api import create_app
from app.hub import MAX_EVENTS, WINDOW
from core.config import load_config


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    app = create_app(make_settings(tmp_path_factory.mktemp("data")), load_config(),
                     runtime_path=FAKE_RUNTIME)
    with ServedApp(app) as s:
        wait_for(lambda: app.state.supervisor.latest_telemetry is not None, 60)
        yield s


def _connect(served, query: str = ""):
    from websockets.sync.client import connect

    return connect(served.url.replace("http", "ws") + "/ws/telemetry" + query)


def test_a_stalled_acknowledging_reader_resumes_on_fresh_telemetry(served):
    sup = served.app.state.supervisor
    with _connect(served, "?ack=1") as ws:
        n = 0

        def read() -> dict:
            nonlocal n
            raw = ws.recv(timeout=5)
            n += 1
            ws.send(json.dumps({"ack": n}))
            return json.loads(raw)

        for _ in range(5):
            read()
        time.sleep(3.0)  # the reader stalls for 150 frames of telemetry
        newest = sup.latest_telemetry.seq
        # the hub's outbox holds a record newer than that a moment later (the fan-out runs
        # on the event loop, thinned to telemetry_hz): read the outbox after it, not before
        time.sleep(0.2)
        stale, fresh = 0, None
        for _ in range(WINDOW + MAX_EVENTS + 2):  # the events queued meanwhile come first
            msg = read()
            if msg["type"] != "telemetry":
                continue
            if msg["data"]["seq"] >= newest:
                fresh = msg["data"]["seq"]
                break
            stale += 1
        assert fresh is not None, "no fresh telemetry after the stall"
        assert stale <= WINDOW  # at most the window's worth sent before the stall


def test_bad_acknowledgements_are_answered_with_the_problem(served):
    with _connect(served, "?ack=1") as ws:
        n = 0
        for bad, words in [("hello", "expected JSON"), ('{"ack": -1}', "non-negative"),
                           ('{"ack": 1.5}', "integer"), ('{"ack": 1, "x": 2}', "expected"),
                           ("[1]", "expected"),
                           ("[" * 100_000, "expected JSON")]:  # (nested beyond the parser)
            ws.send(bad)
            for _ in range(200):
                msg = json.loads(ws.recv(timeout=5))
                n += 1
                ws.send(json.dumps({"ack": n}))  # the good ones keep the window open
                if msg["type"] == "error":
                    assert words in msg["data"]["error"], (bad, msg)
                    break
            else:
                raise AssertionError(f"no error answer to {bad!r}")
    with _connect(served) as ws:  # acknowledgements without ?ack=1
        ws.send('{"ack": 1}')
        for _ in range(200):
            msg = json.loads(ws.recv(timeout=5))
            if msg["type"] == "error":
                assert "?ack=1" in msg["data"]["error"]
                break
        else:
            raise AssertionError("no error answer to an ack without ?ack=1")


@pytest.mark.parametrize("query", ["?ack=1", ""])
def test_a_binary_frame_is_answered_and_keeps_the_connection(served, query):
    """A binary frame (the ack as bytes) is answered with an error message like any other
    bad input; the reader, and so the client, lives on (it used to die on the KeyError
    Starlette's receive_text() raises, dropping the client)."""
    with _connect(served, query) as ws:
        n = 0

        def read() -> dict:
            nonlocal n
            msg = json.loads(ws.recv(timeout=5))
            n += 1
            if query:
                ws.send(json.dumps({"ack": n}))
            return msg

        read()
        ws.send(b'{"ack": 1}')
        for _ in range(200):
            msg = read()
            if msg["type"] == "error":
                assert "binary frame" in msg["data"]["error"], msg
                break
        else:
            raise AssertionError(f"no error answer to a binary frame ({query!r})")
        ws.send("hello")  # the reader still reads: the next bad input is answered too
        for _ in range(200):
            msg = read()
            if msg["type"] == "error":
                assert "expected" in msg["data"]["error"], msg
                break
        else:
            raise AssertionError(f"no answer after a binary frame ({query!r})")
        # and telemetry still comes
        assert any(read()["type"] == "telemetry" for _ in range(200))


def test_an_acknowledging_reader_that_stops_acknowledging_gets_no_more(served):
    with _connect(served, "?ack=1") as ws:
        got = 0
        with pytest.raises(TimeoutError):
            while got <= WINDOW:
                ws.recv(timeout=1.5)
                got += 1
        assert got == WINDOW


def test_a_bad_ack_query_closes_with_the_reason(served):
    from websockets.exceptions import ConnectionClosed

    with _connect(served, "?ack=maybe") as ws, pytest.raises(ConnectionClosed) as closed:
        ws.recv(timeout=5)
    assert closed.value.rcvd.code == 1008
    assert closed.value.rcvd.reason == "ack='maybe': expected 1 or 0 (true / false)"
    with _connect(served, "?ack=" + "%F0%9F%98%80" * 100) as ws, \
            pytest.raises(ConnectionClosed) as closed:  # 400 bytes of emoji: still a reason
        ws.recv(timeout=5)
    assert closed.value.rcvd.code == 1008 and len(closed.value.rcvd.reason.encode()) <= 123
    with _connect(served, "?ack=true") as ws:  # what FastAPI's bool took still works
        assert json.loads(ws.recv(timeout=5))["type"] in ("telemetry", "status", "appliance")
