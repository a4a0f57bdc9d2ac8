"""One thread that runs functions for the event loop, measuring how far the loop lags; and the
measured cost of serving a unit of a batching queue."""

from __future__ import annotations

import asyncio
import contextlib
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, TypeVar

R = TypeVar("R")
_LAG_WEIGHT = 0.3  # EWMA weight of each job's loop lag


class Worker:
    """One thread that runs functions for the event loop: ``await worker.run(fn, *args)``.

    Lighter than ``loop.run_in_executor`` on a ``ThreadPoolExecutor``: a queue put on the way in
    and one ``call_soon_threadsafe`` on the way out, no ``concurrent.futures`` future to wrap
    (``bench/overheads.py`` times both). Jobs run in order; one whose future was cancelled
    before it started is skipped; a result for a future that is done by then (its caller gave
    up) is dropped.
    ``close`` lets queued jobs finish and ends the thread.

    It also measures the event loop's lag: how long a finished job's callback waits before the
    loop runs it (the time a request that has arrived waits before its handler runs, when the
    loop is saturated), as :attr:`lag_s`, smoothed over the last jobs.
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self._jobs: queue.SimpleQueue[tuple[Any, ...] | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._lock = threading.Lock()
        self.lag_s = 0.0
        self._job_started: float | None = None  # when the job running now started

    def run(
        self,
        fn: Callable[..., R],
        *args: Any,
        then: Callable[[Any, bool], None] | None = None,
    ) -> asyncio.Future[R]:
        """``fn(*args)`` on the worker's thread; the future gets its result or exception.
        ``then(outcome, ok)``, when given, runs on the loop first, in the same callback, even
        when the future is done by then: what it wakes runs a loop step before the awaiter of
        the future does."""
        if self._closed:
            raise RuntimeError(f"worker {self.name} is closed")
        with self._lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._serve, name=self.name, daemon=True)
                self._thread.start()
        loop = asyncio.get_running_loop()
        future: asyncio.Future[R] = loop.create_future()
        self._jobs.put((loop, future, fn, args, then))
        return future

    @property
    def running_for_s(self) -> float:
        """How long the job running now has run (0 when none does): every queue that shares
        this thread waits on it."""
        started = self._job_started  # set and cleared by the thread; a read here
        return 0.0 if started is None else time.monotonic() - started

    def close(self) -> None:
        self._closed = True
        self._jobs.put(None)

    def _serve(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            loop, future, fn, args, then = job
            if future.done():  # cancelled while it waited (a read; set only on the loop)
                continue
            self._job_started = time.monotonic()
            try:
                outcome, ok = fn(*args), True
            except Exception as exc:  # the caller's to handle
                outcome, ok = exc, False
            finally:
                self._job_started = None
            with contextlib.suppress(RuntimeError):  # the loop has closed: nobody to tell
                loop.call_soon_threadsafe(self._settle, future, outcome, ok, then, time.monotonic())

    def _settle(
        self,
        future: asyncio.Future[Any],
        outcome: Any,
        ok: bool,
        then: Callable[[Any, bool], None] | None,
        finished: float,
    ) -> None:
        self.lag_s += _LAG_WEIGHT * (time.monotonic() - finished - self.lag_s)
        _settle(future, outcome, ok, then)


def _settle(
    future: asyncio.Future[Any],
    outcome: Any,
    ok: bool,
    then: Callable[[Any, bool], None] | None = None,
) -> None:
    try:
        if then is not None:
            then(outcome, ok)
    finally:
        if not future.done():
            if ok:
                future.set_result(outcome)
            else:
                future.set_exception(outcome)


class UnitCost:
    """What serving one unit of a batching queue costs, queue to answer, as measured: while
    batches run back to back, the time from one batch's start to the next's (everything the
    process did meanwhile, not the model alone) over the first batch's units; else a batch's
    own run over its units. The figure is a ratio of sums over the last ``window`` batches, not
    a mean of ratios: a batch of one whose cycle also parsed a burst of arrivals would
    otherwise count as the cost of each. It starts at 1 ms (a batch of one takes ≈0.5 ms)."""

    def __init__(self, window: int = 32, first_s: float = 0.001) -> None:
        self.seconds = first_s
        self._window: deque[tuple[float, int]] = deque(maxlen=window)
        self._sums = [0.0, 0]
        self._previous: tuple[float, int] | None = None  # the last batch's start and units

    def idle(self) -> None:
        """The queue has emptied: the next batch's cycle is no cost."""
        self._previous = None

    def started(self, at: float) -> None:
        if self._previous is not None:  # back to back: the whole cycle is the cost
            self._learn(at - self._previous[0], self._previous[1])

    def ended(self, started: float, ended: float, units: int, *, more: bool) -> None:
        """A batch has ended; ``more``: others wait (the next starts back to back)."""
        self._previous = (started, units) if more else None
        if not more:
            self._learn(ended - started, units)

    def _learn(self, seconds: float, units: int) -> None:
        if len(self._window) == self._window.maxlen:
            old_s, old_u = self._window[0]
            self._sums[0] -= old_s
            self._sums[1] -= old_u
        self._window.append((seconds, units))
        self._sums[0] += seconds
        self._sums[1] += units
        self.seconds = self._sums[0] / max(1, self._sums[1])
