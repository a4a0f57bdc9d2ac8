"""``POST /predict`` refused in uvicorn's HTTP protocol (``app/shed.py``), on a real ``mmitf serve``
over raw sockets: the same answer the ASGI front gives (status, error body with the request's
id, headers), the body read and dropped so the connection serves on, pipelined answers in order,
``Expect: 100-continue`` closing, and the keys' 401 before any refusal. A deadline already past
when the head is read (``X-Request-Deadline-Ms: 0.001``) is what the service refuses at once."""

from __future__ import annotations

import asyncio
import json
import re
import socket
from pathlib import Path
from typing import Any

import httpx
import uvicorn
from fastapi.testclient import TestClient
from uvicorn.server import ServerState

from app.main import create_app
from app.shed import SheddingProtocol

from .test_api import body
from .test_serve import running_service

BODY = json.dumps(body()).encode()


def request(path: str = "/predict", *headers: str, payload: bytes = BODY) -> bytes:
    head = [f"POST {path} HTTP/1.1", "Host: t", "Content-Type: application/json",
            f"Content-Length: {len(payload)}", *headers]  # fmt: skip
    return ("\r\n".join(head) + "\r\n\r\n").encode() + payload


PAST = "X-Request-Deadline-Ms: 0.001"


def answers(sock: socket.socket, n: int) -> list[tuple[int, dict[str, str], bytes]]:
    """``n`` HTTP/1.1 answers off ``sock``: status, headers (lower-case names), body."""
    buf, out = b"", []
    while len(out) < n:
        while b"\r\n\r\n" not in buf:
            chunk = sock.recv(65536)
            assert chunk, f"closed after {len(out)} answers"
            buf += chunk
        head, buf = buf.split(b"\r\n\r\n", 1)
        lines = head.decode().split("\r\n")
        headers = {k.lower(): v.strip() for k, v in (x.split(":", 1) for x in lines[1:])}
        length = int(headers["content-length"])
        while len(buf) < length:
            buf += sock.recv(65536)
        out.append((int(lines[0].split()[1]), headers, buf[:length]))
        buf = buf[length:]
    return out


def closed(sock: socket.socket) -> bool:
    sock.settimeout(5)
    try:
        return sock.recv(1) == b""
    except ConnectionResetError:
        return True


def test_a_refusal_from_the_head_is_the_fronts_answer_and_the_connection_serves_on(
    tmp_path: Path,
) -> None:
    with running_service(tmp_path, MMITF_LOG_LEVEL="warning") as (_, port):
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            # refused in the protocol; then served on the same connection (its body was dropped)
            s.sendall(request("/predict", PAST, "X-Request-ID: shed-0001"))
            s.sendall(request())
            (status, headers, raw), (ok, _, answer) = answers(s, 2)
            # the same refusal as the ASGI front gives it: ?model= goes past the protocol
            s.sendall(request("/predict?model=mmitf3-hand-loc", PAST, "X-Request-ID: shed-0002"))
            (front_status, front_headers, front_raw), = answers(s, 1)  # fmt: skip
        assert status == front_status == 504 and ok == 200
        assert json.loads(answer)["hands"]
        error, front_error = json.loads(raw)["error"], json.loads(front_raw)["error"]
        assert error["request_id"] == "shed-0001" and front_error["request_id"] == "shed-0002"
        assert error["code"] == front_error["code"] == "deadline_exceeded"
        assert set(headers) == set(front_headers), (headers, front_headers)
        assert headers["x-request-id"] == "shed-0001"
        assert headers["content-type"] == "application/json"
        # and counted as the front's refusals are
        text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=5).text
        count = re.search(r'^mmitf_requests_total\{route="/predict",status="504"\} (\S+)$',
                          text, re.M)  # fmt: skip
        assert count and float(count.group(1)) == 2.0


