"""WS /stream attacked on a real ``mmitf serve``: seeded random and malformed messages (binary
garbage, broken JSON, wrong types, deep nesting, empty, huge, out-of-order config), frames that
break the protocol itself (invalid UTF-8 text, a reserved opcode, an unmasked frame), a flood of
thousands of messages a second from one client, and half-open connections. Each is answered by a
documented error message or close code, the other streams keep their pace, and the process
ends where it began: threads, open files and MediaPipe instances back to their count, memory
bounded."""

from __future__ import annotations

import asyncio
import base64
import json
import os
import random
import socket
import struct
import time
from typing import Any

import httpx
import pytest
import websockets

from .helpers import body, running_service
from .load import resources

pytestmark = pytest.mark.system
# the error codes a stream message may get (docs/api.md): every one but "internal" (a bug)
CODES = {"bad_message", "too_large", "invalid_input", "invalid_coordinates", "invalid_landmarks",
         "unknown_model", "objects_required", "invalid_image", "image_too_large",
         "unsupported_media_type", "too_many_hands", "too_many_objects", "deadline_exceeded",
         "overloaded", "queue_full", "detector_failed"}  # fmt: skip
LIMIT = 64 * 1024  # MMITF_MAX_BODY_BYTES for these tests: over it an error, over 16 MiB a close


def fuzz_messages(rng: random.Random, n: int) -> list[str | bytes]:
    """``n`` messages, each of a kind a broken or hostile client sends."""
    good = body()
    jpeg_head = b"\xff\xd8\xff\xe0" + bytes(rng.randrange(256) for _ in range(200))
    makers: list[Any] = [
        lambda: bytes(rng.randrange(256) for _ in range(rng.randrange(1, 2000))),  # garbage
        lambda: jpeg_head[: rng.randrange(4, len(jpeg_head))],  # a truncated JPEG
        lambda: b"\x89PNG\r\n\x1a\n" + os.urandom(rng.randrange(0, 300)),  # a broken PNG
        lambda: b"",
        lambda: "",
        lambda: rng.choice(["{", "}", "[1,", "nul", '{"type":', "\ufeff{}", "{'a': 1}", "NaN"]),
        lambda: json.dumps(rng.choice([[], [1, 2], 3, "s", None, True, 1e308])),
        lambda: "[" * rng.choice([100, 1000, 100_000]) + "]" * 3,  # deep nesting
        lambda: json.dumps({"type": rng.choice(["objects", "config", "predict", "x", 7, None])}),
        lambda: json.dumps(
            {
                "type": "config",
                rng.choice(["model", "top_k", "max_hands"]): rng.choice(
                    [-1, 0, 10**30, 2.5, True, "3", [], {}, "mmitf9", None]
                ),
            }
        ),
        lambda: json.dumps({"type": "config", "model": "mmitf3", "ünïcode": 1}),
        lambda: json.dumps(
            {
                "type": "objects",
                "objects": rng.choice(
                    [
                        None,
                        3,
                        [{}],
                        [{"label": "x"}],
                        [{"label": "x", "centroid": [1e400, 0]}],
                        [{"label": "y" * 10_000, "centroid": [1, 2]}],
                        [{"label": "x", "centroid": [1, 2]}] * 300,
                        [{"label": "x", "box": [5, 5, 1, 1]}],
                    ]
                ),
            }
        ),
        lambda: json.dumps(
            {**good, "hands": [{"landmarks": [[rng.random()] * 2] * rng.choice([0, 20, 22])}]}
        ),
        lambda: json.dumps({**good, "hands": [{"landmarks": [["NaN", 1]] * 21}]}),
        lambda: json.dumps(
            {**good, "image": {"width": rng.choice([0, -5, 10**9, 1.5]), "height": 480}}
        ),
        lambda: json.dumps({**good, "hands": good["hands"] * 40}),
        lambda: json.dumps({**good, "top_k": rng.choice([0, -1, "2"])}),
        lambda: json.dumps({**good, "extra": 1}),
        lambda: json.dumps(good),  # a good one now and then: it is answered
        lambda: "x" * (LIMIT + 1),  # over the message limit: an error, the stream goes on
        lambda: os.urandom(LIMIT + 1),
    ]
    return [rng.choice(makers)() for _ in range(n)]


PROBE = json.dumps(body(top_k=1))  # the only message answered with a ranking of one


