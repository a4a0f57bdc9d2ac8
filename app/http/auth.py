"""Who may call the service, how often, and the id each request carries.

- **API keys** (off unless set): ``MMITF_API_KEYS`` (keys, comma-separated or a JSON list) and/or
  ``MMITF_API_KEYS_FILE`` (one key per line as ``name:sha256-hex`` or ``sha256-hex``, so that the
  keys themselves need not be on the machine; ``#`` starts a comment). A request presents its
  key as ``Authorization: Bearer <key>`` or ``X-API-Key: <key>``; a websocket may instead send
  ``{"type": "auth", "key": ...}`` as its first message (a browser cannot set headers on one).
  The presented key is hashed and compared with every stored digest in constant time; a missing,
  malformed or wrong key gets the same 401, with ``WWW-Authenticate: Bearer``, in the same time.
  ``/healthz`` and ``/readyz`` (``MMITF_OPEN_PROBES``) and ``/metrics``
  (``MMITF_OPEN_METRICS``) stay open unless those settings say otherwise, as do the demo page's
  files (``MMITF_DEMO``; the page sends the key it is given); every other path, the unknown ones
  included, needs a key.
- **Rate limits** (off unless set): ``MMITF_RATE_LIMIT`` requests a second per key (per client
  address without keys), in bursts of ``MMITF_RATE_BURST``, and ``MMITF_STREAMS_PER_KEY``
  streams open at once per key; beyond either a 429 with ``Retry-After``.
- **Request ids**: ``X-Request-ID`` is taken when the client sends a sane one (1 to 128 of
  ``A-Za-z0-9._:-``), else made; it is echoed on the response, put in every error body and in
  every log line written while the request runs.

One pure ASGI middleware, :class:`Guard`, checks keys and rate limits and sets the request id in
front of the routes (FastAPI's own dependencies would run after routing, and would have to be
remembered on every new route); a refusal is the error's response (``app/http/errors.py``),
which also refuses a websocket's handshake. :meth:`Guard.authenticate` is the one check of a key,
for headers and a stream's auth message; the stream claims its key's place
(:meth:`Guard.claim_stream`) once it knows the key, however it was sent.
"""

from __future__ import annotations

import hashlib
import hmac
import itertools
import math
import os
import re
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.errors import ServiceError, request_id
from app.http.errors import error_response

REQUEST_ID_HEADER = b"x-request-id"
KEY_SCOPE_KEY = "mmitf.key"  # the name of the key a request presented in its headers
_SANE_ID = re.compile(rb"[A-Za-z0-9._:-]{1,128}")
OPEN_PROBES = ("/healthz", "/readyz", "/v2/health/live", "/v2/health/ready")
OPEN_METRICS = ("/metrics",)
DEMO_FILES = ("/demo", "/demo/demo.js", "/demo/demo.css")  # app/http/demo.py (MMITF_DEMO)
AUTH_SCOPE_KEY = "mmitf.auth"  # a websocket that must still send its key in a message


class Unauthorized(ServiceError):
    status = 401
    code = "unauthorized"

    def __init__(self) -> None:
        # one message for a missing, malformed or wrong key: nothing says which it was
        super().__init__(
            "a valid API key is needed: send it as `Authorization: Bearer <key>` or "
            "`X-API-Key: <key>`"
        )

    def headers(self) -> dict[str, str]:
        return {"WWW-Authenticate": 'Bearer realm="mmitf"'}


class TooManyRequests(ServiceError):
    status = 429
    code = "rate_limited"

    def __init__(self, message: str, retry_after_s: float) -> None:
        super().__init__(message)
        self.retry_after_s = max(1, math.ceil(retry_after_s))

    def headers(self) -> dict[str, str]:
        return {"Retry-After": str(self.retry_after_s)}


class KeysError(ValueError):
    """The keys file cannot be read or holds a line that is not a key digest."""


def _digest(key: str | bytes) -> bytes:
    return hashlib.sha256(key.encode() if isinstance(key, str) else key).digest()


