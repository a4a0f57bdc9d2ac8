"""A client that may go away while its request waits: the awaitable that says so, and a wait
that gives up on the work once it has (so work not yet started never runs)."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

from app.errors import ClientGone

Gone = Callable[[], Awaitable[Any]]  # resolves when the client has disconnected
_T = TypeVar("_T")


async def unless_gone(future: asyncio.Future[_T], gone: Gone, when: str) -> _T:
    """``future``'s result, or :class:`ClientGone` once the client has disconnected: that
    cancels the future, so work not yet started never runs (callbacks, not ``asyncio.wait``:
    this runs once per request under load)."""
    watcher: asyncio.Future[None] = asyncio.ensure_future(gone())
    watcher.add_done_callback(lambda w: w.cancelled() or future.cancel())
    try:
        return await future
    except asyncio.CancelledError:
        if watcher.done() and not watcher.cancelled():
            raise ClientGone(f"the client disconnected {when}") from None
        raise
    finally:
        watcher.cancel()
