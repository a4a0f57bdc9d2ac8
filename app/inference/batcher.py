"""An async micro-batching queue: requests from every connection in, one batch function, results
out.

Generic over the items and the batch function (``list[item] -> list[result]``, run in a worker
thread so the event loop keeps serving). Its promises (``docs/operations.md``, "The batching
queue"):

- bounded: the queue holds at most ``max_queue`` units (a unit is what ``size_of`` counts: hands
  for MM-ITF); ``submit`` raises :class:`QueueFull` at once when an item would not fit;
- a batch forms when the engine is free: it takes what is waiting, up to ``max_batch_size`` units;
  under load (items arrived while the previous batch ran) it gives the event loop turns for more
  while they keep arriving, each turn yielding the core to the process's other threads (a
  transport that hands the loop one request at a time from a thread of its own, as grpc.aio's
  poller does, hands it the next), until ``EMPTY_TURNS`` turns in a row bring none, the batch is
  full, or ``max_wait_ms`` has passed since its first item came; at low load a lone request goes
  straight in, and a batch never waits for requests that are not coming;
- admission by the expected wait (the units ahead times the measured cost of one,
  :class:`~app.inference.worker.UnitCost`, and the event loop's lag), :meth:`Batcher.admit`:
  over the request's deadline or ``max_queue_wait_ms``, :class:`Overloaded` at once, so the
  caller can retry elsewhere now; asked once per request, by whoever takes it, before it spends
  any work on it (``submit`` then only holds to the bound);
- a request gets :class:`Expired` when its deadline passes, whether it still waits
  (it is then never run) or its batch runs too long (its result is dropped); one whose caller
  has gone (its future cancelled) is dropped before inference;
- results are set only on futures still waiting; an exception in the batch function fails every
  request of that batch and no other; every accepted request gets exactly one answer;
- ``start`` and ``stop`` are explicit (the service's lifespan calls them); ``stop`` refuses new work
  (:class:`Draining`), lets queued and running work finish within ``drain_s`` and fails whatever is
  left with :class:`Draining`.

The submitting side is synchronous (``put_nowait`` plus an event), as in Ray Serve's batching; the
wait timer starts at a batch's first item; how a batch forms is :mod:`app.inference.forming`.
Batches run on a :class:`~app.inference.worker.Worker`, a
thread of its own (shared by several queues when they should not run at once).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import time
from collections.abc import Callable, Sequence
from typing import Any, Generic, TypeVar

from app.inference.entries import Entry, deliver, expire, fail, prune, timed
from app.inference.forming import Pending
from app.inference.queue_contract import (
    BatcherError,
    BatchObserver,
    Draining,
    Expired,
    Overloaded,
    QueueFull,
    Stalled,
    _NoObserver,
)
from app.inference.worker import UnitCost, Worker

T = TypeVar("T")
R = TypeVar("R")


class Batcher(Generic[T, R]):
    def __init__(
        self,
        fn: Callable[[list[T]], Sequence[R]],
        *,
        max_batch_size: int = 64,
        max_wait_ms: float = 0.0,
        max_queue: int = 1024,
        max_queue_wait_ms: float | None = None,
        stall_s: float | None = None,
        size_of: Callable[[T], int] = lambda _item: 1,
        worker: Worker | None = None,
        observer: BatchObserver | None = None,
    ) -> None:
        if max_batch_size < 1 or max_queue < 1 or max_wait_ms < 0:
            raise ValueError("max_batch_size and max_queue must be >= 1, max_wait_ms >= 0")
        if any(v is not None and v <= 0 for v in (max_queue_wait_ms, stall_s)):
            raise ValueError("max_queue_wait_ms and stall_s must be > 0 (None: no limit)")
        self._fn = fn
        self.max_batch_size = max_batch_size
        self.max_wait_s = max_wait_ms / 1000.0
        self.max_queue = max_queue
        self.max_queue_wait_s = None if max_queue_wait_ms is None else max_queue_wait_ms / 1000
        self.stall_s = stall_s
        self._size_of = size_of
        self._worker = worker or Worker("batcher")
        self._own_worker = worker is None
        self._observer: BatchObserver = observer or _NoObserver()
        self._pending: Pending[T, R] = Pending(self._observer)
        self._wake = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._accepting = False
        self._arrived_while_running = 0
        self._inflight: list[Entry[T, R]] = []
        self._inflight_units = 0
        self._cost = UnitCost()
        self.failures_in_row = 0  # batches whose function raised, since the last that did not

    # -- state

    @property
    def running(self) -> bool:
        return self._task is not None and not self._task.done() and self._accepting

    @property
    def queued_units(self) -> int:
        return self._pending.units

    @property
    def busy(self) -> bool:
        """A batch is running."""
        return bool(self._inflight)

    @property
    def running_for_s(self) -> float:
        """How long the batch on the queue's worker (this queue's, or a sharer's) has run."""
        return self._worker.running_for_s

    @property
    def stalled(self) -> bool:
        return self.stall_s is not None and self.running_for_s > self.stall_s

    @property
    def unit_cost_s(self) -> float:
        """The measured seconds it takes to serve one unit, queue to answer, under load."""
        return self._cost.seconds

    def expected_wait_s(self, units: int = 1) -> float:
        """How long ``units`` submitted now would wait before their batch ends: the event
        loop's lag (a request waits that long before its handler even runs), and, beyond what
        the next batch takes, the units ahead (and the batch in flight) times the measured
        cost per unit. An idle queue expects no wait: it runs what comes at once."""
        if not self._pending and not self._inflight:
            return 0.0
        ahead = self._pending.units + units
        queued = 0.0 if ahead <= self.max_batch_size else (
            ahead + self._inflight_units) * self._cost.seconds  # fmt: skip
        return self._worker.lag_s + queued

    def hold(self, units: int = 1, deadline: float | None = None) -> None:
        """Raise what :meth:`submit` raises for ``units`` arriving now: the queue takes no work
        (:class:`Draining`), a batch has stalled (:class:`Stalled`), the units would not fit
        (:class:`QueueFull`), or the deadline has passed (:class:`Expired`)."""
        if not self._accepting:
            raise Draining("the service is shutting down" if self._task else "not started")
        if self.stalled:
            raise Stalled(f"a batch has run for {self.running_for_s:.1f} s, over {self.stall_s} s")
        if self._pending.units + units > self.max_queue:
            raise QueueFull(f"the queue holds {self._pending.units} of {self.max_queue}")
        if deadline is not None and deadline <= time.monotonic():
            raise Expired("the request's deadline had passed when it arrived")

    def admit(self, units: int = 1, deadline: float | None = None) -> None:
        """The admission decision for ``units`` arriving now, asked once per request by the
        one who takes it (before any work is spent on it): what :meth:`hold` raises, and
        :class:`Overloaded` when the expected wait (:meth:`expected_wait_s`) is longer than
        the deadline leaves, or than ``max_queue_wait_ms``."""
        self.hold(units, deadline)
        budget = self.max_queue_wait_s
        if deadline is not None:
            left = deadline - time.monotonic()
            budget = left if budget is None else min(budget, left)
        if budget is None:
            return
        wait = self.expected_wait_s(units)
        if wait > budget:
            raise Overloaded(
                f"the expected wait is {wait * 1e3:.0f} ms ({self._pending.units} units queued at "
                f"{self._cost.seconds * 1e3:.2f} ms each, the event loop "
                f"{self._worker.lag_s * 1e3:.0f} ms behind), over the {budget * 1e3:.0f} ms "
                "this request may wait",
                wait,
            )

    # -- lifecycle

    async def start(self) -> None:
        if self._task is not None:
            raise RuntimeError("the batcher was started already")
        self._accepting = True
        self._task = asyncio.get_running_loop().create_task(self._loop(), name="batcher")

    async def stop(self, drain_s: float = 10.0) -> None:
        """Refuse new work, finish what is queued and running within ``drain_s``, fail the rest."""
        self._accepting = False
        self._wake.set()
        if self._task is not None:
            try:
                await asyncio.wait_for(asyncio.shield(self._task), timeout=drain_s)
            except TimeoutError:
                self._task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await self._task
        self._fail_all(Draining("the service shut down before the request was served"))
        if self._own_worker:
            self._worker.close()

    # -- submitting

    def submit(self, item: T, *, deadline: float | None = None) -> asyncio.Future[R]:
        """Queue ``item``; its future gets the result or a :class:`BatcherError`. ``deadline`` is
        a ``time.monotonic()`` instant. Raises what :meth:`hold` raises, at once: whether to
        take the request (:meth:`admit`) was decided before."""
        units = max(1, int(self._size_of(item)))
        self.hold(units, deadline)
        loop = asyncio.get_running_loop()
        future: asyncio.Future[R] = loop.create_future()
        entry = Entry(item, units, future, deadline)
        if deadline is not None:
            entry.timer = loop.call_later(
                max(0.0, deadline - time.monotonic()), expire, entry, self._observer
            )
        future.add_done_callback(functools.partial(self._settled_early, entry))
        self._pending.append(entry)
        if self._inflight:  # arriving while a batch runs: the sign of load
            self._arrived_while_running += 1
        self._wake.set()
        return future

    async def __call__(self, item: T, *, deadline: float | None = None) -> R:
        """Submit and wait. Cancelling the caller drops the request before it is run."""
        future = self.submit(item, deadline=deadline)
        return await future

    # -- the loop

    async def _loop(self) -> None:
        while True:
            if not self._pending:
                if not self._accepting:
                    return
                self._cost.idle()
                self._wake.clear()
                await self._wake.wait()
                continue
            under_load = self._arrived_while_running > 0
            batch = self._pending.take(self.max_batch_size)
            if (
                batch
                and self.max_wait_s > 0
                and under_load
                and self._accepting
                and sum(e.units for e in batch) < self.max_batch_size
            ):
                until = batch[0].enqueued + self.max_wait_s
                batch += await self._pending.take_more(
                    batch, self.max_batch_size, until, lambda: self._accepting
                )
            batch = prune(batch, self._observer)
            if not batch:
                continue
            self._arrived_while_running = 0
            self._inflight = batch
            items = [e.item for e in batch]
            started = time.monotonic()
            waits = [started - e.enqueued for e in batch]
            self._inflight_units = units = sum(e.units for e in batch)
            self._cost.started(started)

            # the callers get their results in the worker's own callback, so they answer a loop
            # step before this task goes on (≈30 µs of a request at one request a batch)
            ran = [0.0]  # the batch function's own time, on the worker's thread
            try:
                done = self._worker.run(
                    timed, self._fn, items, ran, then=functools.partial(self._done, batch)
                )
            except Exception as exc:  # the worker is closed
                deliver(batch, exc, False)
            else:
                with contextlib.suppress(Exception):  # delivered to the callers already
                    await done
            self._inflight, self._inflight_units = [], 0
            ended = time.monotonic()
            self._observer.batch(len(batch), units, waits, ran[0], [e.origin for e in batch])
            self._cost.ended(started, ended, units, more=bool(self._pending))

    def _settled_early(self, entry: Entry[T, R], _future: asyncio.Future[R]) -> None:
        """Every entry's future, when done: its deadline timer cancelled; one answered while it
        still waits (its caller gone, or its deadline passed) leaves the count at once: the
        units ahead of a new request, and the depth metric, are what will run."""
        if entry.timer is not None:
            entry.timer.cancel()
        self._pending.left(entry)

    def _done(self, batch: Sequence[Entry[T, R]], outcome: Any, ok: bool) -> None:
        """A batch's outcome: counted, then delivered to its callers."""
        whole = ok and hasattr(outcome, "__len__") and len(outcome) == len(batch)
        self.failures_in_row = 0 if whole else self.failures_in_row + 1
        deliver(batch, outcome, ok)

    def _fail_all(self, exc: BatcherError) -> None:
        """Every entry still running or queued fails with ``exc`` (the drain ran out of time)."""
        fail(self._inflight, exc)
        self._inflight, self._inflight_units = [], 0
        self._pending.fail(exc)