@dataclass
class KeyRing:
    """The accepted keys' sha256 digests, each with a name for logs and limits."""

    digests: list[tuple[bytes, str]] = field(default_factory=list)

    @classmethod
    def load(cls, keys: Iterable[str], file: Path | None) -> KeyRing:
        ring = cls()
        for key in keys:
            if key:
                d = _digest(key)
                ring.digests.append((d, f"key-{d.hex()[:8]}"))
        if file is not None:
            try:
                lines = Path(file).read_text().splitlines()
            except OSError as exc:
                raise KeysError(f"MMITF_API_KEYS_FILE {file} cannot be read: {exc}") from exc
            for n, raw in enumerate(lines, 1):
                line = raw.split("#", 1)[0].strip()
                if not line:
                    continue
                name, _, hexed = line.rpartition(":")
                if not re.fullmatch(r"[0-9a-fA-F]{64}", hexed):
                    raise KeysError(
                        f"{file}:{n}: expected `name:sha256-hex` or `sha256-hex` (64 hex digits; "
                        "make one with `printf %s KEY | sha256sum`)"
                    )
                ring.digests.append((bytes.fromhex(hexed), name or f"key-{hexed[:8].lower()}"))
        return ring

    @property
    def enabled(self) -> bool:
        return bool(self.digests)

    def check(self, presented: bytes | None) -> str | None:
        """The name of the key ``presented`` is, or None; every digest is compared, in
        constant time, whatever matches."""
        candidate = _digest(presented or b"\0no key")
        found = None
        for digest, name in self.digests:
            if hmac.compare_digest(candidate, digest) and presented:
                found = name
        return found


def presented_key(headers: Iterable[tuple[bytes, bytes]]) -> bytes | None:
    """The key a request's headers carry (Bearer or X-API-Key), if any."""
    for k, v in headers:
        if k == b"authorization":
            scheme, _, token = v.partition(b" ")
            if scheme.lower() == b"bearer" and token.strip():
                return token.strip()
        elif k == b"x-api-key" and v.strip():
            return v.strip()
    return None


class TokenBucket:
    """``rate`` a second, ``burst`` at most: :meth:`take` is 0 when a token was there (and is
    taken), else the seconds until one will be."""

    def __init__(self, rate: float, burst: float) -> None:
        self.rate, self.burst = rate, max(1.0, burst)
        self.tokens, self.at = self.burst, time.monotonic()

    def take(self) -> float:
        now = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (now - self.at) * self.rate)
        self.at = now
        if self.tokens >= 1:
            self.tokens -= 1
            return 0.0
        return (1 - self.tokens) / self.rate


class Bucket:
    """A :class:`TokenBucket` per identity (a key's name, or a client's address)."""

    def __init__(self, rate: float, burst: float) -> None:
        self.rate, self.burst = rate, max(1.0, burst)
        self._buckets: dict[str, TokenBucket] = {}

    def take(self, who: str) -> float:
        bucket = self._buckets.get(who)
        if bucket is None:
            if len(self._buckets) > 10_000:  # forget the full ones (a scan of many addresses)
                now = time.monotonic()
                self._buckets = {k: b for k, b in self._buckets.items()
                                 if b.tokens + (now - b.at) * b.rate < b.burst}  # fmt: skip
            bucket = self._buckets[who] = TokenBucket(self.rate, self.burst)
        return bucket.take()


