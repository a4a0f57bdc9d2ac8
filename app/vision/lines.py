"""Threads that run a step on requests' images (their decoding, the object detector) behind a
bound on how many wait: :class:`ImageLine`."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

from app.errors import DeadlineExceeded, Unavailable
from app.gone import Gone, unless_gone

_T = TypeVar("_T")


class ImageLine:
    """Threads (one, unless ``threads``) that run a step on requests' images (their decoding,
    the object detector). At most ``limit`` requests' images wait for it, each holding
    its frame: one more is a 503. One whose deadline (``time.monotonic()``) has passed by its turn
    is a 504 without running, so the model's time goes to the next image instead. Work without a
    deadline (the background re-detections of streams and scenes) is neither counted nor
    refused."""

    def __init__(self, what: str, thread: str, limit: int, threads: int = 1) -> None:
        self.what = what  # "image decoding", "the object detector": named in the errors
        self.limit = limit
        self.waiting = 0  # requests' images waiting for, or in, the step (event loop only)
        self.executor = ThreadPoolExecutor(max_workers=threads, thread_name_prefix=thread)

    async def run(
        self, job: Callable[[], _T], deadline: float | None, gone: Gone | None = None
    ) -> _T:
        """``job`` on the line's thread. ``gone`` resolves when the request's client has
        disconnected: a job still waiting then never runs (:class:`ClientGone`)."""
        counted = deadline is not None
        if counted and self.waiting >= self.limit:
            raise Unavailable(
                f"{self.limit} images wait for {self.what}, the most taken "
                "(MMITF_MAX_IMAGE_QUEUE); retry shortly",
                code="queue_full",
            )

        def turn() -> _T:
            if deadline is not None and time.monotonic() > deadline:
                raise DeadlineExceeded(
                    f"the request's deadline passed while it waited for {self.what}"
                )
            return job()

        ahead = self.waiting  # requests' images before this one: it waits
        self.waiting += counted
        try:
            future = asyncio.get_running_loop().run_in_executor(self.executor, turn)
            if gone is None or not ahead:  # runs at once: nothing to watch
                return await future
            return await unless_gone(future, gone, f"while its image waited for {self.what}")
        finally:
            self.waiting -= counted

    def close(self) -> None:
        self.executor.shutdown(wait=False, cancel_futures=True)
