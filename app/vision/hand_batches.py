"""The hand models behind the service's batching queues (:class:`app.inference.batcher.Batcher`):
every stream's and request's frames that wait for the palm detector at once go to it in one ONNX
Runtime call, and the same for the crops that wait for the landmark model; each model on a
thread of its own, so a palm detection (the larger model) does not hold up the landmark runs of
tracked hands. The queues give the hands what they give the transformer: deadlines, a bound,
drain, and their metrics (``mmitf_batch_size{model="hand_landmarks"}`` and
``{model="palm_detection"}``)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from app.inference.batcher import Batcher
from app.inference.batches import logged
from app.inference.faults import with_faults
from app.inference.predictor import queued
from app.inference.queue_contract import BatchObserver
from app.inference.worker import Worker
from app.settings import Settings
from app.vision.hand_geometry import Palm, Region
from app.vision.tracker import DetectedHand, HandModels, Image, Reading, Track, find_hands

PALMS, LANDMARKS = "palm_detection", "hand_landmarks"  # the queues' names in the metrics


class BatchedRunner:
    """:class:`app.vision.tracker.ModelRunner` through two batching queues."""

    def __init__(
        self,
        models: HandModels,
        settings: Settings,
        observer: Callable[[str], BatchObserver] | None = None,
    ) -> None:
        self.models = models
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

        self.palm_queue: Batcher[Image, list[Palm]] = queue(PALMS, models.palms, self._workers[0])
        self.landmark_queue: Batcher[tuple[Image, Region], Reading] = queue(
            LANDMARKS, models.landmarks, self._workers[1]
        )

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

    async def palms(self, rgb: Image, deadline: float | None) -> list[Palm]:
        result: list[Palm] = await queued(self.palm_queue, rgb, deadline, None)
        return result

    async def landmarks(self, rgb: Image, region: Region, deadline: float | None) -> Reading:
        result: Reading = await queued(self.landmark_queue, (rgb, region), deadline, None)
        return result


class OnnxHands:
    """The service's hands (``MMITF_HANDS=onnx``): :func:`app.vision.tracker.find_hands` on the
    batched runner. A stream's :class:`Track` is a few numbers and rectangles: nothing to make
    when a stream opens, nothing to give back when it closes."""

    name = "mediapipe-models-onnxruntime"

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
        self.runner = BatchedRunner(self.models, settings, observer)
        self.providers = self.models.providers

    def warm_up(self) -> None:
        """A run of each model (ONNX Runtime's first run allocates its buffers)."""
        blank = np.zeros((64, 64, 3), dtype=np.uint8)
        self.models.palms([blank])
        self.models.landmarks([(blank, Region(32, 32, 64, 64))])

    async def start(self) -> None:
        await self.runner.start()

    async def stop(self, drain_s: float) -> None:
        await self.runner.stop(drain_s)

    def new_track(self, max_hands: int, stream: bool) -> Track:
        follows = stream and self.settings.stream_tracking
        return Track(max_hands, self.settings.stream_palm_every if follows else 1, follows=follows)

    def end_track(self, track: Track) -> None:
        """Nothing to give back."""

    async def find(self, rgb: Image, track: Track, deadline: float | None) -> list[DetectedHand]:
        return await find_hands(self.runner, rgb, track, deadline)

    def close(self) -> None:
        """The queues end with :meth:`stop`."""
