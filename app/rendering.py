"""How a :class:`~app.errors.ServiceError` is answered, on every protocol the service speaks: the
one place that turns an error into what a client reads (``docs/api.md``, "Errors").

- ``http``: ``{"error": {"code", "message", "request_id"}}`` with the error's status and headers
  (``Retry-After``, ``WWW-Authenticate``, a 405's ``Allow``);
- ``v2``: the Open Inference Protocol's ``{"error": "<message>"}``, same status and headers;
- ``ws``: a stream's ``{"type": "error", "error": {...}, "seq"?}`` message; an error that ends
  the stream closes it with :func:`close_code`'s code and the message as its reason;
- gRPC (:func:`grpc_status`): the status code its HTTP status stands for, the same message, and
  trailing metadata: ``x-request-id``, and on a refusal worth retrying ``retry-after`` (seconds,
  as HTTP's header) and ``grpc-retry-pushback-ms`` (gRPC's own retry hint, gRFC A6). Overload
  and rate limits are ``RESOURCE_EXHAUSTED``; not ready and draining ``UNAVAILABLE``.
"""

from __future__ import annotations

from typing import Any, Literal

from app.errors import ServiceError, request_id

Protocol = Literal["http", "v2", "ws"]

# gRPC's status codes by name (grpc.StatusCode's), by the HTTP status a ServiceError carries
GRPC_CODES = {
    400: "INVALID_ARGUMENT",
    401: "UNAUTHENTICATED",
    404: "NOT_FOUND",
    413: "RESOURCE_EXHAUSTED",
    415: "INVALID_ARGUMENT",
    422: "INVALID_ARGUMENT",
    429: "RESOURCE_EXHAUSTED",
    499: "CANCELLED",
    503: "UNAVAILABLE",
    504: "DEADLINE_EXCEEDED",
}
# 503s that say the service is busy, not that it is away
OVERLOAD = frozenset({"queue_full", "overloaded", "streams_full"})
# a websocket's close codes (RFC 6455) for what ends a stream
GOING_AWAY, POLICY_VIOLATION, INTERNAL_ERROR, TRY_AGAIN_LATER = 1001, 1008, 1011, 1013


def render(
    err: ServiceError, protocol: Protocol = "http", seq: int | None = None
) -> dict[str, Any]:
    """The error's body as ``protocol`` has it (its status is ``err.status``, its headers
    ``err.headers()``); ``seq``: the stream's frame it answers."""
    if protocol == "v2":
        return {"error": err.message}
    body = err.body()
    if protocol == "http":
        return body
    return {"type": "error", **body, **({} if seq is None else {"seq": seq})}


def grpc_status(err: ServiceError) -> tuple[str, str, tuple[tuple[str, str], ...]]:
    """The error as a gRPC call ends with it: the status code's name, the message, trailers."""
    code = "RESOURCE_EXHAUSTED" if err.status == 503 and err.code in OVERLOAD else None
    code = code or GRPC_CODES.get(err.status, "INTERNAL")
    trailers: list[tuple[str, str]] = [("x-request-id", request_id.get() or "")]
    retry = err.headers().get("Retry-After")
    if retry is not None:
        ms = str(int(float(retry) * 1000))
        trailers += [("retry-after", retry), ("grpc-retry-pushback-ms", ms)]
    return code, err.message, tuple(trailers)


def close_code(err: ServiceError) -> int:
    """The websocket close code for an error that ends a stream: going away (a drain), policy
    violation (no key, a flood), try again later (no place now), internal error."""
    if err.code == "draining":
        return GOING_AWAY
    if err.status == 401 or err.code == "stream_flood":
        return POLICY_VIOLATION
    if err.status in (429, 503):
        return TRY_AGAIN_LATER
    return INTERNAL_ERROR
