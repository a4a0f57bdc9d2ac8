"""Who may call the service, and how often: one :class:`AccessPolicy` for every transport (HTTP,
the websocket, gRPC). A transport only reads what it carries (headers or metadata, the peer's
address) and hands it here; the rules are in ``docs/operations.md`` ("Keys and limits").

- **Who a client is** (:meth:`AccessPolicy.identity`): the name of the API key it presented;
  without keys, its address without the port, so that every connection of one client counts as
  one (a gRPC channel's peer is ``ipv4:ADDRESS:PORT``; a browser's websocket and its HTTP
  requests come from one address too). A request from a trusted proxy (``MMITF_TRUSTED_PROXIES``)
  is the address it forwards: the last one of ``X-Forwarded-For`` (header or metadata) that is
  not itself a trusted proxy.
- **Keys** (:meth:`AccessPolicy.authenticate`): ``Authorization: Bearer <key>`` or
  ``X-API-Key: <key>``, each compared with every stored digest in constant time.
- **Rate** (``MMITF_RATE_LIMIT``, ``MMITF_RATE_BURST``): one token bucket per identity, taken by
  every request, call and stream opened on any transport.
- **Streams per client** (``MMITF_STREAMS_PER_KEY``): :meth:`AccessPolicy.claim_stream`.
- **Request ids**: ``X-Request-ID`` (header or metadata) when sane, else one made here.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import itertools
import os
import re
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from app.errors import TooManyRequests, Unauthorized
from app.settings import Settings

Headers = Iterable[tuple[bytes, bytes]]  # lower-case names, as ASGI and gRPC metadata carry them
REQUEST_ID_HEADER = b"x-request-id"
_SANE_ID = re.compile(rb"[A-Za-z0-9._:-]{1,128}")
# the probes, open with MMITF_OPEN_PROBES: HTTP's paths and gRPC's methods that say the same
OPEN_PROBES = (
    "/healthz",
    "/readyz",
    "/v2/health/live",
    "/v2/health/ready",
    "/grpc.health.v1.Health/Check",
    "/grpc.health.v1.Health/Watch",
    "/inference.GRPCInferenceService/ServerLive",
    "/inference.GRPCInferenceService/ServerReady",
)
OPEN_METRICS = ("/metrics",)
DEMO_FILES = ("/demo", "/demo/demo.js", "/demo/demo.css")  # app/http/demo.py (MMITF_DEMO)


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


def presented_key(headers: Headers) -> bytes | None:
    """The key a request's headers (or a call's metadata) carry, Bearer or X-API-Key, if any."""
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


class Buckets:
    """A :class:`TokenBucket` per identity."""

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


@dataclass(frozen=True)
class Caller:
    """Who a request or stream comes from: its key's name (``None`` without one), its identity
    (the key's name, else ``addr-<address>``), and whether it must still send its key in a
    message (a browser's websocket, which cannot set headers)."""

    key: str | None
    identity: str
    key_pending: bool = False


class AccessPolicy:
    """Keys, rate limits, streams per client and request ids, for every transport (the module's
    doc)."""

    def __init__(self, settings: Settings) -> None:
        s = settings
        self.keys = KeyRing.load(s.api_keys or [], s.api_keys_file)
        self.open = frozenset(
            (OPEN_PROBES if s.open_probes else ())
            + (OPEN_METRICS if s.open_metrics else ())
            + (DEMO_FILES if s.demo else ())
        )
        self.buckets = Buckets(s.rate_limit, s.rate_burst) if s.rate_limit > 0 else None
        self.streams_per_client = s.streams_per_key
        self.streams: dict[str, int] = {}
        self.proxies = [ipaddress.ip_network(p, strict=False) for p in s.trusted_proxies]
        # ids made for requests that bring none: 32 hex digits as a uuid4's, a random prefix per
        # process and a counter (a uuid4 a request was a measurable share of the loop's time)
        self._id_prefix = os.urandom(8).hex()
        self._ids = itertools.count()

    def request_id(self, headers: Headers) -> str:
        """The request's ``X-Request-ID`` when it sent a sane one, else a new one."""
        for k, v in headers:
            if k == REQUEST_ID_HEADER:
                if _SANE_ID.fullmatch(v):
                    return v.decode()
                break
        return f"{self._id_prefix}{next(self._ids):016x}"

    def address(self, peer: str | None, headers: Headers) -> str:
        """The client's address: the peer's (without its port), or where the peer is a trusted
        proxy the last address of ``X-Forwarded-For`` that is not one."""
        if peer is None:
            return "unknown"
        if not self.proxies or not self._trusted(peer):
            return peer
        hops = [h.strip() for k, v in headers if k == b"x-forwarded-for"
                for h in v.decode("latin-1").split(",")]  # fmt: skip
        for hop in reversed(hops):
            if hop and not self._trusted(hop):
                return hop
        return peer

    def _trusted(self, address: str) -> bool:
        try:
            ip = ipaddress.ip_address(address)
        except ValueError:
            return False
        return any(ip in net for net in self.proxies)

    def identity(self, key: str | None, address: str) -> str:
        return key if key is not None else f"addr-{address}"

    def authenticate(self, key: object) -> str | None:
        """The name of the key presented, if it is one: the one check of a key, for a request's
        headers or metadata and a stream's auth message alike (bytes, or a message's string)."""
        raw = key.encode() if isinstance(key, str) else key if isinstance(key, bytes) else None
        return self.keys.check(raw)

    def check(
        self, path: str, headers: Headers, peer: str | None, *, key_by_message: bool = False
    ) -> Caller:
        """Who calls ``path`` (an HTTP path, or a gRPC method's ``/service/method``), after its
        key and its rate are checked: :class:`Unauthorized` without an accepted key where keys are
        set (``key_by_message``: a websocket, which may send it as its first message instead),
        :class:`TooManyRequests` over the rate. Open paths are not checked."""
        address = self.address(peer, headers)
        if path in self.open:
            return Caller(None, self.identity(None, address))
        key, pending = None, False
        if self.keys.enabled:
            presented = presented_key(headers)
            key = self.authenticate(presented)
            if key is None:
                if not key_by_message or presented is not None:
                    raise Unauthorized()
                pending = True
        caller = Caller(key, self.identity(key, address), pending)
        if self.buckets is not None:
            wait = self.buckets.take(caller.identity)
            if wait > 0:
                raise TooManyRequests(
                    f"over {self.buckets.rate:g} requests a second for this "
                    f"{'key' if key else 'client'} (MMITF_RATE_LIMIT)",
                    wait,
                )
        return caller

    def claim_stream(self, caller: Caller) -> None:
        """A place for one more stream of ``caller`` under ``MMITF_STREAMS_PER_KEY``, or the 429
        (:meth:`release_stream` gives it back)."""
        who, most = caller.identity, self.streams_per_client
        if most and self.streams.get(who, 0) >= most:
            raise TooManyRequests(
                f"{most} streams are open for this {'key' if caller.key else 'client'}, "
                "the most it may (MMITF_STREAMS_PER_KEY)",
                1,
            )
        self.streams[who] = self.streams.get(who, 0) + 1

    def release_stream(self, caller: Caller) -> None:
        left = self.streams.get(caller.identity, 1) - 1
        if left > 0:
            self.streams[caller.identity] = left
        else:
            self.streams.pop(caller.identity, None)
