"""Reading a request: its head (headers, query parameters, the deadline) and its body.

Every body is read through :func:`limited`, the one place that holds it to
``MMITF_MAX_BODY_BYTES``: a 413 from the declared length before anything is read, or once the
bytes read pass it (a chunked body declares none). A client that disconnects while it sends the
body is :class:`~app.errors.ClientGone`. (The framework's own limit, ``FastAPI(max_body_size=)``,
answers a declared length over it in plain text, whatever the route answers.)
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable
from typing import Annotated, Any, TypeVar

import orjson
from pydantic import BaseModel, Field, TypeAdapter, ValidationError
from starlette.datastructures import FormData, QueryParams
from starlette.requests import ClientDisconnect, Request
from starlette.types import Message, Receive, Scope

from app.errors import BadRequest, ClientGone, InvalidInput, PayloadTooLarge, _describe

DEADLINE_HEADER = "x-request-deadline-ms"
# a deadline under a millisecond cannot be met by any network service, and one past an hour is
# no deadline (nothing waits that long in a queue): both are the client's mistake, a 422
DEADLINE_MIN_MS, DEADLINE_MAX_MS = 1, 3_600_000
DEADLINE_TEXT = (
    f"serve within this many ms ({DEADLINE_MIN_MS} to {DEADLINE_MAX_MS:,}), or answer 504"
)
DEADLINE = TypeAdapter(
    Annotated[float, Field(ge=DEADLINE_MIN_MS, le=DEADLINE_MAX_MS, allow_inf_nan=False)]
)
_DEADLINE_KEY = DEADLINE_HEADER.encode()
P = TypeVar("P", bound=BaseModel)


def header(scope: Scope, name: bytes) -> str | None:
    """A request header's first value (ASGI's names are lower case), as Starlette reads it."""
    for key, value in scope["headers"]:
        if key == name:
            return str(value.decode("latin-1"))
    return None


def content_type(scope: Scope) -> str:
    return (header(scope, b"content-type") or "").split(";")[0].strip().lower()


def query(scope: Scope, model: type[P], empty: P) -> P:
    """The query parameters as ``model`` (a 422 naming the parameter); ``empty`` when there are
    none, as robots mostly send (validated once, not per request)."""
    raw = scope.get("query_string")
    if not raw:
        return empty
    try:
        return model.model_validate(dict(QueryParams(raw)))
    except ValidationError as exc:
        errors = [{**e, "loc": ("query", *e["loc"])} for e in exc.errors()]
        raise InvalidInput(_describe(errors)) from exc


def deadline_parameter(text: str = DEADLINE_TEXT) -> dict[str, Any]:
    """The header as an OpenAPI parameter, from the constraint :func:`deadline_ms` checks: every
    route that reads the header declares it so."""
    schema = {**DEADLINE.json_schema(), "description": text}
    return {"name": DEADLINE_HEADER, "in": "header", "required": False, "schema": schema,
            "description": text}  # fmt: skip


def deadline_ms(scope: Scope) -> float | None:
    """``X-Request-Deadline-Ms``, checked (a 422 naming the header), or ``None`` when absent: the
    one reading of it, for every route that takes it."""
    raw = header(scope, _DEADLINE_KEY)
    if raw is None:
        return None
    try:
        return DEADLINE.validate_python(raw, strict=False)
    except ValidationError as exc:
        errors = [{**e, "loc": ("header", DEADLINE_HEADER)} for e in exc.errors()]
        raise InvalidInput(_describe(errors)) from exc


def limited(request: Request, limit: int) -> Request:
    """``request`` whose body is held to ``limit`` bytes (see the module)."""
    declared = header(request.scope, b"content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise PayloadTooLarge(
            f"the body is {declared} bytes; at most {limit} are taken (MMITF_MAX_BODY_BYTES)"
        )
    size = 0
    receive = request.receive

    async def counted() -> Message:
        nonlocal size
        message = await receive()
        size += len(message.get("body", b""))
        if size > limit:
            raise PayloadTooLarge(f"the body is over {limit} bytes (MMITF_MAX_BODY_BYTES)")
        return message

    return Request(request.scope, counted)


async def body(request: Request, limit: int) -> bytes:
    """The whole body, at most ``limit`` bytes."""
    try:
        return await limited(request, limit).body()
    except ClientDisconnect as exc:
        raise ClientGone("the client disconnected while it sent the body") from exc


async def form(request: Request, limit: int, *, max_files: int, max_fields: int) -> FormData:
    """The multipart body, at most ``limit`` bytes in all (a 400 when it cannot be parsed)."""
    try:
        return await limited(request, limit).form(
            max_files=max_files, max_fields=max_fields, max_part_size=limit
        )
    except ClientDisconnect as exc:
        raise ClientGone("the client disconnected while it sent the body") from exc
    except PayloadTooLarge:
        raise
    except Exception as exc:  # python-multipart's and Starlette's parse errors
        raise BadRequest(f"the multipart body cannot be read: {exc}") from exc


def loads(data: bytes | str, what: str) -> Any:
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError as exc:
        if _reads_with_nan_or_infinity(data):
            raise InvalidInput(
                f"{what} holds NaN or Infinity: coordinates must be finite numbers",
                code="invalid_coordinates",
            ) from exc
        raise BadRequest(f"{what} is not valid JSON: {exc}") from exc


def _reads_with_nan_or_infinity(data: bytes | str) -> bool:
    """Whether Python's json, which takes NaN and Infinity (orjson rightly refuses them), reads
    ``data`` and meets one of them. Anything else orjson refused stays bad JSON: nesting deeper
    than it takes, or a body that is not UTF-8 (Python's json would read UTF-16 bytes)."""
    met = False

    def constant(_name: str) -> float:
        nonlocal met
        met = True
        return 0.0

    try:
        json.loads(data, parse_constant=constant)
    except (ValueError, RecursionError):
        return False
    return met


def disconnected(receive: Receive) -> Callable[[], Awaitable[None]]:
    """Resolves once the client has gone (the body is read by then, so the next ASGI message is
    the disconnect)."""

    async def wait() -> None:
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return

    return wait