class Guard:
    """API keys, rate limits and request ids, for HTTP and websocket scopes (see the module)."""

    def __init__(self, app: ASGIApp, state: Any) -> None:
        self.app = app
        self.state = state
        s = state.settings
        self.keys = KeyRing.load(s.api_keys or [], s.api_keys_file)
        self.open = (
            (OPEN_PROBES if s.open_probes else ())
            + (OPEN_METRICS if s.open_metrics else ())
            + (DEMO_FILES if s.demo else ())
        )
        self.bucket = Bucket(s.rate_limit, s.rate_burst) if s.rate_limit > 0 else None
        self.streams_per_key = s.streams_per_key
        self.streams: dict[str, int] = {}
        state.guard = self  # the stream asks it for the key of an auth message, and its place
        # ids made for requests that bring none: 32 hex digits as a uuid4's, a random prefix per
        # process and a counter (a uuid4 a request was a measurable share of the loop's time)
        self._id_prefix = os.urandom(8).hex()
        self._ids = itertools.count()

    def request_id(self, headers: Iterable[tuple[bytes, bytes]]) -> str:
        """The request's ``X-Request-ID`` when it sent a sane one, else a new one."""
        for k, v in headers:
            if k == REQUEST_ID_HEADER:
                if _SANE_ID.fullmatch(v):
                    return v.decode()
                break
        return f"{self._id_prefix}{next(self._ids):016x}"

    def identity(self, scope: Scope, key_name: str | None) -> str:
        if key_name is not None:
            return key_name
        client = scope.get("client")
        return f"addr-{client[0]}" if client else "addr-unknown"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        rid = self.request_id(scope["headers"])
        token = request_id.set(rid)
        try:
            await self._guarded(scope, receive, send, rid.encode())
        finally:
            request_id.reset(token)

    async def _guarded(self, scope: Scope, receive: Receive, send: Send, rid: bytes) -> None:
        kind = scope["type"]

        async def send_with_id(message: Message) -> None:
            if message["type"] in ("http.response.start", "websocket.http.response.start"):
                message = {**message, "headers": [*message.get("headers", []),
                                                  (REQUEST_ID_HEADER, rid)]}  # fmt: skip
            await send(message)

        path = scope["path"]
        key_name = None
        if self.keys.enabled and path not in self.open:
            presented = presented_key(scope["headers"])
            key_name = self.authenticate(presented)
            if key_name is None:
                if kind != "websocket" or presented is not None:
                    await _refuse(Unauthorized(), scope, receive, send_with_id)
                    return
                # a browser cannot send headers on a websocket: the stream asks for an auth
                # message first (app/http/stream.py)
                scope[AUTH_SCOPE_KEY] = True
            scope[KEY_SCOPE_KEY] = key_name
        if self.bucket is not None and path not in self.open:
            wait = self.bucket.take(self.identity(scope, key_name))
            if wait > 0:
                err = TooManyRequests(
                    f"over {self.bucket.rate:g} requests a second for this "
                    f"{'key' if key_name else 'client'} (MMITF_RATE_LIMIT)",
                    wait,
                )
                await _refuse(err, scope, receive, send_with_id)
                return
        await self.app(scope, receive, send_with_id)

    def authenticate(self, key: object) -> str | None:
        """The name of the key presented, if it is one: the one check of a key, for a request's
        headers and a stream's auth message alike (bytes, or a message's string)."""
        raw = key.encode() if isinstance(key, str) else key if isinstance(key, bytes) else None
        return self.keys.check(raw)

    def claim_stream(self, who: str) -> bool:
        """A place for one more stream of ``who`` under ``MMITF_STREAMS_PER_KEY``, if there is
        one (:meth:`release_stream` gives it back)."""
        if self.streams_per_key and self.streams.get(who, 0) >= self.streams_per_key:
            return False
        self.streams[who] = self.streams.get(who, 0) + 1
        return True

    def release_stream(self, who: str) -> None:
        left = self.streams.get(who, 1) - 1
        if left > 0:
            self.streams[who] = left
        else:
            self.streams.pop(who, None)


async def websocket_authenticated(ws: Any, guard: Guard, wait_s: float = 10.0) -> str | None:
    """The key's name when a stream's first message, within ``wait_s``, is ``{"type": "auth",
    "key": ...}`` with an accepted key (for a client that cannot send headers: a browser)."""
    import asyncio

    import orjson

    try:
        message = await asyncio.wait_for(ws.receive(), wait_s)
        payload = orjson.loads(message.get("text") or b"")
    except (TimeoutError, RuntimeError, orjson.JSONDecodeError):
        return None
    except Exception:  # the client went away (Starlette's WebSocketDisconnect)
        return None
    if isinstance(payload, dict) and set(payload) == {"type", "key"} and payload["type"] == "auth":
        return guard.authenticate(payload["key"])
    return None


async def _refuse(err: ServiceError, scope: Scope, receive: Receive, send: Send) -> None:
    """``err`` as the response; a websocket's handshake is refused with it (the ASGI websocket
    denial response, which uvicorn implements), once its ``websocket.connect`` is read."""
    if scope["type"] == "websocket":
        await receive()
    await error_response(err)(scope, receive, send)
