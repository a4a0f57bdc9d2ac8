"""How a batch forms (:class:`Pending`): the requests waiting for a :class:`~app.inference.batcher.
Batcher`'s next batch, the units they hold, and the taking of a batch from them, at once or, under
load, over the loop turns that bring more (``docs/operations.md``, "The batching queue")."""

from __future__ import annotations

import asyncio
import os
import time
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

from app.inference.entries import Entry, fail
from app.inference.queue_contract import BatcherError, BatchObserver

T = TypeVar("T")
R = TypeVar("R")
EMPTY_TURNS = 12  # loop turns in a row without a new request that end a batch's wait for more
# each such turn is the process's too: the thread yields the core, so that a transport's own
# threads (grpc.aio's poller, which brings its next call) run where they share one with the loop
_yield_core = getattr(os, "sched_yield", lambda: None)


class Pending(Generic[T, R]):
    """The waiting entries, oldest first, and the units they hold (what admission counts and the
    depth metric shows: an entry answered while it waits leaves the count at once)."""

    def __init__(self, observer: BatchObserver) -> None:
        self._entries: deque[Entry[T, R]] = deque()
        self.units = 0
        self._observer = observer

    def __bool__(self) -> bool:
        return bool(self._entries)

    def append(self, entry: Entry[T, R]) -> None:
        self._entries.append(entry)
        self.units += entry.units
        self._observer.queue_depth(self.units)

    def left(self, entry: Entry[T, R]) -> None:
        """An entry answered while it waits (its caller gone, its deadline passed)."""
        if entry.queued:
            entry.queued = False
            self.units -= entry.units
            self._observer.queue_depth(self.units)

    def take(self, max_units: int) -> list[Entry[T, R]]:
        """Entries from the head, whole, up to ``max_units`` (a single entry larger than that
        forms a batch of its own)."""
        batch: list[Entry[T, R]] = []
        units = 0
        while self._entries:
            if batch and units + self._entries[0].units > max_units:
                break
            e = self._pop()
            units += e.units
            batch.append(e)
        self._observer.queue_depth(self.units)
        return batch

    async def take_more(
        self, batch: list[Entry[T, R]], max_units: int, until: float, open_: Callable[[], bool]
    ) -> list[Entry[T, R]]:
        """Under load, what else joins ``batch``: loop turns are given while requests keep
        arriving, each turn yielding the core (grpc.aio's poller thread, which hands the loop one
        call at a time, brings the next), until ``EMPTY_TURNS`` turns in a row bring none, the
        batch holds ``max_units``, ``until`` (``time.monotonic()``) has passed, or the queue
        closes (``open_``)."""
        more: list[Entry[T, R]] = []
        units = sum(e.units for e in batch)
        empty = 0
        while units < max_units and open_() and time.monotonic() < until:
            if not self._entries:
                if empty >= EMPTY_TURNS:
                    break
                _yield_core()
                await asyncio.sleep(0)
                empty += 1
                continue
            if units + self._entries[0].units > max_units:
                break
            e = self._pop()
            units += e.units
            more.append(e)
            empty = 0
        self._observer.queue_depth(self.units)
        return more

    def fail(self, exc: BatcherError) -> None:
        """Every waiting entry fails with ``exc``; none is left."""
        fail(self._entries, exc)
        self._entries.clear()
        self.units = 0
        self._observer.queue_depth(0)

    def _pop(self) -> Entry[T, R]:
        e = self._entries.popleft()
        if e.queued:
            e.queued = False
            self.units -= e.units
        return e
