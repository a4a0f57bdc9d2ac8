"""A stream (``WS /stream``) that survives the service restarting:

    async with client.stream(objects=[{"label": "mug", "centroid": [320, 400]}]) as s:
        await s.send_frame(jpeg)                 # or s.send_keypoints(w, h, hands)
        async for m in s:                        # Prediction, or FrameError for a bad frame
            for e in m.events: ...

When the service closes the stream to go away or restart (1001, 1012), or is not ready yet or
full (1013), or the connection drops, the stream reconnects with backoff (up to
``reconnect_s``), sends its objects and config again, and goes on; frames sent meanwhile wait
for the new connection. Any other close (1008: the auth message or a flood; 1002/1007/1009: a
broken message) ends it with :class:`StreamClosed`; a handshake refused by HTTP (401 without a
valid key, 429 over the key's limits) raises that error (``Unauthorized``, ``RateLimited``).
"""

from __future__ import annotations

import asyncio
import json
import random
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import websockets

from mmitf_client.bodies import keypoints_body
from mmitf_client.errors import ConnectionFailed, MmitfError, from_response
from mmitf_client.results import Prediction
from mmitf_client.space import camera_json

RECONNECT_CODES = frozenset({1001, 1006, 1011, 1012, 1013})


@dataclass(frozen=True)
class FrameError:
    """An error message of the stream: ``seq`` names the frame it is about (None for a bad
    control message); the stream goes on."""

    code: str
    message: str
    seq: int | None


class StreamClosed(MmitfError):
    """The service closed the stream for good (``code``: the websocket close code)."""


