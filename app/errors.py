"""The service's errors, each with its HTTP status and a stable code; one handler renders them.

    ServiceError                      (JSON body {"error": {"code", "message", "request_id"}})
    ├── BadRequest          400       the body is not JSON, or not the JSON it should be
    ├── Unauthorized        401       no valid API key (app/access.py)
    ├── PayloadTooLarge     413       body, image or pixel count over a limit
    ├── UnsupportedMedia    415       a content type the route does not take
    ├── InvalidInput        422       well-formed but unusable: wrong landmark count, NaN, ...
    ├── TooManyRequests     429       over a rate or stream limit (app/access.py; Retry-After)
    ├── Unavailable         503       not ready, draining, or the queue is full (Retry-After)
    └── DeadlineExceeded    504       the request's deadline passed before it was served

Library errors are translated into these where they arise: ``FeatureError`` in
``app/observation.py``, the batcher's in ``app/inference/predictor.py``. How an error is
answered, on each protocol, is ``app/rendering.py``'s one decision.
"""

from __future__ import annotations

import contextvars
import math
from typing import Any

# the running request's id (each transport sets it: app/access.py makes it): in every error body
# and log line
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


class PayloadTooLarge(ServiceError):
    status = 413
    code = "too_large"


class UnsupportedMedia(ServiceError):
    status = 415
    code = "unsupported_media_type"


class InvalidInput(ServiceError):
    status = 422
    code = "invalid_input"


class TooManyRequests(ServiceError):
    status = 429
    code = "rate_limited"

    def __init__(self, message: str, retry_after_s: float, *, code: str | None = None) -> None:
        super().__init__(message, code=code)
        self.retry_after_s = max(1, math.ceil(retry_after_s))

    def headers(self) -> dict[str, str]:
        return {"Retry-After": str(self.retry_after_s)}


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


def internal(exc: BaseException) -> ServiceError:
    """A bug of ours as the documented 500, naming the exception's type and nothing of its text
    (which may hold paths or values); the traceback goes to the log where it was caught."""
    return ServiceError(f"internal error: {type(exc).__name__}")
