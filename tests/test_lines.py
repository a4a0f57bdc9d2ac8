"""The image side (``app/vision/finders.py``): the lines that bound how many requests' images wait
for
MediaPipe and the object detector."""

from __future__ import annotations

import numpy as np
import pytest


def test_an_image_line_bounds_requests_only_and_skips_a_late_one() -> None:
    """``ImageLine``: with its thread busy, requests (they carry a deadline) wait up to the limit
    and one more is a 503; background work (no deadline) is neither counted nor refused; a
    request whose deadline passes while it waits is a 504 and its job never runs."""
    import asyncio
    import threading
    import time

    from app.errors import DeadlineExceeded, Unavailable
    from app.vision.lines import ImageLine

    ran: list[str] = []

    async def scenario() -> None:
        line = ImageLine("the test model", "test", limit=2)
        free = threading.Event()
        line.executor.submit(free.wait)
        far = time.monotonic() + 60
        waiting = asyncio.ensure_future(line.run(lambda: ran.append("request"), far))
        background = asyncio.ensure_future(line.run(lambda: ran.append("background"), None))
        soon = asyncio.ensure_future(line.run(lambda: ran.append("soon"), time.monotonic() + 0.02))
        await asyncio.sleep(0.1)  # all three wait; soon's deadline passes meanwhile
        assert line.waiting == 2  # the background job is not counted
        with pytest.raises(Unavailable, match="2 images wait for the test model"):
            await line.run(lambda: ran.append("refused"), far)
        free.set()
        await asyncio.gather(waiting, background)
        with pytest.raises(DeadlineExceeded, match="while it waited for the test model"):
            await soon
        assert line.waiting == 0
        line.close()

    asyncio.run(scenario())
    assert ran == ["request", "background"]  # never "soon", never "refused"


def test_an_image_line_never_runs_a_waiting_request_whose_client_has_gone() -> None:
    """As the batching queue drops a gone client's hands before inference, the image line drops
    its image before MediaPipe or the object detector: a robot that gave up on a busy server
    left its frame to take 30 ms of MediaPipe (seconds of the object detector) from the next."""
    import asyncio
    import threading
    import time

    from app.errors import ClientGone
    from app.vision.lines import ImageLine
    from app.vision.object_finder import ObjectFinder

    ran: list[str] = []

    class Detector:  # the object detector's interface, blocking until let go
        def __init__(self) -> None:
            self.free = threading.Event()

        def detect(self, rgb, queries):  # type: ignore[no-untyped-def]
            self.free.wait(10)
            ran.append("detector")
            return []

    async def scenario() -> None:
        line = ImageLine("the test model", "test", limit=4)
        free = threading.Event()
        far = time.monotonic() + 60
        first = asyncio.ensure_future(line.run(lambda: free.wait(10), far))  # holds the thread
        left = asyncio.Event()
        waiting = asyncio.ensure_future(line.run(lambda: ran.append("gone"), far, left.wait))
        stays = asyncio.Event()
        kept = asyncio.ensure_future(line.run(lambda: ran.append("kept"), far, stays.wait))
        await asyncio.sleep(0.05)
        left.set()  # its client disconnects while it waits
        with pytest.raises(ClientGone, match="while its image waited for the test model"):
            await waiting
        free.set()
        await asyncio.gather(first, kept)
        assert line.waiting == 0
        line.close()

        finder = ObjectFinder(Detector(), "a test detector", max_waiting=4)  # type: ignore[arg-type]
        rgb = np.zeros((8, 8, 3), dtype=np.uint8)
        busy = asyncio.ensure_future(finder.detect(rgb, None, far))
        gone = asyncio.Event()
        late = asyncio.ensure_future(finder.detect(rgb, None, far, gone.wait))
        await asyncio.sleep(0.05)
        gone.set()
        with pytest.raises(ClientGone):  # not "the object detector failed"
            await late
        finder.detector.free.set()  # type: ignore[union-attr]
        await busy
        finder.close()

    asyncio.run(scenario())
    assert ran == ["kept", "detector"]  # never "gone", and the detector ran once
