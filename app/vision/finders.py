"""The image side: frames decoded and checked against the limits, and the models that read
them, MediaPipe's hands (:class:`HandFinder`, also each stream's own detector) and the object
detector (:class:`ObjectFinder`), each on its own thread behind an :class:`ImageLine` that bounds
how many requests' images wait (503 beyond it; 504 for one whose deadline passed)."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TypeVar

import numpy as np
import numpy.typing as npt

from app.errors import ClientGone, DeadlineExceeded, InvalidInput, ServiceError, Unavailable
from app.gone import Gone, unless_gone
from app.scene import SceneObject
from app.settings import Settings
from app.vision.decode import Decoded, decode
from app.vision.hands import DetectedHand, HandDetector
from app.vision.objects import OnnxObjectDetector

_T = TypeVar("_T")


def decode_frame(data: bytes, settings: Settings) -> Decoded:
    """An encoded frame, checked against the image limits and decoded to RGB."""
    return decode(data, max_pixels=settings.max_image_pixels, max_side=settings.max_image_side)


def decode_and_detect(
    detector: HandDetector, data: bytes, settings: Settings
) -> tuple[Decoded, list[DetectedHand], float, float]:
    """Decode a frame and find its hands in one go, so one hop to the thread that owns
    ``detector`` does both (a bad image raises before MediaPipe runs): the frame, its hands, and
    the seconds each step took."""
    t = time.perf_counter()
    decoded = decode_frame(data, settings)
    t_hands = time.perf_counter()
    found = detector.detect(decoded.rgb)
    return decoded, found, t_hands - t, time.perf_counter() - t_hands


class ImageLine:
    """One thread that runs a model on requests' images one at a time (MediaPipe's photo
    detector, the object detector). At most ``limit`` requests' images wait for it, each holding
    its frame: one more is a 503. One whose deadline (``time.monotonic()``) has passed by its turn
    is a 504 without running, so the model's time goes to the next image instead. Work without a
    deadline (the background re-detections of streams and scenes) is neither counted nor
    refused."""

    def __init__(self, what: str, thread: str, limit: int) -> None:
        self.what = what  # "hand detection", "the object detector": named in the errors
        self.limit = limit
        self.waiting = 0  # requests' images waiting for, or in, the model (event loop only)
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=thread)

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


class HandFinder:
    """MediaPipe on request images: one static-mode detector shared by all requests, used by one
    thread at a time (MediaPipe's graph is not re-entrant). Also hands out each stream's own
    detector, from a few kept initialised (``stream_spare_detectors``): made at start-up and
    again when a stream ends, not while one starts (on one core, making one beside a new
    stream's first frames slows them)."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self._detector: HandDetector | None = None
        self._lock = threading.Lock()
        self.line = ImageLine("hand detection", "hands", settings.max_image_queue)
        self._spares: list[HandDetector] = []
        self._spares_lock = threading.Lock()
        self._refill = ThreadPoolExecutor(max_workers=1, thread_name_prefix="spare-hands")
        self._refilling: Future[None] | None = None
        self._closed = False

    def _new(self, tracking: bool, max_hands: int | None = None) -> HandDetector:
        return HandDetector(
            max_hands=max_hands or self.settings.max_hands,
            min_detection_confidence=self.settings.hand_min_confidence,
            model_complexity=self.settings.hand_model_complexity,
            tracking=tracking,
            palm_every=self.settings.stream_palm_every,
        )

    def _get(self) -> HandDetector:
        if self._detector is None:
            self._detector = self._new(tracking=False)
        return self._detector

    def warm_up(self) -> None:
        from app.vision import decode as imaging

        imaging.warm_up()
        self.detect(np.zeros((64, 64, 3), dtype=np.uint8))
        self.fill_spares()

    def detect(self, rgb: npt.NDArray[np.uint8]) -> list[DetectedHand]:
        with self._lock:
            return self._get().detect(rgb)

    async def detect_async(
        self, rgb: npt.NDArray[np.uint8], deadline: float | None = None, gone: Gone | None = None
    ) -> list[DetectedHand]:
        return await self.line.run(lambda: self.detect(rgb), deadline, gone)

    async def decode_and_detect_async(
        self, data: bytes, deadline: float | None = None, gone: Gone | None = None
    ) -> tuple[Decoded, list[DetectedHand], float, float]:
        """:func:`decode_and_detect` with the shared photo detector, on its thread; not run
        when the client has gone by its turn (``gone``, :meth:`ImageLine.run`)."""

        def job() -> tuple[Decoded, list[DetectedHand], float, float]:
            with self._lock:
                return decode_and_detect(self._get(), data, self.settings)

        return await self.line.run(job, deadline, gone)

    # -- streams

    def stream_detector(self, max_hands: int | None = None) -> HandDetector:
        """A new detector for one stream (video mode unless ``stream_tracking`` is off), run once
        on a blank frame, since a fresh MediaPipe graph is slow on its first frame. A blank frame
        has no hand, so nothing is tracked from it."""
        detector = self._new(tracking=self.settings.stream_tracking, max_hands=max_hands)
        detector.detect(np.zeros((480, 640, 3), dtype=np.uint8))
        return detector

    def fill_spares(self) -> None:
        """Initialise detectors until ``stream_spare_detectors`` are ready."""
        while True:
            with self._spares_lock:
                if self._closed or len(self._spares) >= self.settings.stream_spare_detectors:
                    return
            detector = self.stream_detector()
            if not self._keep(detector):  # closed meanwhile
                detector.close()
                return

    def _keep(self, detector: HandDetector) -> bool:
        with self._spares_lock:
            if self._closed:
                return False
            self._spares.append(detector)
            return True

    def take_stream_detector(self, max_hands: int | None = None) -> HandDetector:
        """A stream's own detector (blocking: call it off the event loop): a spare when one is
        ready, or the one being made when a refill runs (it is nearly done, and a second
        MediaPipe start-up beside it would slow both), else a new one. A stream that asks
        for another ``max_hands`` than the spares track (``MMITF_MAX_HANDS``) gets a new one."""
        if max_hands is not None and max_hands != self.settings.max_hands:
            return self.stream_detector(max_hands)
        with self._spares_lock:
            detector = self._spares.pop() if self._spares else None
            refill = self._refilling
        if detector is None and refill is not None and not refill.done():
            with contextlib.suppress(Exception):  # a failed refill: make one here instead
                refill.result(timeout=10.0)
            with self._spares_lock:
                detector = self._spares.pop() if self._spares else None
        return detector or self.stream_detector()

    def release_stream_detector(self, detector: HandDetector) -> None:
        """A stream has ended: close its detector (it tracks that stream's hands) and make the
        spares whole again, in the background."""
        detector.close()
        with self._spares_lock:
            if not self._closed and self.settings.stream_spare_detectors:
                self._refilling = self._refill.submit(self.fill_spares)

    def close(self) -> None:
        with self._spares_lock:
            self._closed = True
            spares, self._spares = self._spares, []
        self.line.close()
        self._refill.shutdown(wait=False, cancel_futures=True)
        for detector in spares:
            detector.close()
        if self._detector is not None:
            self._detector.close()


class ObjectFinder:
    """The object detector on request images, in its own thread (a detection can take seconds
    on a CPU; it must not hold up the hands or the event loop). ``detector`` is ``None`` when
    none is installed, and ``status`` says so and what to do."""

    def __init__(
        self,
        detector: OnnxObjectDetector | None,
        status: str,
        on_detect: Callable[[float], None] | None = None,
        *,
        max_waiting: int,  # MMITF_MAX_IMAGE_QUEUE
    ) -> None:
        self.detector = detector
        self.status = status
        self._on_detect = on_detect  # every detection's seconds (requests and streams)
        self.line = ImageLine("the object detector", "objects", max_waiting)

    @property
    def available(self) -> bool:
        return self.detector is not None

    def warm_up(self) -> None:
        if self.detector is not None:
            self.detector.detect(np.zeros((64, 64, 3), dtype=np.uint8))

    async def detect(
        self,
        rgb: npt.NDArray[np.uint8],
        queries: Sequence[str] | None,
        deadline: float | None = None,
        gone: Gone | None = None,
    ) -> list[SceneObject]:
        """The detector's objects in ``rgb``, on its thread; a request's ``deadline`` bounds
        the wait (:class:`ImageLine`), the background detections of streams and scenes
        (:mod:`app.vision.detection_cache`) come without one."""
        detector = self.detector
        if detector is None:
            raise InvalidInput(
                f"this image came without `objects`, and {self.status}", code="objects_required"
            )
        t = time.perf_counter()
        try:
            found = await self.line.run(lambda: detector.detect(rgb, queries), deadline, gone)
        except (ServiceError, ClientGone):  # the line's own 503 or 504; a client gone
            raise
        except Exception as exc:  # the detector's own failure: the service stays up
            raise Unavailable(
                f"the object detector failed: {type(exc).__name__}: {exc}",
                code="detector_failed",
            ) from exc
        if self._on_detect is not None:
            self._on_detect(time.perf_counter() - t)
        return [
            SceneObject(i, o.label, o.centroid, o.box, o.score, "detector")
            for i, o in enumerate(found)
        ]

    def close(self) -> None:
        self.line.close()
