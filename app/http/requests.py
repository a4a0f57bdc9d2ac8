"""``POST /predict`` before routing: a request's head read from the ASGI scope, a refusal decided
from it (the early shed), and a keypoints body (JSON) served from here, straight off the ASGI
connection (``app/http/front.py``); frames are served there too, by the route's own function
(``app/http/predict.py``, whose route documents the operation and reads its head with the same
functions).

Why a keypoints request skips the framework: at 32 concurrent requests on one core, Starlette's
and FastAPI's routing, request objects, dependency resolution and exception middleware took
about 30 % of the event loop's time per request (py-spy, ``docs/benchmarks.md``), more than the
parsing, validation and features together. Everything a client sees is the same: the errors and
their bodies (``app.errors.send_error``), the 499 of a client gone, the limits and checks.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Awaitable, Callable
from typing import Annotated, Any

import orjson
from pydantic import Field, TypeAdapter, ValidationError
from starlette.datastructures import QueryParams
from starlette.types import Receive, Scope

from app.errors import (
    BadRequest,
    ClientGone,
    DeadlineExceeded,
    InvalidInput,
    PayloadTooLarge,
    ServiceError,
    Unavailable,
    _describe,
)
from app.http.deps import ready_pipeline
from app.schemas import PredictParams, PredictRequest

log = logging.getLogger("mmitf")

DEADLINE_HEADER = "x-request-deadline-ms"
DEADLINE_TEXT = "serve within this many ms, or answer 504"
DEADLINE = TypeAdapter(Annotated[float, Field(gt=0, allow_inf_nan=False)])
_DEADLINE_KEY = DEADLINE_HEADER.encode()
_NO_PARAMS = PredictParams()
_JSON_HEADERS = (b"content-type", b"application/json")


def header(scope: Scope, name: bytes) -> str | None:
    """A request header's first value (ASGI's names are lower case), as Starlette reads it."""
    for key, value in scope["headers"]:
        if key == name:
            return str(value.decode("latin-1"))
    return None


def content_type(scope: Scope) -> str:
    return (header(scope, b"content-type") or "").split(";")[0].strip().lower()


def params(scope: Scope) -> tuple[PredictParams, float | None]:
    """The query parameters and the deadline header, checked (422 naming the parameter).

    Parsed here rather than declared to FastAPI, which validates each declared parameter on its
    own even when a request sends none, as robots mostly do (``bench/overheads.py`` times
    both)."""
    parsed = _NO_PARAMS
    if query := scope.get("query_string"):
        try:
            parsed = PredictParams.model_validate(dict(QueryParams(query)))
        except ValidationError as exc:
            errors = [{**e, "loc": ("query", *e["loc"])} for e in exc.errors()]
            raise InvalidInput(_describe(errors)) from exc
    raw = header(scope, _DEADLINE_KEY)
    if raw is None:
        return parsed, None
    try:
        return parsed, DEADLINE.validate_python(raw, strict=False)
    except ValidationError as exc:
        errors = [{**e, "loc": ("header", DEADLINE_HEADER)} for e in exc.errors()]
        raise InvalidInput(_describe(errors)) from exc


def wants_drawing(scope: Scope, parsed: PredictParams) -> bool:
    """``annotate=true``, or an ``Accept`` that takes a JPEG and not JSON."""
    accept = header(scope, b"accept") or ""
    return parsed.annotate or ("image/jpeg" in accept and "application/json" not in accept)


async def read_body(scope: Scope, receive: Receive, limit: int) -> bytes:
    declared = header(scope, b"content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise PayloadTooLarge(
            f"the body is {declared} bytes; at most {limit} are taken (MMITF_MAX_BODY_BYTES)"
        )
    chunks, size = [], 0
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            raise ClientGone("the client disconnected while it sent the body")
        chunk = message.get("body", b"")
        size += len(chunk)
        if size > limit:
            raise PayloadTooLarge(f"the body is over {limit} bytes (MMITF_MAX_BODY_BYTES)")
        chunks.append(chunk)
        if not message.get("more_body", False):
            return b"".join(chunks)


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


def shed_early(scope: Scope, state: Any) -> ServiceError | None:
    """The 503 a ``POST /predict`` would get from the batching queue's admission, decided from
    the request's head alone, before routing, body or validation: under overload most requests
    are refused, and a refusal must cost a fraction of a served request, or refusing them
    would itself take the CPU the admitted ones need (``tests/test_faults.py``). ``None``: let
    the request go on (not started, draining, another model asked for by name, a malformed
    deadline: it is answered those with their own errors)."""
    predictor = state.predictor
    if (
        predictor is None
        or not state.ready
        or state.draining
        or scope["method"] != "POST"
        or b"model=" in scope.get("query_string", b"")
    ):
        return None
    ms = state.settings.deadline_ms
    if (raw := header(scope, _DEADLINE_KEY)) is not None:
        try:
            ms = float(raw)
        except ValueError:
            return None
        if not 0 < ms < float("inf"):
            return None
    try:
        predictor.admit(None, 1, time.monotonic() + ms / 1000.0)
    except (Unavailable, DeadlineExceeded) as err:
        return err
    return None


async def keypoints_answer(state: Any, scope: Scope, receive: Receive) -> bytes:
    """The JSON answer to a keypoints body (the one implementation: the route calls it too)."""
    pipeline = ready_pipeline(state)
    parsed, deadline_ms = params(scope)
    deadline = pipeline.deadline(deadline_ms)
    if wants_drawing(scope, parsed):
        raise InvalidInput(
            "annotate draws on an image: send a JPEG or PNG frame, or leave annotate out",
            code="annotate_needs_image",
        )
    body = await read_body(scope, receive, state.settings.max_body_bytes)
    try:
        req = PredictRequest.model_validate(loads(body, "the body"))
    except ValidationError as exc:
        raise InvalidInput(_describe(exc.errors())) from exc
    result = await pipeline.predict_keypoints(req, parsed.model, deadline, disconnected(receive))
    return orjson.dumps(result)
