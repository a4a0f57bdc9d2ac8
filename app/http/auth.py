"""The access policy (:mod:`app.access`) in front of the HTTP routes and the websocket: one pure
ASGI middleware, :class:`Guard`, that sets the request id and asks the policy about each
request's key and rate before routing (FastAPI's own dependencies would run after routing, and
would have to be remembered on every new route). A refusal is the error's response
(:mod:`app.http.errors`), which also refuses a websocket's handshake. A websocket that could not
send its key in a header (a browser) may send ``{"type": "auth", "key": ...}`` as its first
message instead (:func:`authenticated_by_message`)."""

from __future__ import annotations

import asyncio
from typing import Any

import orjson
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.access import REQUEST_ID_HEADER, AccessPolicy, Caller
from app.errors import ServiceError, request_id
from app.http.errors import error_response
from app.inference.queue_contract import origin

CALLER_SCOPE_KEY = "mmitf.caller"  # the request's Caller, for the stream to claim its place


class Guard:
    """Request ids, keys and rate limits for HTTP and websocket scopes (see the module)."""

    def __init__(self, app: ASGIApp, policy: AccessPolicy) -> None:
        self.app = app
        self.policy = policy

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        rid = self.policy.request_id(scope["headers"])
        token, came_by = request_id.set(rid), origin.set("http" if kind == "http" else "websocket")
        try:
            await self._guarded(scope, receive, send, rid.encode())
        finally:
            request_id.reset(token)
            origin.reset(came_by)

    async def _guarded(self, scope: Scope, receive: Receive, send: Send, rid: bytes) -> None:
        async def send_with_id(message: Message) -> None:
            if message["type"] in ("http.response.start", "websocket.http.response.start"):
                message = {**message, "headers": [*message.get("headers", []),
                                                  (REQUEST_ID_HEADER, rid)]}  # fmt: skip
            await send(message)

        client = scope.get("client")
        try:
            caller = self.policy.check(
                scope["path"],
                scope["headers"],
                client[0] if client else None,
                key_by_message=scope["type"] == "websocket",
            )
        except ServiceError as err:
            await _refuse(err, scope, receive, send_with_id)
            return
        scope[CALLER_SCOPE_KEY] = caller
        await self.app(scope, receive, send_with_id)


async def authenticated_by_message(
    ws: Any, policy: AccessPolicy, caller: Caller, wait_s: float = 10.0
) -> Caller | None:
    """``caller`` with its key, when a stream's first message, within ``wait_s``, is ``{"type":
    "auth", "key": ...}`` with an accepted key (for a client that cannot send headers: a
    browser); else ``None``."""
    try:
        message = await asyncio.wait_for(ws.receive(), wait_s)
        payload = orjson.loads(message.get("text") or b"")
    except (TimeoutError, RuntimeError, orjson.JSONDecodeError):
        return None
    except Exception:  # the client went away (Starlette's WebSocketDisconnect)
        return None
    if isinstance(payload, dict) and set(payload) == {"type", "key"} and payload["type"] == "auth":
        key = policy.authenticate(payload["key"])
        if key is not None:
            return Caller(key, policy.identity(key, ""), False)
    return None


async def _refuse(err: ServiceError, scope: Scope, receive: Receive, send: Send) -> None:
    """``err`` as the response; a websocket's handshake is refused with it (the ASGI websocket
    denial response, which uvicorn implements), once its ``websocket.connect`` is read."""
    if scope["type"] == "websocket":
        await receive()
    await error_response(err)(scope, receive, send)