async def _answer_to_probe(ws: Any) -> list[dict[str, Any]]:
    """Every message until the answer to the probe."""
    got = []
    while True:
        m = json.loads(await asyncio.wait_for(ws.recv(), 30))
        got.append(m)
        if m.get("type") == "prediction" and len(m["hands"][0]["ranking"]) == 1:
            return got


def _check(message: dict[str, Any]) -> None:
    assert message["type"] in ("prediction", "error"), message
    if message["type"] == "error":
        err = message["error"]
        assert set(err) == {"code", "message", "request_id"} and err["code"] in CODES, message
        assert err["message"]


def test_random_and_malformed_messages_get_documented_errors(tmp_path) -> None:  # type: ignore[no-untyped-def]
    # each message and its probe are sent as fast as the client can: on a fast machine that
    # passes MMITF_STREAM_MAX_RATE, whose drops (the probe's too) are the flood test's below
    env = {"MMITF_LOG_LEVEL": "warning", "MMITF_MAX_BODY_BYTES": str(LIMIT),
           "MMITF_STREAM_MAX_RATE": "100000"}  # fmt: skip
    with running_service(tmp_path, **env) as (proc, port):
        url = f"ws://127.0.0.1:{port}/stream"
        rng = random.Random(7)

        async def one_stream(messages: list[str | bytes]) -> None:
            """The messages, each followed by a probe whose answer must come: the stream is
            alive after each, and everything it sent in between is documented."""
            async with websockets.connect(url, max_size=None) as ws:
                for m in messages:
                    await ws.send(m)
                    await ws.send(PROBE)
                    for answer in await _answer_to_probe(ws):
                        _check(answer)

        async def main() -> None:
            for _ in range(3):  # streams come and go
                await asyncio.gather(*(one_stream(fuzz_messages(rng, 40)) for _ in range(3)))

        asyncio.run(main())
        before = resources(proc.pid)
        asyncio.run(main())  # the second round: nothing may have grown
        time.sleep(1.0)
        after = resources(proc.pid)
        assert after["threads"] <= before["threads"] + 1, (before, after)
        assert after["open_files"] <= before["open_files"] + 2, (before, after)
        assert after["rss_mb"] <= before["rss_mb"] + 100, (before, after)
        assert httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=5).status_code == 200
        assert proc.poll() is None


# ----------------------------------------------------------------------------- raw frames


