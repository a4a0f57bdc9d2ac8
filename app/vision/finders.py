"""The image side: frames decoded and checked against the limits, and the models that read
them: the hands (:class:`HandFinder`, photos and streams' tracked frames) and the object detector
(:class:`ObjectFinder`). Decoding and the object detector run behind an :class:`ImageLine` that
bounds how many requests' images wait (503 beyond it; 504 for one whose deadline passed); the
hand models behind batching queues of their own (:mod:`app.vision.hand_batches`)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol, TypeVar

import numpy as np
import numpy.typing as npt

from app.errors import ClientGone, DeadlineExceeded, InvalidInput, ServiceError, Unavailable
from app.gone import Gone, unless_gone
from app.inference.queue_contract import BatchObserver
from app.scene import SceneObject
from app.settings import Settings
from app.vision.decode import Decoded, decode
from app.vision.objects import OnnxObjectDetector
from app.vision.tracker import DetectedHand, HandModelsError, Track

_T = TypeVar("_T")


def decode_frame(data: bytes, settings: Settings) -> Decoded:
    """An encoded frame, checked against the image limits and decoded to RGB."""
    return decode(data, max_pixels=settings.max_image_pixels, max_side=settings.max_image_side)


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


class HandsEngine(Protocol):
    """What finds the hands in a decoded frame: :class:`app.vision.hand_batches.OnnxHands`, or
    the old path's :class:`app.vision.mediapipe_hands.MediaPipeHands` (``MMITF_HANDS``)."""

    name: str
    providers: list[str]  # ONNX Runtime's execution providers of its models, if it runs on it

    def warm_up(self) -> None: ...
    async def start(self) -> None: ...
    async def stop(self, drain_s: float) -> None: ...
    def new_track(self, max_hands: int, stream: bool) -> Track: ...
    def end_track(self, track: Track) -> None: ...
    async def find(
        self, rgb: npt.NDArray[np.uint8], track: Track, deadline: float | None
    ) -> list[DetectedHand]: ...
    def close(self) -> None: ...


def hands_engine(
    settings: Settings, observer: Callable[[str], BatchObserver] | None = None
) -> HandsEngine:
    """The engine ``MMITF_HANDS`` names, its models loaded and checked (:class:`HandModelsError`
    with what to do when they cannot be)."""
    if settings.hands == "mediapipe":
        try:
            import mediapipe  # noqa: F401  # the old path's runtime, imported by its graphs

            from app.vision.mediapipe_hands import MediaPipeHands
        except ImportError as exc:
            raise HandModelsError(
                f"MMITF_HANDS=mediapipe needs mediapipe 0.10.21 ({exc}): install the `mediapipe` "
                "extra (Python 3.11 or 3.12), or unset MMITF_HANDS to serve the same models on "
                "ONNX Runtime"
            ) from exc
        return MediaPipeHands(settings)
    from app.vision.hand_batches import OnnxHands

    return OnnxHands(settings, observer)


class HandFinder:
    """The hands of requests' and streams' frames: each frame decoded on the decode line's
    threads (at most ``max_image_queue`` requests' frames wait there: 503 beyond), then its
    hands found by the engine (:func:`hands_engine`). A stream keeps a :class:`Track` of its
    hands from frame to frame (:meth:`new_track`)."""

    def __init__(
        self, settings: Settings, observer: Callable[[str], BatchObserver] | None = None
    ) -> None:
        self.settings = settings
        self.engine = hands_engine(settings, observer)
        self.line = ImageLine(
            "image decoding", "decode", settings.max_image_queue, threads=settings.decode_threads
        )

    @property
    def name(self) -> str:
        return self.engine.name

    @property
    def providers(self) -> list[str]:
        return self.engine.providers

    def warm_up(self) -> None:
        from app.vision import decode as imaging

        imaging.warm_up()
        self.engine.warm_up()

    async def start(self) -> None:
        await self.engine.start()

    async def stop(self, drain_s: float) -> None:
        await self.engine.stop(drain_s)

    def new_track(self, max_hands: int | None = None) -> Track:
        """A stream's track (``max_hands``: the stream's own, else ``MMITF_MAX_HANDS``)."""
        return self.engine.new_track(max_hands or self.settings.max_hands, stream=True)

    def end_track(self, track: Track) -> None:
        self.engine.end_track(track)

    async def decode(
        self, data: bytes, deadline: float | None = None, gone: Gone | None = None
    ) -> tuple[Decoded, float]:
        """The frame, decoded and checked against the limits on the decode line, and the
        seconds that took; not decoded when the client has gone by its turn (``gone``)."""

        def job() -> tuple[Decoded, float]:
            t = time.perf_counter()
            return decode_frame(data, self.settings), time.perf_counter() - t

        return await self.line.run(job, deadline, gone)

    async def find(
        self, rgb: npt.NDArray[np.uint8], deadline: float | None = None, track: Track | None = None
    ) -> tuple[list[DetectedHand], float]:
        """The hands in a decoded frame (a stream's, with its ``track``), and the seconds."""
        t = time.perf_counter()
        if track is None:
            track = self.engine.new_track(self.settings.max_hands, stream=False)
        found = await self.engine.find(rgb, track, deadline)
        return found, time.perf_counter() - t

    async def decode_and_find(
        self,
        data: bytes,
        deadline: float | None = None,
        gone: Gone | None = None,
        track: Track | None = None,
    ) -> tuple[Decoded, list[DetectedHand], float, float]:
        """:meth:`decode`, then :meth:`find`: the frame, its hands, the seconds of each."""
        decoded, decode_s = await self.decode(data, deadline, gone)
        found, took = await self.find(decoded.rgb, deadline, track)
        return decoded, found, decode_s, took

    def close(self) -> None:
        self.line.close()
        self.engine.close()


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
