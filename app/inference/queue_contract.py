"""What a batching queue (``app/inference/batcher.py``) raises and reports."""

from __future__ import annotations

import contextvars
from collections.abc import Sequence
from typing import Protocol

# the transport the running request came by (http, websocket, grpc; each sets it), kept with
# each queued request so that the batch sizes can be told by transport
origin: contextvars.ContextVar[str] = contextvars.ContextVar("origin", default="in-process")


class BatcherError(Exception):
    """Why the queue did not run a request."""


class QueueFull(BatcherError):
    """The queue is at ``max_queue``: shed at once (the service answers 503 with Retry-After)."""


class Draining(BatcherError):
    """The queue is stopping or stopped and takes no new work (503)."""


class Expired(BatcherError):
    """The request's deadline passed before it could be served (504)."""


class Overloaded(QueueFull):
    """The expected wait is longer than the request may wait: shed at once (503, Retry-After)."""

    def __init__(self, message: str, expected_wait_s: float) -> None:
        super().__init__(message)
        self.expected_wait_s = expected_wait_s


class Stalled(BatcherError):
    """A batch has run for longer than ``stall_s``: nothing queued would run in time (503)."""


class BatchObserver(Protocol):
    """What the queue reports, for metrics; every method is optional to act on."""

    def queue_depth(self, units: int) -> None: ...
    def batch(
        self, size: int, units: int, waits_s: Sequence[float], run_s: float,
        origins: Sequence[str] = (),
    ) -> None: ...  # fmt: skip
    def dropped(self, reason: str, count: int) -> None: ...


class _NoObserver:
    def queue_depth(self, units: int) -> None:
        pass

    def batch(
        self, size: int, units: int, waits_s: Sequence[float], run_s: float,
        origins: Sequence[str] = (),
    ) -> None:  # fmt: skip
        pass

    def dropped(self, reason: str, count: int) -> None:
        pass
