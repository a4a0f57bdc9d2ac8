"""Errors on the HTTP side: every exception a route or the framework raises, as the service's
error (:func:`as_service_error`), answered as :func:`app.rendering.render` renders it (``v2``
under ``/v2/``, else ``http``), through the app's exception handlers and :class:`ServiceRoute`.

A client that went away (:class:`~app.errors.ClientGone`) gets nothing: the answer is logged and
counted as 499, "client closed request".
"""

from __future__ import annotations

import logging
from typing import Any

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute
from starlette.exceptions import HTTPException
from starlette.responses import Response

from app.errors import (
    BadRequest,
    ClientGone,
    InvalidInput,
    ServiceError,
    _describe,
    internal,
)
from app.rendering import Protocol, render

log = logging.getLogger("mmitf")

V2_PREFIX = "/v2/"
CLIENT_GONE = 499
_CODES = {404: "not_found", 405: "method_not_allowed", 413: "too_large"}


class HTTPError(ServiceError):
    """The framework's ``HTTPException`` (the router's 404 and 405, the body limit's 413) in the
    shape of every other error, with its own headers (a 405's ``Allow``: RFC 9110 requires it)."""

    def __init__(self, exc: HTTPException, max_body_bytes: int) -> None:
        message = str(exc.detail)
        if exc.status_code == 413:
            message = f"the body is over {max_body_bytes} bytes (MMITF_MAX_BODY_BYTES)"
        super().__init__(message, code=_CODES.get(exc.status_code, "http_error"))
        self.status = exc.status_code
        self._headers = dict(exc.headers or {})

    def headers(self) -> dict[str, str]:
        return self._headers


def documented(model: type, texts: dict[int, str]) -> dict[int | str, dict[str, Any]]:
    """A route's error answers for its OpenAPI ``responses``: each status with its body's model
    and what it means."""
    return {code: {"model": model, "description": text} for code, text in texts.items()}


def error_response(err: ServiceError, protocol: Protocol = "http") -> Response:
    """The error as a response; also an ASGI app, so middleware in front of the routes (the
    keys and rate limits) answers with it, and refuses a websocket's handshake with it."""
    return Response(
        orjson.dumps(render(err, protocol)),
        status_code=err.status,
        headers=err.headers(),
        media_type="application/json",
    )


def protocol_of(path: str) -> Protocol:
    return "v2" if path.startswith(V2_PREFIX) else "http"


def as_service_error(exc: Exception, max_body_bytes: int) -> ServiceError:
    """Any exception a route raised as the service's error: its own, the framework's validation
    and HTTP errors translated, anything else a bug of ours (the documented 500, logged)."""
    if isinstance(exc, ServiceError):
        return exc
    if isinstance(exc, RequestValidationError):
        errors = list(exc.errors())
        if any(e.get("type") == "json_invalid" for e in errors):
            return BadRequest(f"the body is not valid JSON: {_describe(errors)}")
        return InvalidInput(_describe(errors))
    if isinstance(exc, HTTPException):
        return HTTPError(exc, max_body_bytes)
    log.error("unexpected error", exc_info=exc)
    return internal(exc)


def answer(exc: Exception, path: str, max_body_bytes: int) -> Response:
    """The response to ``exc`` raised while serving ``path``."""
    if isinstance(exc, ClientGone):
        return Response(status_code=CLIENT_GONE)
    return error_response(as_service_error(exc, max_body_bytes), protocol_of(path))


class ServiceRoute(APIRoute):
    """FastAPI's route (FastAPI's documented way to customise one: ``route_class``) whose
    errors, a bug's included, are answered by :func:`answer` inside the route: so a 500 too
    passes the middleware (it carries its request id and CORS headers, and is counted by its
    route) and the connection serves on, which the framework's own handler of last resort,
    outside every middleware, would not do."""

    def get_route_handler(self) -> Any:
        handler = super().get_route_handler()

        async def answered(request: Request) -> Response:
            try:
                response: Response = await handler(request)
            except Exception as exc:
                limit = request.app.state.service.settings.max_body_bytes
                return answer(exc, request.scope["path"], limit)
            return response

        return answered


def install_handlers(app: FastAPI, max_body_bytes: int) -> None:
    """What is raised outside a route, the router's 404 and 405 and a websocket route's
    errors, answered through :func:`render` too."""

    async def handle(request: Request, exc: Exception) -> Response:
        return answer(exc, request.scope["path"], max_body_bytes)

    for kind in (ServiceError, RequestValidationError, HTTPException, ClientGone):
        app.add_exception_handler(kind, handle)
