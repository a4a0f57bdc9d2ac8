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
from mmitf_client.space import Camera, HandSpace, Place, Ray, depth_png
from mmitf_client.stream import FrameError, Stream, StreamClosed

__all__ = [
    "AsyncClient",
    "BadRequest",
    "Camera",
    "Client",
    "ConnectionFailed",
    "DeadlineExceeded",
    "Event",
    "FrameError",
    "Hand",
    "HandSpace",
    "InvalidInput",
    "MmitfError",
    "PayloadTooLarge",
    "Place",
    "Prediction",
    "RankedObject",
    "RateLimited",
    "Ray",
    "Retry",
    "ServerError",
    "Stream",
    "StreamClosed",
    "Unauthorized",
    "Unavailable",
    "UnsupportedMedia",
    "depth_png",
]
__version__ = "0.1.0"
