"""A gRPC call's side of the service's rules: its metadata and peer handed to the access policy
(:mod:`app.access`), its errors ended as :func:`app.rendering.grpc_status` renders them, its
deadline read for the admission (:mod:`app.admission`), and its answer counted in the request
metrics. :func:`unary` wraps every unary handler so."""

from __future__ import annotations

import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, NoReturn

import grpc

from app.access import Caller
from app.errors import ServiceError, request_id
from app.inference.queue_contract import origin
from app.rendering import GRPC_CODES, grpc_status
from app.state import ServiceState

log = logging.getLogger("mmitf")

# what an HTTP request's status would have been, for the request metrics
HTTP_STATUS = {
    grpc.StatusCode[name]: status
    for status, name in GRPC_CODES.items()
    if status not in (413, 415, 429)
}
HTTP_STATUS[grpc.StatusCode.OK] = 200
HTTP_STATUS[grpc.StatusCode.RESOURCE_EXHAUSTED] = 503


def metadata_pairs(context: Any) -> list[tuple[bytes, bytes]]:
    """A call's invocation metadata as the HTTP side's header pairs (lower-case names)."""
    out = []
    for key, value in context.invocation_metadata() or ():
        if isinstance(value, str):
            out.append((key.lower().encode(), value.encode()))
    return out


def peer_address(peer: str) -> str | None:
    """The address of a call's peer (``context.peer()``: ``ipv4:ADDRESS:PORT``,
    ``ipv6:[ADDRESS]:PORT``, ``unix:PATH``) without its port."""
    kind, _, rest = peer.partition(":")
    if kind == "ipv4":
        return rest.rpartition(":")[0] or None
    if kind == "ipv6":
        host = rest.rpartition(":")[0]
        return host.strip("[]") or None
    return f"{kind}:{rest}" if kind.startswith("unix") else None


def deadline_ms(context: Any) -> float | None:
    """The call's own gRPC deadline, as the ms left of it (``None`` when it has none)."""
    left = context.time_remaining()
    return None if left is None else max(0.0, left * 1000)


def caller(state: ServiceState, context: Any, method: str) -> Caller:
    """The call's caller, checked by the access policy (raises the 401 or 429)."""
    return state.access.check(method, metadata_pairs(context), peer_address(context.peer()))


def request_id_of(state: ServiceState, context: Any) -> str:
    return state.access.request_id(metadata_pairs(context))


Handler = Callable[[Any, Any], Awaitable[Any]]


def unary(state: ServiceState, method: str, handler: Handler) -> Handler:
    """``handler`` with the call's request id set, its caller checked, its errors ended as their
    status codes, and its answer counted in the request metrics."""
    route = f"grpc {method.rsplit('/', 1)[-1]}"

    async def call(request: Any, context: Any) -> Any:
        started = time.perf_counter()
        token, came_by = request_id.set(request_id_of(state, context)), origin.set("grpc")
        code = grpc.StatusCode.OK
        state.requests_in_flight += 1  # the drain waits for it (app/server.py)
        try:
            caller(state, context, method)
            return await handler(request, context)
        except ServiceError as err:
            code = status_code(err)
            await abort(context, err)
        except grpc.aio.AbortError:
            code = context.code() or grpc.StatusCode.UNKNOWN
            raise
        except Exception as exc:
            code = grpc.StatusCode.INTERNAL
            log.exception("%s failed", method)
            await abort(context, ServiceError(f"the request failed: {type(exc).__name__}"))
        finally:
            state.requests_in_flight -= 1
            state.metrics.request(route, HTTP_STATUS.get(code, 500), time.perf_counter() - started)
            request_id.reset(token)
            origin.reset(came_by)

    return call


StreamHandler = Callable[[Any, Any], AsyncIterator[Any]]


def streaming(state: ServiceState, method: str, handler: StreamHandler) -> StreamHandler:
    """A streaming ``handler`` (health's ``Watch``, reflection) with the call's request id set
    and its caller checked, as :func:`unary` does."""

    async def call(request: Any, context: Any) -> AsyncIterator[Any]:
        token = request_id.set(request_id_of(state, context))
        try:
            try:
                caller(state, context, method)
            except ServiceError as err:
                await abort(context, err)
            async for item in handler(request, context):
                yield item
        finally:
            request_id.reset(token)

    return call


def status_code(err: ServiceError) -> grpc.StatusCode:
    return grpc.StatusCode[grpc_status(err)[0]]


async def abort(context: Any, err: ServiceError) -> NoReturn:
    """End the call with ``err``'s code, message and trailers (raises, as ``abort`` does)."""
    name, message, trailers = grpc_status(err)
    context.set_trailing_metadata(trailers)
    await context.abort(grpc.StatusCode[name], message)
    raise AssertionError("context.abort returned")  # it raises
