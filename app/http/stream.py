"""WS /stream: a stream session (:mod:`app.streams.session`) over a websocket, one connection per
camera. The protocol (``docs/api.md``, "Streams"):

- binary messages: one encoded frame each (JPEG or PNG), or a frame and its depth in one
  message (:func:`rgbd`: ``RGBD``, the colour frame's length as 4 bytes big-endian, the colour
  frame, the depth PNG), the stream's camera set by its config (``docs/depth.md``);
- text messages, JSON: a keypoints request (the body of ``POST /predict``),
  ``{"type": "objects", "objects": [...]}``, ``{"type": "config", ...}``
  (:mod:`app.streams.messages`), and first, when keys are set and the handshake had none (a
  browser cannot send headers here), ``{"type": "auth", "key": ...}``;
- each frame answered with ``POST /predict``'s answer plus ``"type": "prediction"``, ``"seq"``,
  ``"dropped"`` and ``"events"``; a bad message or a failed frame with ``{"type": "error",
  "error": {...}, "seq"?}``, the connection staying open; a stream that ends is closed with the
  code :func:`app.rendering.close_code` gives (1001 on a drain, 1008 without a key or on a
  flood, 1013 when it has no place).

A message over ``MMITF_MAX_BODY_BYTES`` is refused as it comes (a frame's takes its ``seq``).
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

import orjson
from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from app.access import Caller
from app.errors import InvalidInput, PayloadTooLarge, ServiceError
from app.http.auth import CALLER_SCOPE_KEY, authenticated_by_message
from app.observation import keypoints_request
from app.rendering import POLICY_VIOLATION, close_code, render
from app.state import ServiceState
from app.streams import messages
from app.streams.session import Head, ImageWork, KeypointsWork, Outcome, StreamSession

router = APIRouter(tags=["stream"])


@router.websocket("/stream")
async def stream(ws: WebSocket) -> None:
    """A camera's frames in, a prediction per processed frame out (see the module's doc)."""
    state: ServiceState = ws.app.state.service
    caller: Caller = ws.scope[CALLER_SCOPE_KEY]
    await ws.accept()
    if caller.key_pending:
        by_message = await authenticated_by_message(ws, state.access, caller)
        if by_message is None:
            state.metrics.rejected.labels("unauthorized").inc()
            reason = 'unauthorized: send the API key in a header, or first {"type": "auth", ...}'
            await ws.close(code=POLICY_VIOLATION, reason=reason)
            return
        caller = by_message
    session = StreamSession(state, caller, "websocket", _head)
    try:
        session.open()
    except ServiceError as err:
        await _close(ws, err)
        return
    async with session.beside(_send(ws, session)) as sender:
        await _read(ws, session)
        if session.closing is not None:  # the session ends it: its last answer, then the close
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(asyncio.shield(sender), state.settings.drain_s + 1)


RGBD = b"RGBD"


def rgbd(message: bytes) -> ImageWork:
    """A binary frame: an encoded frame, or ``RGBD`` + the colour frame's length (4 bytes,
    big-endian) + the colour frame + its depth (a 16-bit PNG); a 422 when that does not add up."""
    if not message.startswith(RGBD):
        return ImageWork(message)
    head = len(RGBD) + 4
    size = int.from_bytes(message[len(RGBD) : head], "big") if len(message) >= head else -1
    if size <= 0 or head + size >= len(message):
        raise InvalidInput(
            f"an RGBD message is 'RGBD', the colour frame's length (4 bytes, big-endian), the "
            f"colour frame, then the depth PNG: this one's {len(message)} bytes do not hold that",
            code="invalid_depth",
        )
    return ImageWork(message[head : head + size], depth=message[head + size :])


def _head(message: bytes | dict[str, Any]) -> Head:
    """A frame's head: a binary frame is served by the stream's model; a keypoints request by
    the one it names, if it names one."""
    if isinstance(message, bytes):
        return Head(None, False, lambda: rgbd(message))
    named = message.get("model")

    def parse() -> KeypointsWork:
        request = keypoints_request(message)
        return KeypointsWork(request, request.model)

    return Head(named if isinstance(named, str) else None, False, parse)


async def _read(ws: WebSocket, session: StreamSession) -> None:
    settings = session.state.settings
    while session.closing is None:
        try:
            message = await ws.receive()
        except (WebSocketDisconnect, RuntimeError):
            return
        if message["type"] == "websocket.disconnect":
            return
        if not session.paced():  # over the rate: dropped unread, as cheaply as it can be
            continue
        data, text = message.get("bytes"), message.get("text")
        # a text's characters: at most its UTF-8 bytes
        if len(data if data is not None else text or "") > settings.max_body_bytes:
            err = PayloadTooLarge(f"the message is over {settings.max_body_bytes} bytes, the "
                                  "most taken (MMITF_MAX_BODY_BYTES)")  # fmt: skip
            session.report(err, None, session.next_seq() if data is not None else None)
            continue
        if data is not None:
            session.offer_frame(data)
        elif text is not None:
            try:
                _text(session, text)
            except ServiceError as err:
                session.report(err, None)


def _text(session: StreamSession, text: str) -> None:
    state = session.state
    served = state.predictor.models if state.predictor is not None else {}
    parsed = messages.parse_text(text, state.settings, served)
    if isinstance(parsed, messages.Config):
        session.configure(parsed)
    elif isinstance(parsed, list):
        session.set_objects(parsed)
    else:
        session.offer_frame(parsed)


async def _send(ws: WebSocket, session: StreamSession) -> None:
    try:
        async for outcome in session.answers():
            await ws.send_text(orjson.dumps(_rendered(outcome)).decode())
    except Exception:  # the client went away mid-send
        return
    if session.closing is not None:
        await _close(ws, session.closing)


def _rendered(outcome: Outcome) -> dict[str, Any]:
    if outcome.error is not None:
        return render(outcome.error, "ws", outcome.seq)
    assert outcome.answer is not None  # a websocket sends no graph tensors
    return {**outcome.answer, "type": "prediction", "seq": outcome.seq,
            "dropped": outcome.dropped, "events": outcome.events}  # fmt: skip


async def _close(ws: WebSocket, err: ServiceError) -> None:
    reason = err.message.encode()[:123].decode(errors="ignore")  # a close reason's most
    with contextlib.suppress(Exception):  # closed meanwhile
        await ws.close(code=close_code(err), reason=reason)
