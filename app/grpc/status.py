"""The service's errors as gRPC status codes, and its keys, rate limits and request ids for gRPC
calls (the HTTP side's :class:`app.http.auth.Guard` does the checking: one check of a key).

A :class:`~app.errors.ServiceError` ends the call with the code its HTTP status stands for, the
same message, and trailing metadata: ``x-request-id``, and on a refusal worth retrying
``retry-after`` (seconds, as HTTP's header) and ``grpc-retry-pushback-ms`` (gRPC's own retry
hint, gRFC A6). Overload and rate limits are ``RESOURCE_EXHAUSTED``; not ready and draining
``UNAVAILABLE``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Awaitable, Callable
from typing import Any

import grpc

from app.errors import ServiceError, request_id
from app.http.auth import TooManyRequests, Unauthorized, presented_key

log = logging.getLogger("mmitf")

# by the HTTP status a ServiceError carries
CODES = {
    400: grpc.StatusCode.INVALID_ARGUMENT,
    401: grpc.StatusCode.UNAUTHENTICATED,
    404: grpc.StatusCode.NOT_FOUND,
    413: grpc.StatusCode.RESOURCE_EXHAUSTED,
    415: grpc.StatusCode.INVALID_ARGUMENT,
    422: grpc.StatusCode.INVALID_ARGUMENT,
    429: grpc.StatusCode.RESOURCE_EXHAUSTED,
    499: grpc.StatusCode.CANCELLED,
    503: grpc.StatusCode.UNAVAILABLE,
    504: grpc.StatusCode.DEADLINE_EXCEEDED,
}
# 503s that say the service is busy, not that it is away
OVERLOAD = frozenset({"queue_full", "overloaded"})
# what an HTTP request's status would have been, for the request metrics
HTTP_STATUS = {code: status for status, code in CODES.items() if status not in (413, 415, 429)}
HTTP_STATUS[grpc.StatusCode.OK] = 200
HTTP_STATUS[grpc.StatusCode.RESOURCE_EXHAUSTED] = 503


def code_of(err: ServiceError) -> grpc.StatusCode:
    if err.status == 503 and err.code in OVERLOAD:
        return grpc.StatusCode.RESOURCE_EXHAUSTED
    return CODES.get(err.status, grpc.StatusCode.INTERNAL)


def trailers(err: ServiceError) -> tuple[tuple[str, str], ...]:
    out: list[tuple[str, str]] = [("x-request-id", request_id.get() or "")]
    retry = err.headers().get("Retry-After")
    if retry is not None:
        out += [("retry-after", retry), ("grpc-retry-pushback-ms", str(int(float(retry) * 1000)))]
    return tuple(out)


def metadata_pairs(context: Any) -> list[tuple[bytes, bytes]]:
    """A call's invocation metadata as the HTTP side's header pairs (lower-case names)."""
    out = []
    for key, value in context.invocation_metadata() or ():
        if isinstance(value, str):
            out.append((key.lower().encode(), value.encode()))
    return out


def deadline_ms(context: Any) -> float | None:
    """The call's own gRPC deadline, as the ms left of it (``None`` when it has none)."""
    left = context.time_remaining()
    return None if left is None else max(0.0, left * 1000)


class CallGuard:
    """Keys and rate limits for a call, by :class:`~app.http.auth.Guard`'s rules: a key as
    ``authorization: Bearer <key>`` or ``x-api-key`` metadata; the health service stays open
    with ``MMITF_OPEN_PROBES``, as ``/healthz`` does."""

    def __init__(self, state: Any) -> None:
        self.state = state

    def check(self, context: Any, method: str) -> str | None:
        """The key's name (or ``None`` without keys); raises the 401 or 429."""
        guard = self.state.guard
        if guard is None:
            return None
        settings = self.state.settings
        if method.startswith("/grpc.health.v1.") and settings.open_probes:
            return None
        headers = metadata_pairs(context)
        key_name = None
        if guard.keys.enabled:
            key_name = guard.authenticate(presented_key(headers))
            if key_name is None:
                raise Unauthorized()
        if guard.bucket is not None:
            who = key_name or f"addr-{context.peer()}"
            wait = guard.bucket.take(who)
            if wait > 0:
                raise TooManyRequests(
                    f"over {guard.bucket.rate:g} requests a second for this "
                    f"{'key' if key_name else 'client'} (MMITF_RATE_LIMIT)",
                    wait,
                )
        return key_name

    def request_id(self, context: Any) -> str:
        guard = self.state.guard
        headers = metadata_pairs(context)
        if guard is not None:
            return str(guard.request_id(headers))
        return next((v.decode() for k, v in headers if k == b"x-request-id"), "")


Handler = Callable[[Any, Any], Awaitable[Any]]


def unary(state: Any, method: str, handler: Handler) -> Handler:
    """``handler`` with the call's request id set, its key and rate checked, its errors ended
    as their status codes, and its answer counted in the request metrics."""
    guard = CallGuard(state)
    route = f"grpc {method.rsplit('/', 1)[-1]}"

    async def call(request: Any, context: Any) -> Any:
        started = time.perf_counter()
        token = request_id.set(guard.request_id(context))
        code = grpc.StatusCode.OK
        state.requests_in_flight += 1  # the drain waits for it (app/server.py)
        try:
            guard.check(context, method)
            return await handler(request, context)
        except ServiceError as err:
            code = code_of(err)
            await abort(context, err)
        except Exception as exc:
            if isinstance(exc, grpc.aio.AbortError):
                code = context.code() or grpc.StatusCode.UNKNOWN
                raise
            code = grpc.StatusCode.INTERNAL
            log.exception("%s failed", method)
            await abort(context, ServiceError(f"the request failed: {type(exc).__name__}"))
        finally:
            state.requests_in_flight -= 1
            state.metrics.request(route, HTTP_STATUS.get(code, 500), time.perf_counter() - started)
            request_id.reset(token)

    return call


async def abort(context: Any, err: ServiceError) -> None:
    """End the call with ``err``'s code, message and trailers (raises, as ``abort`` does)."""
    context.set_trailing_metadata(trailers(err))
    await context.abort(code_of(err), err.message)
