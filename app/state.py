"""What the running service holds: its settings, models, queues and connections (one per app),
and the one answer to "does it serve now?" (:meth:`ServiceState.serving`, :attr:`status`)."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from app.errors import Unavailable
from app.metrics import Metrics
from app.settings import Settings

if TYPE_CHECKING:
    from app.http.auth import Guard
    from app.inference.predictor import Predictor
    from app.pipeline import Pipeline
    from app.vision.finders import HandFinder, ObjectFinder


@dataclass
class ServiceState:
    settings: Settings
    metrics: Metrics = field(default_factory=Metrics)
    predictor: Predictor | None = None
    hands: HandFinder | None = None
    objects: ObjectFinder | None = None
    pipeline: Pipeline | None = None
    ready: bool = False  # models loaded, warmed up, queues running
    draining: bool = False  # shutting down: new work is refused
    streams: set[Any] = field(default_factory=set)  # open websockets
    grpc_streams: set[Any] = field(default_factory=set)  # open ModelStreamInfer calls
    # HTTP requests and gRPC calls not yet answered (app/http/request_metrics.py, app/grpc/)
    requests_in_flight: int = 0
    guard: Guard | None = None  # the keys and limits (app/http/auth.py), once built

    async def close_streams(self) -> None:
        """Close every open stream with 1001 (going away), each handler then ending as on a
        client's close."""
        for ws in [*self.streams, *self.grpc_streams]:  # a gRPC stream ends with UNAVAILABLE
            with contextlib.suppress(Exception):  # closed meanwhile
                await ws.close(code=1001, reason="the service is shutting down")

    @property
    def trouble(self) -> str | None:
        """Why a started service cannot serve now (inference stalled or failing), if so."""
        return self.predictor.trouble if self.ready and self.predictor is not None else None

    @property
    def status(self) -> str:
        """``starting``, ``ready``, ``degraded`` (started, but inference stalls or fails: see
        :attr:`trouble`) or ``draining``."""
        if self.draining:
            return "draining"
        if not self.ready:
            return "starting"
        return "degraded" if self.trouble else "ready"

    def serving(self) -> Pipeline:
        """The pipeline, when the service serves; else the 503 every route answers while it
        starts or drains (a stream closes with 1013 on it)."""
        if self.draining:
            raise Unavailable("the service is shutting down", code="draining", retry_after_s=2)
        if not self.ready or self.pipeline is None:
            raise Unavailable("the service is starting: models are loading", code="not_ready")
        return self.pipeline
