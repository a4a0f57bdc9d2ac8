"""`mmitf serve` as a real process: concurrent load, SIGTERM mid-load, one answer per request."""

from __future__ import annotations

import json
import signal
import threading
import time

import httpx
import pytest

from .helpers import body, running_service

pytestmark = pytest.mark.system


def test_sigterm_drains_and_every_request_gets_one_answer(tmp_path) -> None:  # type: ignore[no-untyped-def]
    settings = {"MMITF_DRAIN_S": "5", "MMITF_LOG_LEVEL": "info"}
    with running_service(tmp_path, **settings) as (proc, port):
        url = f"http://127.0.0.1:{port}"
        outcomes: list[str] = []
        lock = threading.Lock()
        stop = threading.Event()

        def client() -> None:
            with httpx.Client(base_url=url, timeout=10) as c:
                while not stop.is_set():
                    try:
                        r = c.post("/predict", json=body())
                    except httpx.ConnectError:
                        with lock:
                            outcomes.append("refused")  # the listener closed: nothing was sent
                        return
                    except httpx.TransportError as exc:
                        with lock:
                            outcomes.append(f"lost: {exc!r}")  # sent, never answered
                        return
                    with lock:
                        outcomes.append(str(r.status_code))
                    if r.status_code == 503:
                        assert r.headers.get("retry-after")
                        assert r.headers.get("connection") == "close"
                        return

        closed: list[int | None] = []

        def stream() -> None:
            """A stream of keypoint messages across the SIGTERM: closed with 1001 (going away),
            not uvicorn's 1012, once the HTTP requests have drained."""
            from websockets.exceptions import ConnectionClosed
            from websockets.sync.client import connect

            with connect(f"ws://127.0.0.1:{port}/stream") as ws:
                try:
                    while True:
                        ws.send(json.dumps(body()))
                        assert json.loads(ws.recv(timeout=10))["type"] == "prediction"
                        time.sleep(0.02)
                except ConnectionClosed as exc:
                    closed.append(exc.rcvd.code if exc.rcvd else None)

        threads = [threading.Thread(target=client) for _ in range(8)]
        threads.append(threading.Thread(target=stream))
        for t in threads:
            t.start()
        time.sleep(1.5)
        before = len(outcomes)
        proc.send_signal(signal.SIGTERM)
        for t in threads:
            t.join(30)
        stop.set()
        assert proc.wait(30) == 0, (tmp_path / "serve.log").read_text()
        assert before > 0 and outcomes.count("200") >= before
        assert set(outcomes) <= {"200", "503", "refused"}, outcomes
        assert "503" in outcomes  # the drain answered, rather than dropping connections
        assert closed == [1001]
        text = (tmp_path / "serve.log").read_text()
        assert "mmitf ready: mmitf3" in text  # the service's own log lines are shown
