"""A stream's connection (``app/http/stream.py``): the frames that wait for its worker
(:class:`app.backlog.Backlog`: whether it keeps up with its client decides how many), and what it
holds (its objects, settings, tracked hands, events)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import orjson
from fastapi import WebSocket

from app.backlog import Backlog
from app.errors import ServiceError
from app.events import EventTracker
from app.http.errors import render
from app.schemas import ObjectIn, PredictRequest
from app.state import ServiceState
from app.vision.detection_cache import SceneObjects
from app.vision.tracker import Track


@dataclass
class Frame:
    seq: int
    data: bytes | None = None  # an encoded image
    request: PredictRequest | None = None  # or keypoints
    arrived: float = field(default_factory=time.monotonic)  # the events' clock


@dataclass
class Connection(Backlog[Frame]):
    ws: WebSocket
    state: ServiceState
    objects: list[ObjectIn] | None = None
    model: str | None = None
    top_k: int | None = None
    seq: int = 0
    closed: bool = False
    track: Track | None = None  # its hands from frame to frame (from its first frame)
    max_hands: int | None = None  # the connection's own, below MMITF_MAX_HANDS; None: that
    scene: SceneObjects | None = None  # the detector's objects, when the client sends none
    events: EventTracker = field(default_factory=EventTracker)  # app/events.py
    pending_events: list[dict[str, Any]] = field(default_factory=list)  # sent with the next

    def __post_init__(self) -> None:
        Backlog.__init__(
            self, self.state.settings.stream_backlog, self.state.metrics.stream_dropped.inc
        )

    async def send(self, message: dict[str, Any]) -> None:
        await self.ws.send_text(orjson.dumps(message).decode())

    async def error(self, err: ServiceError, seq: int | None = None) -> None:
        self.state.metrics.stream_errors.labels(err.code).inc()
        body = render(err, "ws")
        if seq is not None:
            body["seq"] = seq
        await self.send(body)

    def set_max_hands(self, max_hands: int | None) -> None:
        """Track at most this many hands from the next frame on (``None``: ``MMITF_MAX_HANDS``;
        the next frame starts a new track, :func:`app.http.stream._process`)."""
        self.max_hands = None if max_hands == self.state.settings.max_hands else max_hands
