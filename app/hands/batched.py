"""The service's hands: MediaPipe's two hand models (:mod:`app.hands.models`) behind batching
queues of their own (:class:`app.inference.batcher.Batcher`), so every stream's and request's
frames that wait for the palm detector at once go to it in one ONNX Runtime call, and likewise
the crops that wait for the landmark model; each model on a thread of its own, so a palm
detection (the larger model) does not hold up the landmark runs of tracked hands. The queues give
the hands what they give the transformer: deadlines, a bound, drain, and their metrics
(``mmitf_batch_size_hands{model="hand_landmarks"}`` and ``{model="palm_detection"}``).

A stream keeps a :class:`~app.hands.tracking.HandTrack` of its hands (:meth:`Hands.new_track`): a
few numbers and rectangles, nothing to make when a stream opens or give back when it closes.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from app.hands.geometry import Palm, Region
from app.hands.models import DetectedHand, HandModels, Image, Reading
from app.hands.tracking import HandTrack, find_hands
from app.inference.batcher import Batcher
from app.inference.batches import logged
from app.inference.faults import with_faults
from app.inference.predictor import queued
from app.inference.queue_contract import BatchObserver
from app.inference.worker import Worker
from app.settings import Settings

PALMS, LANDMARKS = "palm_detection", "hand_landmarks"  # the queues' names in the metrics


class Hands:
    """The hands in requests' and streams' decoded frames, through the two batching queues."""

    def __init__(
        self, settings: Settings, observer: Callable[[str], BatchObserver] | None = None
    ) -> None:
        self.settings = settings
        self.models = HandModels(
            settings.hands_dir,
            complexity=settings.hand_model_complexity,
            min_score=settings.hand_min_confidence,
            threads=settings.intra_op_threads,
            optimize=settings.graph_optimization,
            providers=settings.execution_providers,
        )
        self._workers = [Worker("palms"), Worker("landmarks")]

        def queue(name: str, fn: Callable[[list[Any]], Sequence[Any]], worker: Worker) -> Any:
            return Batcher(
                logged(name, with_faults(name, fn)),
                max_batch_size=settings.hand_max_batch_size,
                max_queue=settings.max_queue,
                stall_s=settings.stall_s,
                worker=worker,
                observer=observer(name) if observer else None,
            )

        self.palm_queue: Batcher[Image, list[Palm]] = queue(
            PALMS, self.models.palms, self._workers[0]
        )
        self.landmark_queue: Batcher[tuple[Image, Region], Reading] = queue(
            LANDMARKS, self.models.landmarks, self._workers[1]
        )

    @property
    def files(self) -> list[str]:
        """The two models' files (``/info``)."""
        return self.models.files

    @property
    def providers(self) -> list[str]:
        """ONNX Runtime's execution providers of the two models (``MMITF_EXECUTION_PROVIDERS``)."""
        return self.models.providers

    def warm_up(self) -> None:
        """A run of each model (ONNX Runtime's first run allocates its buffers)."""
        blank = np.zeros((64, 64, 3), dtype=np.uint8)
        self.models.palms([blank])
        self.models.landmarks([(blank, Region(32, 32, 64, 64))])

    async def start(self) -> None:
        await self.palm_queue.start()
        await self.landmark_queue.start()

    async def stop(self, drain_s: float) -> None:
        await self.palm_queue.stop(drain_s)
        await self.landmark_queue.stop(drain_s)
        for worker in self._workers:
            worker.close()

    @property
    def stalled(self) -> bool:
        return self.palm_queue.stalled or self.landmark_queue.stalled

    def new_track(self, max_hands: int | None = None) -> HandTrack:
        """A stream's track (``max_hands``: the stream's own, else ``MMITF_MAX_HANDS``): its hands
        followed from frame to frame, unless ``MMITF_STREAM_TRACKING`` is off."""
        s = self.settings
        follows = s.stream_tracking
        return HandTrack(
            max_hands or s.max_hands, s.stream_palm_every if follows else 1, follows=follows
        )

    async def find(
        self, rgb: Image, deadline: float | None = None, track: HandTrack | None = None
    ) -> tuple[list[DetectedHand], float]:
        """The hands in a decoded frame (a stream's, with its ``track``; else a photo's), and the
        seconds that took."""
        t = time.perf_counter()
        if track is None:
            track = HandTrack(self.settings.max_hands, follows=False)
        found = await find_hands(self, rgb, track, deadline)
        return found, time.perf_counter() - t

    # how find_hands runs the models here (app.hands.tracking.ModelRunner): through the queues
    async def palms(self, rgb: Image, deadline: float | None) -> list[Palm]:
        result: list[Palm] = await queued(self.palm_queue, rgb, deadline, None)
        return result

    async def landmarks(self, rgb: Image, region: Region, deadline: float | None) -> Reading:
        result: Reading = await queued(self.landmark_queue, (rgb, region), deadline, None)
        return result
