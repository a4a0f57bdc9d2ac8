"""The frames a stream keeps waiting for its worker (:class:`app.streams.session.StreamSession`):
when a client sends faster than the server answers, the newest frame wins; a stream that keeps
up on average (its last second's frames took less than 0.9 of the time between them) keeps up
to ``MMITF_STREAM_BACKLOG`` waiting instead, oldest first, so that a burst or a stall of the
machine costs no frame."""

from __future__ import annotations

import asyncio
import statistics
import time
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

# A stream keeps up when its last KEEP_UP_WINDOW frames (1 s at 30 fps) took, on average, less
# than KEEP_UP_MARGIN of the time between the client's frames.
KEEP_UP_WINDOW, KEEP_UP_MARGIN = 30, 0.9

_F = TypeVar("_F")


class Backlog(Generic[_F]):
    """Frames waiting, oldest first; ``backlog`` how many may wait while the stream keeps up;
    ``on_drop`` is told of each frame dropped for a newer one."""

    def __init__(self, backlog: int, on_drop: Callable[[], None] | None = None) -> None:
        self.backlog = backlog
        self.on_drop = on_drop
        self.pending: deque[_F] = deque()
        self.arrived: deque[float] = deque(maxlen=KEEP_UP_WINDOW)
        self.took: deque[float] = deque(maxlen=KEEP_UP_WINDOW)
        self.dropped = 0  # since the last answer (the answer says how many)
        self.wake = asyncio.Event()

    def keeps_up(self) -> bool:
        """Whether the last ``KEEP_UP_WINDOW`` frames took less than ``KEEP_UP_MARGIN`` of the
        time between the client's frames, on average (``False`` until 8 of each are known)."""
        arrived, took = self.arrived, self.took
        if len(arrived) < 8 or len(took) < 8:
            return False
        interval = (arrived[-1] - arrived[0]) / (len(arrived) - 1)
        return statistics.fmean(took) < KEEP_UP_MARGIN * interval

    def drop_one(self) -> None:
        self.dropped += 1
        if self.on_drop is not None:
            self.on_drop()

    def _trim(self) -> None:
        """Drop the oldest waiting frames beyond what may wait: ``backlog`` while the stream
        keeps up, else only the newest."""
        keep = self.backlog if self.keeps_up() else 1
        while len(self.pending) > keep:
            self.pending.popleft()
            self.drop_one()

    def offer(self, frame: _F, now: float | None = None) -> None:
        """A frame from the client, to wait for the worker."""
        self.arrived.append(time.perf_counter() if now is None else now)
        self.pending.append(frame)
        self._trim()
        self.wake.set()

    def take(self) -> _F | None:
        """The next frame to process, oldest first, of those still worth it."""
        self._trim()  # the stream may have stopped keeping up since they came
        return self.pending.popleft() if self.pending else None

    def taken_dropped(self) -> int:
        """The frames dropped since the last answer, now counted in this one."""
        dropped, self.dropped = self.dropped, 0
        return dropped