def _raw_stream(port: int) -> socket.socket:
    """A websocket handshake on a bare socket: what follows is whatever bytes the test sends."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        f"GET /stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(4096)
    assert b" 101 " in head.split(b"\r\n")[0], head
    return sock


def _frame(opcode: int, payload: bytes, *, masked: bool = True) -> bytes:
    head = bytes([0x80 | opcode])
    n = len(payload)
    length = (
        bytes([(0x80 if masked else 0) | n]) if n < 126
        else bytes([(0x80 if masked else 0) | 126]) + struct.pack("!H", n)
    )  # fmt: skip
    if not masked:
        return head + length + payload
    mask = os.urandom(4)
    return head + length + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


def _close_code(sock: socket.socket) -> int | None:
    """The close code of the first close frame the server sends (messages before it skipped)."""
    data = b""
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            chunk = sock.recv(65536)
        except (ConnectionResetError, TimeoutError):
            break
        if not chunk:
            break
        data += chunk
        while len(data) >= 2:
            opcode, n = data[0] & 0x0F, data[1] & 0x7F
            start = 2
            if n == 126:
                n, start = struct.unpack("!H", data[2:4])[0], 4
            elif n == 127:
                n, start = struct.unpack("!Q", data[2:10])[0], 10
            if len(data) < start + n:
                break
            if opcode == 0x8:
                payload = data[start : start + n]
                return struct.unpack("!H", payload[:2])[0] if len(payload) >= 2 else None
            data = data[start + n :]
    return None


def test_frames_that_break_the_protocol_are_closed_with_its_codes(tmp_path) -> None:  # type: ignore[no-untyped-def]
    with running_service(tmp_path, MMITF_LOG_LEVEL="warning") as (_, port):
        cases = {
            "invalid UTF-8 text": (_frame(0x1, b"\xff\xfe{not utf-8"), 1007),
            "a reserved opcode": (_frame(0x3, b"x"), 1002),
            "an unmasked client frame": (_frame(0x2, b"x", masked=False), 1002),
            "a control frame over 125 bytes": (_frame(0x9, b"p" * 200), 1002),
            "a continuation with nothing to continue": (_frame(0x0, b"x"), 1002),
        }
        for what, (frame, code) in cases.items():
            sock = _raw_stream(port)
            sock.sendall(frame)
            assert _close_code(sock) == code, what
            sock.close()
        # a message over twice MMITF_MAX_BODY_BYTES (10 MiB; at least 16 MiB): 1009, from its
        # header alone
        sock = _raw_stream(port)
        big = 21 * 1024 * 1024
        sock.sendall(bytes([0x82, 0x80 | 127]) + struct.pack("!Q", big) + os.urandom(4))
        assert _close_code(sock) == 1009
        sock.close()
        assert httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=5).status_code == 200


def test_a_flooding_client_stalls_no_other_stream(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """One client sends keypoints as fast as it can and reads nothing: what is over
    MMITF_STREAM_MAX_RATE is dropped unread, and within a second or so it is closed with 1008;
    another stream, at 30 messages a second meanwhile, gets every answer, none refused. A client
    at the rate itself (240 a second, here 200) is never closed."""
    with running_service(tmp_path, MMITF_LOG_LEVEL="warning") as (proc, port):
        url = f"ws://127.0.0.1:{port}/stream"
        message = json.dumps(body())

        async def flood() -> tuple[float, int | None]:
            sent, start = 0, time.perf_counter()
            async with websockets.connect(url, max_size=None) as ws:
                try:
                    while time.perf_counter() - start < 10:
                        await ws.send(message)
                        sent += 1
                        if sent % 100 == 0:
                            await asyncio.sleep(0)  # let the other client run
                    code = None
                except websockets.ConnectionClosed as exc:
                    code = exc.rcvd.code if exc.rcvd else None
            return sent / (time.perf_counter() - start), code

        async def paced(rate: float, seconds: float) -> list[float]:
            lags = []
            async with websockets.connect(url) as ws:
                end = time.perf_counter() + seconds
                while time.perf_counter() < end:
                    t = time.perf_counter()
                    await ws.send(message)
                    m = json.loads(await asyncio.wait_for(ws.recv(), 10))
                    assert m["type"] == "prediction", m
                    lags.append(time.perf_counter() - t)
                    await asyncio.sleep(max(0.0, 1 / rate - (time.perf_counter() - t)))
            return lags

        async def main() -> tuple[tuple[float, int | None], list[float], list[float]]:
            flooded, steady = await asyncio.gather(flood(), paced(30, 4.0))
            at_rate = await paced(200, 3.0)
            return flooded, steady, at_rate

        (rate, code), lags, at_rate = asyncio.run(main())
        print(
            f"flood: {rate:.0f} messages/s, closed {code}; the steady stream: {len(lags)} "
            f"answers, worst {max(lags) * 1e3:.0f} ms; at the rate: {len(at_rate)}"
        )
        assert code == 1008 and rate > 1000
        assert len(lags) >= 30 and max(lags) < 2.0  # ≈120 on an idle machine; never stalled
        assert len(at_rate) > 100  # answered one by one, never closed
        assert proc.poll() is None


def test_half_open_streams_give_back_their_places(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Clients that vanish without a close (their socket open, nothing read or answered, not
    even a ping) hold every place among MMITF_MAX_STREAMS; the pings find them out and their
    places and MediaPipe instances come back."""
    env = {"MMITF_LOG_LEVEL": "warning", "MMITF_MAX_STREAMS": "3", "MMITF_STREAM_PING_S": "1"}
    with running_service(tmp_path, **env) as (proc, port):
        before = resources(proc.pid)
        half_open = []
        for _ in range(3):
            sock = _raw_stream(port)
            sock.sendall(_frame(0x1, json.dumps(body()).encode()))  # one frame, then silence
            half_open.append(sock)

        async def try_stream() -> int | None:
            async with websockets.connect(f"ws://127.0.0.1:{port}/stream") as ws:
                try:
                    await ws.send(json.dumps(body()))
                    m = json.loads(await asyncio.wait_for(ws.recv(), 10))
                    return 0 if m["type"] == "prediction" else -1
                except websockets.ConnectionClosed as exc:
                    return exc.rcvd.code if exc.rcvd else None

        assert asyncio.run(try_stream()) == 1013  # full: try again later
        time.sleep(3.0)  # ping after 1 s, no pong within 1 s: closed
        assert asyncio.run(try_stream()) == 0
        for sock in half_open:
            sock.close()
        time.sleep(1.0)
        after = resources(proc.pid)
        assert after["threads"] <= before["threads"] + 1, (before, after)
        assert after["open_files"] <= before["open_files"] + 2, (before, after)
