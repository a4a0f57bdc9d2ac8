"""A stream's connection (``app/http/stream.py``): the frames that wait for its worker, whether it
keeps up with its client, and what it holds (its objects, settings, tracked hands, events)."""

from __future__ import annotations

import asyncio
import statistics
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import orjson
from fastapi import WebSocket

from app.errors import ServiceError
from app.events import EventTracker
from app.http.errors import render
from app.schemas import ObjectIn, PredictRequest
from app.state import ServiceState
from app.vision.detection_cache import SceneObjects
from app.vision.tracker import Track

# A connection keeps up when its last KEEP_UP_WINDOW frames (1 s at 30 fps) took, on average,
# less than KEEP_UP_MARGIN of the time between the client's frames.
KEEP_UP_WINDOW, KEEP_UP_MARGIN = 30, 0.9


@dataclass
class Frame:
    seq: int
    data: bytes | None = None  # an encoded image
    request: PredictRequest | None = None  # or keypoints
    arrived: float = field(default_factory=time.monotonic)  # the events' clock


@dataclass
class Connection:
    ws: WebSocket
    state: ServiceState
    objects: list[ObjectIn] | None = None
    model: str | None = None
    top_k: int | None = None
    seq: int = 0
    dropped: int = 0
    pending: deque[Frame] = field(default_factory=deque)  # oldest first
    arrived: deque[float] = field(default_factory=lambda: deque(maxlen=KEEP_UP_WINDOW))
    took: deque[float] = field(default_factory=lambda: deque(maxlen=KEEP_UP_WINDOW))
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    closed: bool = False
    track: Track | None = None  # its hands from frame to frame (from its first frame)
    max_hands: int | None = None  # the connection's own, below MMITF_MAX_HANDS; None: that
    scene: SceneObjects | None = None  # the detector's objects, when the client sends none
    events: EventTracker = field(default_factory=EventTracker)  # app/events.py
    pending_events: list[dict[str, Any]] = field(default_factory=list)  # sent with the next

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

    def keeps_up(self) -> bool:
        """Whether the last ``KEEP_UP_WINDOW`` frames took less than ``KEEP_UP_MARGIN`` of the
        time between the client's frames, on average (``False`` until 8 of each are known)."""
        arrived, took = self.arrived, self.took
        if len(arrived) < 8 or len(took) < 8:
            return False
        interval = (arrived[-1] - arrived[0]) / (len(arrived) - 1)
        return statistics.fmean(took) < KEEP_UP_MARGIN * interval

    def _trim(self) -> None:
        """Drop the oldest waiting frames beyond what may wait: ``stream_backlog`` while the
        connection keeps up, else only the newest."""
        keep = self.state.settings.stream_backlog if self.keeps_up() else 1
        while len(self.pending) > keep:
            self.pending.popleft()
            self.dropped += 1
            self.state.metrics.stream_dropped.inc()

    def offer(self, frame: Frame, now: float | None = None) -> None:
        """A frame from the client, to wait for the worker (see the module's doc)."""
        self.arrived.append(time.perf_counter() if now is None else now)
        self.pending.append(frame)
        self._trim()
        self.wake.set()

    def take(self) -> Frame | None:
        """The next frame to process, oldest first, of those still worth it."""
        self._trim()  # the connection may have stopped keeping up since they came
        return self.pending.popleft() if self.pending else None