def test_pipelined_answers_keep_their_order_and_100_continue_closes(tmp_path: Path) -> None:
    with running_service(tmp_path, MMITF_LOG_LEVEL="warning") as (_, port):
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            # served, refused, served, refused in one write: answered in that order
            s.sendall(request() + request("/predict", PAST) + request() + request("/predict", PAST))
            got = [status for status, _, _ in answers(s, 4)]
        assert got == [200, 504, 200, 504]
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            head = request("/predict", PAST, "Expect: 100-continue").split(b"\r\n\r\n")[0]
            s.sendall(head + b"\r\n\r\n")  # the body is not sent: the answer comes first
            (status, headers, _), = answers(s, 1)  # fmt: skip
            assert status == 504 and headers["connection"] == "close"
            assert closed(s)
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            s.sendall(request("/predict", PAST, "Connection: close"))
            (status, headers, _), = answers(s, 1)  # fmt: skip
            assert status == 504 and headers["connection"] == "close" and closed(s)


def test_keys_and_rate_limits_answer_before_a_refusal(tmp_path: Path) -> None:
    key = "shed-test-key-0123456789"
    with running_service(tmp_path, MMITF_API_KEYS=key, MMITF_LOG_LEVEL="warning") as (_, port):
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            s.sendall(request("/predict", PAST))  # no key: 401, not the refusal
            s.sendall(request("/predict", PAST, "X-API-Key: wrong-key-0123456789"))
            s.sendall(request("/predict", PAST, f"X-API-Key: {key}"))
            got = [
                (status, headers.get("www-authenticate")) for status, headers, _ in answers(s, 3)
            ]
        assert [g[0] for g in got] == [401, 401, 504] and got[0][1]
    limits = {"MMITF_RATE_LIMIT": "1", "MMITF_RATE_BURST": "1", "MMITF_LOG_LEVEL": "warning"}
    with running_service(tmp_path, **limits) as (_, port):
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            s.sendall(request("/predict", PAST) + request("/predict", PAST))
            got = [status for status, _, _ in answers(s, 2)]
        assert got == [504, 429]  # the second is over the limit: its 429, counted as such


class Recorder(asyncio.Transport):
    """A connection's transport that keeps what is written to it."""

    def __init__(self) -> None:
        super().__init__()
        self.out = bytearray()
        self.closed = False

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        addresses = {"sockname": ("127.0.0.1", 8000), "peername": ("127.0.0.1", 50000)}
        return addresses.get(name, default)

    def write(self, data: bytes | bytearray | memoryview) -> None:
        self.out += data

    def is_closing(self) -> bool:
        return self.closed

    def close(self) -> None:
        self.closed = True

    def pause_reading(self) -> None:
        pass

    def resume_reading(self) -> None:
        pass


def test_the_protocol_answers_the_refusal_itself_and_starts_no_request() -> None:
    """The refusal is written by the protocol as the head is parsed, with no ASGI request task
    (the answer alone cannot tell which layer refused: the front's is the same); a request it
    does not refuse goes on to the app as a task, as uvicorn runs every request."""
    with TestClient(create_app()) as client:  # started: models loaded, the guard built
        assert client.get("/healthz").status_code == 200
        config = uvicorn.Config(client.app, http=SheddingProtocol, log_level="warning")
        config.load()
        loop = asyncio.new_event_loop()
        try:
            proto = SheddingProtocol(config=config, server_state=ServerState(), app_state={},
                                     _loop=loop)  # fmt: skip
            transport = Recorder()
            proto.connection_made(transport)
            proto.data_received(request("/predict", PAST, "X-Request-ID: unit-0001"))
            assert transport.out.startswith(b"HTTP/1.1 504 "), bytes(transport.out)
            assert b"x-request-id: unit-0001" in transport.out and not proto.tasks
            proto.data_received(request())
            assert len(proto.tasks) == 1  # the next one is the app's
            (task,) = proto.tasks
            task.cancel()
            loop.run_until_complete(asyncio.gather(task, return_exceptions=True))
        finally:
            loop.close()
