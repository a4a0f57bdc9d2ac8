"""What the running service holds: its settings, models, queues, access policy and streams (one
per app), and the one answer to "does it serve now?" (:meth:`ServiceState.serving`,
:attr:`status`)."""

from __future__ import annotations

import asyncio
import contextlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

from app.access import AccessPolicy
from app.errors import Unavailable
from app.metrics import Metrics
from app.settings import Settings

if TYPE_CHECKING:
    from app.hands.batched import Hands
    from app.inference.predictor import Predictor
    from app.pipeline import Pipeline
    from app.vision.object_finder import ObjectFinder


class OpenStream(Protocol):
    """An open stream, as the service sees it (:class:`app.streams.session.StreamSession`)."""

    @property
    def transport(self) -> str:
        """``websocket`` or ``grpc``."""

    ended: asyncio.Event  # set once it has ended and given its place back

    def shut(self) -> None:
        """End it after the frame it serves: the service drains."""


@dataclass
class ServiceState:
    settings: Settings
    metrics: Metrics = field(default_factory=Metrics)
    predictor: Predictor | None = None
    hands: Hands | None = None
    objects: ObjectFinder | None = None
    pipeline: Pipeline | None = None
    ready: bool = False  # models loaded, warmed up, queues running
    draining: bool = False  # shutting down: new work is refused
    streams: set[OpenStream] = field(default_factory=set)  # open, on every transport
    # HTTP requests and gRPC calls not yet answered (app/http/request_metrics.py, app/grpc/)
    requests_in_flight: int = 0
    access: AccessPolicy = field(init=False)  # keys, limits, request ids (app/access.py)

    def __post_init__(self) -> None:
        self.access = AccessPolicy(self.settings)

    async def close_streams(self, wait_s: float = 2.0) -> None:
        """End every open stream (a websocket closes with 1001, going away; a gRPC stream with
        UNAVAILABLE), each after the frame it serves, and wait up to ``wait_s`` for them."""
        streams = list(self.streams)
        for stream in streams:
            stream.shut()
        waits = [asyncio.ensure_future(s.ended.wait()) for s in streams]
        if waits:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(asyncio.gather(*waits), wait_s)
            for w in waits:
                w.cancel()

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
