"""mmitf's Python client: ``Client`` / ``AsyncClient`` for ``POST /predict``, streams that
reconnect, typed results and events, and exceptions that mirror the service's error codes."""

from mmitf_client.errors import (
    BadRequest,
    ConnectionFailed,
    DeadlineExceeded,
    InvalidInput,
    MmitfError,
    PayloadTooLarge,
    RateLimited,
    ServerError,
    Unauthorized,
    Unavailable,
    UnsupportedMedia,
)
from mmitf_client.http import AsyncClient, Client, Retry
from mmitf_client.results import Event, Hand, Prediction, RankedObject
from mmitf_client.stream import FrameError, Stream, StreamClosed

__all__ = [
    "AsyncClient",
    "BadRequest",
    "Client",
    "ConnectionFailed",
    "DeadlineExceeded",
    "Event",
    "FrameError",
    "Hand",
    "InvalidInput",
    "MmitfError",
    "PayloadTooLarge",
    "Prediction",
    "RankedObject",
    "RateLimited",
    "Retry",
    "ServerError",
    "Stream",
    "StreamClosed",
    "Unauthorized",
    "Unavailable",
    "UnsupportedMedia",
]
__version__ = "0.1.0"
