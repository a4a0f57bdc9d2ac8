"""A request in a batching queue (``app/inference/batcher.py``) and what becomes of it: its entry,
its deadline's expiry, the entries dropped before a batch runs (caller gone, deadline passed), a
batch's answers delivered to the callers still waiting, the entries failed when a drain runs out
of time, and the batch function timed on the worker's thread."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from app.inference.queue_contract import BatcherError, BatchObserver, Expired, origin

T = TypeVar("T")
R = TypeVar("R")


def deliver(batch: Sequence[Entry[Any, Any]], outcome: Any, ok: bool) -> None:
    """A batch's results, one to each caller still waiting, or its failure to all of them."""
    if ok:
        try:
            count = len(outcome)
        except TypeError:
            count = -1
        if count != len(batch):
            outcome = RuntimeError(f"batch function gave {count} results for {len(batch)}")
            ok = False
    if not ok:  # (each entry's deadline timer is cancelled by its future's done callback)
        for e in batch:
            if not e.future.done():
                e.future.set_exception(outcome)
        return
    for e, r in zip(batch, outcome, strict=True):
        if not e.future.done():
            e.future.set_result(r)


def timed(fn: Callable[[list[T]], Sequence[R]], items: list[T], ran: list[float]) -> Sequence[R]:
    """``fn(items)``, its seconds put in ``ran[0]`` (on the worker's thread: the time the batch
    ran, not its wait for the thread or the loop's for its answer)."""
    start = time.perf_counter()
    try:
        return fn(items)
    finally:
        ran[0] = time.perf_counter() - start


@dataclass
class Entry(Generic[T, R]):
    item: T
    units: int
    future: asyncio.Future[R]
    deadline: float | None  # time.monotonic()
    enqueued: float = field(default_factory=time.monotonic)
    timer: asyncio.TimerHandle | None = None  # fails the future when the deadline passes
    expired: bool = False
    queued: bool = True  # counted in the queue's units
    origin: str = field(default_factory=origin.get)  # its request's transport


def expire(entry: Entry[Any, Any], observer: BatchObserver) -> None:
    """The deadline has passed: the caller gets its 504 now, queued or running."""
    if not entry.future.done():
        entry.expired = True
        entry.future.set_exception(Expired("the request's deadline passed"))
        observer.dropped("deadline", 1)


def prune(batch: list[Entry[T, R]], observer: BatchObserver) -> list[Entry[T, R]]:
    """The entries of ``batch`` still to run: those whose caller has gone are dropped, those
    whose deadline has passed failed with :class:`Expired`; each kind reported once."""
    now = time.monotonic()
    kept = []
    gone = late = 0
    for e in batch:
        if e.future.done():  # cancelled by a caller that went away, or expired
            gone += not e.expired
        elif e.deadline is not None and now > e.deadline:
            if e.timer is not None:
                e.timer.cancel()
            e.expired = True
            e.future.set_exception(Expired("the request's deadline passed in the queue"))
            late += 1
        else:
            kept.append(e)
    if gone:
        observer.dropped("client_gone", gone)
    if late:
        observer.dropped("deadline", late)
    return kept


def fail(entries: Iterable[Entry[Any, Any]], exc: BatcherError) -> None:
    """Each entry's caller still waiting gets ``exc``; none is queued any more."""
    for e in entries:
        e.queued = False
        if e.timer is not None:
            e.timer.cancel()
        if not e.future.done():
            e.future.set_exception(exc)
