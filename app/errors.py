"""The service's errors, each with its HTTP status and a stable code; one handler renders them.

    ServiceError                      (JSON body {"error": {"code", "message", "request_id"}})
    ├── BadRequest          400       the body is not JSON, or not the JSON it should be
    ├── Unauthorized        401       no valid API key (app/http/auth.py)
    ├── PayloadTooLarge     413       body, image or pixel count over a limit
    ├── UnsupportedMedia    415       a content type the route does not take
    ├── InvalidInput        422       well-formed but unusable: wrong landmark count, NaN, ...
    ├── TooManyRequests     429       over a rate limit (app/http/auth.py; Retry-After)
    ├── Unavailable         503       not ready, draining, or the queue is full (Retry-After)
    └── DeadlineExceeded    504       the request's deadline passed before it was served

Library errors are translated into these where they arise: ``FeatureError`` in
``app/scene.py``, the batcher's in ``app/inference/predictor.py``.
"""

from __future__ import annotations

import contextvars
from typing import Any

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response
from starlette.types import Send

# the running request's id (app/http/auth.py sets it): in every error body and log line
request_id: contextvars.ContextVar[str | None] = contextvars.ContextVar("request_id", default=None)


class ClientGone(Exception):
    """The client disconnected before its answer: its request was withdrawn, nothing is sent
    (logged as status 499, "client closed request")."""


class ServiceError(Exception):
    status = 500
    code = "internal"

    def __init__(self, message: str, *, code: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        if code is not None:
            self.code = code

    def headers(self) -> dict[str, str]:
        return {}

    def body(self) -> dict[str, Any]:
        error = {"code": self.code, "message": self.message}
        rid = request_id.get()
        if rid is not None:
            error["request_id"] = rid
        return {"error": error}


class BadRequest(ServiceError):
    status = 400
    code = "bad_request"


class PayloadTooLarge(ServiceError):
    status = 413
    code = "too_large"


class UnsupportedMedia(ServiceError):
    status = 415
    code = "unsupported_media_type"


class InvalidInput(ServiceError):
    status = 422
    code = "invalid_input"


class Unavailable(ServiceError):
    status = 503
    code = "unavailable"

    def __init__(self, message: str, *, code: str | None = None, retry_after_s: int = 1) -> None:
        super().__init__(message, code=code)
        self.retry_after_s = retry_after_s

    def headers(self) -> dict[str, str]:
        return {"Retry-After": str(self.retry_after_s)}


class DeadlineExceeded(ServiceError):
    status = 504
    code = "deadline_exceeded"


def _describe(errors: list[Any]) -> str:
    """A validation error's locations and messages, never the offending values (a NaN or an
    infinity there would make the error itself unrenderable)."""
    parts = []
    for e in errors[:5]:
        loc = ".".join(str(p) for p in e.get("loc", ()) if p != "body")
        parts.append(f"{loc}: {e.get('msg', 'invalid')}" if loc else str(e.get("msg", "invalid")))
    more = f" (and {len(errors) - 5} more)" if len(errors) > 5 else ""
    return "; ".join(parts) + more


class HTTPError(ServiceError):
    """Starlette's ``HTTPException`` (the router's 404 and 405, and the like) in the same shape as
    every other error, with its own headers (a 405's Allow: RFC 9110 requires it)."""

    def __init__(self, exc: StarletteHTTPException) -> None:
        super().__init__(str(exc.detail), code=_HTTP_CODES.get(exc.status_code, "http_error"))
        self.status = exc.status_code
        self._headers = dict(exc.headers or {})

    def headers(self) -> dict[str, str]:
        return self._headers


def error_response(err: ServiceError) -> Response:
    return Response(
        orjson.dumps(err.body()),
        status_code=err.status,
        headers=err.headers(),
        media_type="application/json",
    )


async def send_error(send: Send, err: ServiceError, kind: str = "http") -> None:
    """``err`` as a whole response, straight onto the ASGI connection (for refusals made before
    routing: the same bytes ``error_response`` would give). ``kind="websocket.http"`` refuses
    a websocket handshake (the ASGI denial-response extension)."""
    payload = orjson.dumps(err.body())
    headers = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(payload)).encode()),
        *((k.lower().encode(), v.encode()) for k, v in err.headers().items()),
    ]
    await send({"type": f"{kind}.response.start", "status": err.status, "headers": headers})
    await send({"type": f"{kind}.response.body", "body": payload})


def install_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def _service_error(_request: Request, exc: ServiceError) -> Response:
        return error_response(exc)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_request: Request, exc: RequestValidationError) -> Response:
        errors = list(exc.errors())
        json_broken = any(e.get("type") == "json_invalid" for e in errors)
        err: ServiceError = (
            BadRequest(f"the body is not valid JSON: {_describe(errors)}")
            if json_broken
            else InvalidInput(_describe(errors))
        )
        return error_response(err)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_request: Request, exc: StarletteHTTPException) -> Response:
        return error_response(HTTPError(exc))

    @app.exception_handler(ClientGone)
    async def _client_gone(_request: Request, exc: ClientGone) -> Response:
        return Response(status_code=499)

    @app.exception_handler(Exception)
    async def _unexpected(_request: Request, exc: Exception) -> Response:
        # a bug of ours: answered as a 500 in the documented shape, and logged by the server
        return error_response(ServiceError(f"internal error: {type(exc).__name__}"))


_HTTP_CODES = {404: "not_found", 405: "method_not_allowed"}
