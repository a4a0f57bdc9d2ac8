"""The service's errors as exceptions, one class per HTTP status, each with the service's
stable ``code`` (``docs/api.md``):

    MmitfError                      any answer that is not a 2xx, or no answer
    ├── BadRequest           400    the body is not JSON
    ├── Unauthorized         401    no valid API key
    ├── PayloadTooLarge      413    body, image or pixels over a limit
    ├── UnsupportedMedia     415    a content type the service does not take
    ├── InvalidInput         422    landmarks, coordinates, objects, image: unusable
    ├── RateLimited          429    over the key's rate (``retry_after_s``)
    ├── ServerError          5xx    a bug of the service's (500) or anything unexpected
    │   ├── Unavailable      503    starting, draining, overloaded (``retry_after_s``): retried
    │   └── DeadlineExceeded 504    the deadline passed before it was served
    └── ConnectionFailed            no answer: refused, reset, timed out
"""

from __future__ import annotations

from typing import Any


class MmitfError(Exception):
    status: int | None = None

    def __init__(
        self,
        message: str,
        *,
        status: int | None = None,
        code: str = "error",
        request_id: str | None = None,
        retry_after_s: float | None = None,
    ) -> None:
        super().__init__(message)
        self.message = message
        self.status = status if status is not None else self.status
        self.code = code
        self.request_id = request_id
        self.retry_after_s = retry_after_s

    def __str__(self) -> str:
        rid = f", request {self.request_id}" if self.request_id else ""
        return f"{self.status or '-'} {self.code}: {self.message}{rid}"


class BadRequest(MmitfError):
    status = 400


class Unauthorized(MmitfError):
    status = 401


class PayloadTooLarge(MmitfError):
    status = 413


class UnsupportedMedia(MmitfError):
    status = 415


class InvalidInput(MmitfError):
    status = 422


class RateLimited(MmitfError):
    status = 429


class ServerError(MmitfError):
    status = 500


class Unavailable(ServerError):
    status = 503


class DeadlineExceeded(ServerError):
    status = 504


class ConnectionFailed(MmitfError):
    """No answer came: the connection was refused, reset or timed out."""


_BY_STATUS: dict[int, type[MmitfError]] = {
    c.status: c
    for c in (
        BadRequest,
        Unauthorized,
        PayloadTooLarge,
        UnsupportedMedia,
        InvalidInput,
        RateLimited,
        ServerError,
        Unavailable,
        DeadlineExceeded,
    )
    if c.status is not None
}


def retry_after(headers: Any) -> float | None:
    value = headers.get("retry-after") if headers is not None else None
    try:
        return float(value) if value is not None else None
    except ValueError:
        return None


def from_response(status: int, payload: Any, headers: Any = None) -> MmitfError:
    """The exception for an error answer (``{"error": {"code", "message", "request_id"}}``)."""
    error = payload.get("error") if isinstance(payload, dict) else None
    error = error if isinstance(error, dict) else {}
    cls = _BY_STATUS.get(status) or (ServerError if status >= 500 else MmitfError)
    return cls(
        str(error.get("message") or f"HTTP {status}"),
        status=status,
        code=str(error.get("code") or "error"),
        request_id=error.get("request_id"),
        retry_after_s=retry_after(headers),
    )