class Stream:
    def __init__(
        self,
        base_url: str,
        *,
        objects: Sequence[dict[str, Any]] | None = None,
        config: dict[str, Any] | None = None,
        api_key: str | None = None,
        reconnect_s: float = 30.0,
    ) -> None:
        url = base_url.rstrip("/")
        self.url = (
            "wss://" + url[8:] if url.startswith("https://") else "ws://" + url.split("://", 1)[-1]
        ) + "/stream"
        self.objects = list(objects) if objects is not None else None
        self.config = dict(config or {})
        if "camera" in self.config:
            self.config["camera"] = camera_json(self.config["camera"])
        self.api_key = api_key
        self.reconnect_s = reconnect_s
        self.reconnects = 0
        self._ws: Any = None
        self._connected = asyncio.Event()
        self._closed = False
        self._lock = asyncio.Lock()
        # reconnections since the last answer: their backoff and deadline span connections that
        # open and are closed at once (1013: the service is full)
        self._failing_since: float | None = None
        self._failures = 0

    async def __aenter__(self) -> Stream:
        await self._connect()
        return self

    async def __aexit__(self, *_: object) -> None:
        await self.close()

    async def close(self) -> None:
        self._closed = True
        self._connected.clear()
        if self._ws is not None:
            await self._ws.close()

    async def set_objects(self, objects: Sequence[dict[str, Any]]) -> None:
        self.objects = list(objects)
        await self._send(json.dumps({"type": "objects", "objects": self.objects}))

    async def set_config(self, **config: Any) -> None:
        """Sets every config key at once (``model``, ``top_k``, ``max_hands``, ``camera`` and
        the event settings: ``docs/api.md``); kept for reconnections."""
        if "camera" in config:
            config["camera"] = camera_json(config["camera"])
        self.config = config
        await self._send(json.dumps({"type": "config", **config}))

    async def send_frame(self, image: bytes, depth: bytes | None = None) -> None:
        """One JPEG or PNG frame, and its aligned depth (a 16-bit PNG: the config's camera
        must be set), sent together in one message."""
        if depth is None:
            await self._send(bytes(image))
            return
        frame = bytes(image)
        await self._send(b"RGBD" + len(frame).to_bytes(4, "big") + frame + bytes(depth))

    async def send_keypoints(
        self,
        width: int,
        height: int,
        hands: Sequence[Any],
        objects: Sequence[dict[str, Any]] | None = None,
    ) -> None:
        objs = objects if objects is not None else (self.objects or [])
        await self._send(json.dumps(keypoints_body(width, height, hands, objs)))

    def __aiter__(self) -> Stream:
        return self

    async def __anext__(self) -> Prediction | FrameError:
        while True:
            if self._closed:
                raise StopAsyncIteration
            await self._wait_connected()
            try:
                message = await self._ws.recv()
            except websockets.ConnectionClosed as exc:
                await self._on_closed(exc)
                continue
            m = json.loads(message)
            if m.get("type") == "prediction":
                self._failing_since, self._failures = None, 0
                return Prediction.of(m)
            if m.get("type") == "error":
                err = m.get("error", {})
                return FrameError(str(err.get("code")), str(err.get("message")), m.get("seq"))

    # -- the connection

    async def _connect(self) -> None:
        headers = {"X-API-Key": self.api_key} if self.api_key else {}
        while True:
            now = time.monotonic()
            if self._failing_since is None:
                self._failing_since = now
            elif now - self._failing_since > self.reconnect_s:
                raise ConnectionFailed(f"no answer from {self.url} for {self.reconnect_s:g} s")
            if self._failures:
                wait = min(2.0, 0.1 * 2 ** (self._failures - 1)) * (0.5 + random.random() / 2)
                await asyncio.sleep(wait)
            self._failures += 1
            try:
                ws = await websockets.connect(
                    self.url, additional_headers=headers, max_size=None, open_timeout=10
                )
                if self.objects is not None:
                    await ws.send(json.dumps({"type": "objects", "objects": self.objects}))
                if self.config:
                    await ws.send(json.dumps({"type": "config", **self.config}))
            except websockets.InvalidStatus as exc:  # refused by HTTP: 401, 429, 503 ...
                status = exc.response.status_code
                try:
                    payload = json.loads(exc.response.body or b"")
                except ValueError:
                    payload = None
                err = from_response(status, payload, exc.response.headers)
                if status < 500:
                    raise err from exc
                continue
            except (OSError, websockets.InvalidHandshake, TimeoutError) as exc:
                if time.monotonic() - self._failing_since > self.reconnect_s:
                    raise ConnectionFailed(f"cannot open {self.url}: {exc!r}") from exc
                continue
            except websockets.ConnectionClosed as exc:  # closed at once (1013: not ready)
                if exc.rcvd is not None and exc.rcvd.code not in RECONNECT_CODES:
                    raise StreamClosed(exc.rcvd.reason, code=str(exc.rcvd.code)) from exc
                continue
            if self._closed:  # closed while this connection was being made
                await ws.close()
                return
            self._ws = ws
            self._connected.set()
            return

    async def _on_closed(self, exc: websockets.ConnectionClosed) -> None:
        code = exc.rcvd.code if exc.rcvd is not None else 1006
        if self._closed:
            return
        if code not in RECONNECT_CODES:
            self._closed = True
            reason = exc.rcvd.reason if exc.rcvd is not None else ""
            raise StreamClosed(f"the service closed the stream: {reason}", code=str(code))
        async with self._lock:
            if self._ws is not None and self._ws.protocol.close_code is not None:
                self._connected.clear()
                self.reconnects += 1
                await self._connect()

    async def _wait_connected(self) -> None:
        if self._closed:
            raise StreamClosed("the stream is closed", code="closed")
        try:
            await asyncio.wait_for(self._connected.wait(), self.reconnect_s)
        except TimeoutError as exc:
            raise ConnectionFailed(f"no connection to {self.url}") from exc

    async def _send(self, data: str | bytes) -> None:
        while True:
            if self._closed:
                raise StreamClosed("the stream is closed", code="closed")
            await self._wait_connected()
            try:
                await self._ws.send(data)
                return
            except websockets.ConnectionClosed as exc:
                await self._on_closed(exc)
