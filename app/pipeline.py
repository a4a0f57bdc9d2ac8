"""Frame -> hands + objects -> features -> the batching queue -> ranked targets.

The one boundary where library errors become the service's (``app/errors.py``): feature errors
are 422s, a full queue or a draining service 503s, a passed deadline a 504.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Awaitable, Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from app import batcher as queue
from app.calibration import baseline_logits, probabilities
from app.detectors.hands import DetectedHand, HandDetector
from app.detectors.objects import OnnxObjectDetector
from app.engine import BaselineEngine, LoadedModel, MMITFEngine, manifest_default
from app.errors import (
    ClientGone,
    DeadlineExceeded,
    InvalidInput,
    PayloadTooLarge,
    ServiceError,
    Unavailable,
)
from app.features import (
    NUM_LANDMARKS,
    FeatureBatch,
    FeatureError,
    check_coordinates,
    encode_batch,
)
from app.imaging import Decoded, decode
from app.schemas import ObjectIn, PredictRequest
from app.settings import Settings

FloatArray = npt.NDArray[np.float64]
Gone = Callable[[], Awaitable[Any]]  # resolves when the client has disconnected


@dataclass(frozen=True)
class SceneObject:
    """An object of the frame as the response reports it."""

    index: int
    label: str | None
    centroid: tuple[float, float]
    box: tuple[float, float, float, float] | None
    score: float | None  # a detector's confidence; None for the client's objects
    source: str  # "client" or "detector"

    def as_json(self) -> dict[str, Any]:
        return {"index": self.index, "label": self.label, "centroid": self.centroid,
                "box": self.box, "score": self.score, "source": self.source}  # fmt: skip


@dataclass(frozen=True)
class Hand:
    """A hand to score: its landmarks (pixels) and handedness (the person's own hand)."""

    landmarks: FloatArray  # (21, 2)
    handedness: str | None


@dataclass(frozen=True)
class Scene:
    """What a frame holds, checked and ready for the model."""

    width: int
    height: int
    objects: list[SceneObject]
    centroids: FloatArray  # (N, 2)
    hands: list[Hand]


@dataclass
class Job:
    """One request's hands for one model: the batching queue's item (its size: the hands)."""

    scene: Scene


def objects_from_request(objects: Sequence[ObjectIn], settings: Settings) -> list[SceneObject]:
    if len(objects) > settings.max_objects:
        raise InvalidInput(
            f"{len(objects)} objects sent; at most {settings.max_objects} are served "
            "(MMITF_MAX_OBJECTS)",
            code="too_many_objects",
        )
    out = []
    for i, o in enumerate(objects):
        if o.box is not None:
            x0, y0, x1, y1 = o.box
            centroid = ((x0 + x1) / 2.0, (y0 + y1) / 2.0)
        else:
            assert o.centroid is not None
            centroid = o.centroid
        out.append(SceneObject(i, o.label, centroid, o.box, None, "client"))
    return out


def build_scene(
    width: int,
    height: int,
    objects: list[SceneObject],
    hands: Sequence[tuple[Sequence[Sequence[float]] | FloatArray, str | None]],
    settings: Settings,
    *,
    detected: bool = False,
) -> Scene:
    """Check a frame's hands and objects (422 on anything unusable); the features themselves are
    computed for a whole batch at once, in the batch function. ``detected``: the hands are
    MediaPipe's, found in the frame, so only the objects are checked against the image: a hand
    partly out of the frame has landmarks beyond its edge, further than the margin a client's
    may lie when the frame is a close crop, and the request must not fail on it."""
    if len(hands) > settings.max_hands:
        raise InvalidInput(
            f"{len(hands)} hands sent; at most {settings.max_hands} are served (MMITF_MAX_HANDS)",
            code="too_many_hands",
        )
    centroids = np.array([o.centroid for o in objects], dtype=np.float64).reshape(-1, 2)
    checked = []
    for i, (landmarks, handedness) in enumerate(hands):
        lm = np.asarray(landmarks, dtype=np.float64)
        if lm.shape != (NUM_LANDMARKS, 2):
            raise InvalidInput(
                f"hand {i} has {len(lm)} landmarks; MediaPipe's 21 (x, y) points are expected",
                code="invalid_landmarks",
            )
        checked.append(Hand(lm, handedness))
    try:
        check_coordinates(
            [] if detected else [h.landmarks for h in checked],
            centroids,
            (width, height),
            settings.coordinate_margin,
        )
    except FeatureError as exc:
        raise InvalidInput(str(exc), code="invalid_coordinates") from exc
    return Scene(width, height, objects, centroids, checked)


@dataclass(frozen=True)
class HandScores:
    """One hand's answer from a model: per token (its objects, then the non-object token) the
    model's score and the calibrated probability (``app/calibration.py``; they sum to 1)."""

    scores: FloatArray  # (N + 1,)
    probabilities: FloatArray  # (N + 1,)


def rank(scene: Scene, scored: Sequence[HandScores], top_k: int | None) -> list[dict[str, Any]]:
    """The response's hands: objects ranked by score, the top token as the answer."""
    n = len(scene.objects)
    objects = scene.objects
    out = []
    for i, (hand, s) in enumerate(zip(scene.hands, scored, strict=True)):
        values = [float(v) for v in s.scores]
        probs = [float(v) for v in s.probabilities]
        entries = [{"index": o.index, "label": o.label, "score": values[j],
                    "probability": probs[j], "centroid": o.centroid}
                   for j, o in enumerate(objects)]  # fmt: skip
        order = sorted(range(n), key=lambda j: -values[j])
        ranking = [entries[j] for j in order[: top_k if top_k is not None else n]]
        pointing = n > 0 and values[order[0]] > values[n]
        out.append({
            "index": i,
            "handedness": hand.handedness,
            "landmarks": hand.landmarks.tolist(),
            "pointing": pointing,
            "target": entries[order[0]] if pointing else None,
            "no_object_score": values[n],
            "no_object_probability": probs[n],
            "ranking": ranking,
        })  # fmt: skip
    return out


Scored = tuple[list[HandScores], float]  # each hand's answer, and the batch's inference seconds


def batch_features(jobs: Sequence[Job]) -> FeatureBatch:
    """Every hand of the jobs as one padded batch: ``encode_batch`` once for all of them."""
    pairs = [(job.scene, h) for job in jobs for h in job.scene.hands]
    n_max = max(len(scene.objects) for scene, _ in pairs)
    landmarks = np.stack([h.landmarks for _, h in pairs])
    centroids = np.zeros((len(pairs), n_max, 2))
    counts = np.zeros(len(pairs), dtype=np.int64)
    sizes = np.empty((len(pairs), 2))
    for k, (scene, _) in enumerate(pairs):
        n = len(scene.objects)
        centroids[k, :n] = scene.centroids
        counts[k] = n
        sizes[k] = (scene.width, scene.height)
    return encode_batch(landmarks, centroids, counts, sizes, margin=None)  # checked already


def _mmitf_batch(engine: MMITFEngine, temperature: float) -> Callable[[list[Job]], list[Scored]]:
    def run(jobs: list[Job]) -> list[Scored]:
        t = time.perf_counter()
        scores, logits = engine.run(batch_features(jobs))
        took = time.perf_counter() - t
        out: list[Scored] = []
        k = 0
        for job in jobs:
            tokens = len(job.scene.objects) + 1
            rows = range(k, k + len(job.scene.hands))
            per = [
                HandScores(
                    scores[r, :tokens].astype(np.float64),
                    probabilities(logits[r, :tokens], temperature),
                )
                for r in rows
            ]
            k += len(job.scene.hands)
            out.append((per, took))
        return out

    return run


def _baseline_batch(
    engine: BaselineEngine, temperature: float
) -> Callable[[list[Job]], list[Scored]]:
    def run(jobs: list[Job]) -> list[Scored]:
        t = time.perf_counter()
        landmarks = [h.landmarks for job in jobs for h in job.scene.hands]
        centroids = [job.scene.centroids for job in jobs for _ in job.scene.hands]
        scores = engine.scores(np.stack(landmarks), centroids)
        took = time.perf_counter() - t
        out: list[Scored] = []
        k = 0
        for job in jobs:
            per = [HandScores(s, probabilities(baseline_logits(s), temperature))
                   for s in scores[k : k + len(job.scene.hands)]]  # fmt: skip
            out.append((per, took))
            k += len(job.scene.hands)
        return out

    return run


def batch_function(model: LoadedModel) -> Callable[[list[Job]], list[Scored]]:
    """The batching queue's function for ``model``: jobs in, each hand's scores and
    probabilities out (one model run for the whole batch)."""
    if isinstance(model.engine, BaselineEngine):
        return _baseline_batch(model.engine, model.temperature)
    return _mmitf_batch(model.engine, model.temperature)


class Predictor:
    """The models and their batching queues (one per model, so a batch runs one model)."""

    def __init__(
        self,
        models: dict[str, LoadedModel],
        settings: Settings,
        observer: Callable[[str], queue.BatchObserver] | None = None,
    ) -> None:
        self.models = models
        self.settings = settings
        # the model of requests that name none: the setting, else the weights' manifest's
        self.default = settings.default_model or manifest_default(settings.weights_dir)
        self.queues: dict[str, queue.Batcher[Job, Scored]] = {}
        self._worker = queue.Worker("inference")  # one thread: one batch at a time, any model
        for name, m in models.items():
            self.queues[name] = queue.Batcher(
                batch_function(m),
                max_batch_size=settings.max_batch_size,
                max_wait_ms=settings.max_wait_ms,
                max_queue=settings.max_queue,
                size_of=lambda job: max(1, len(job.scene.hands)),
                worker=self._worker,
                observer=observer(name) if observer else None,
            )

    async def start(self) -> None:
        for q in self.queues.values():
            await q.start()

    async def stop(self, drain_s: float) -> None:
        await asyncio.gather(*(q.stop(drain_s) for q in self.queues.values()))
        self._worker.close()

    def warm_up(self) -> None:
        """One inference per model, so the first request does not pay for lazy initialisation."""
        lm = np.tile([[100.0, 100.0]], (21, 1)) + np.arange(21)[:, None]
        scene = build_scene(
            640,
            480,
            [SceneObject(0, None, (320.0, 240.0), None, None, "client")],
            [(lm, None)],
            self.settings,
        )
        for m in self.models.values():
            batch_function(m)([Job(scene)])

    def model(self, name: str | None) -> LoadedModel:
        key = name or self.default
        if key is None or key not in self.models:
            raise InvalidInput(
                f"no model {key!r}; served: {', '.join(sorted(self.models))}", code="unknown_model"
            )
        return self.models[key]

    async def score(
        self, name: str, scene: Scene, deadline: float, gone: Gone | None = None
    ) -> Scored:
        """Every hand's scores (objects, then the non-object token), and the inference time.

        ``gone`` resolves when the client disconnects: the request is then withdrawn from the
        queue (never run) and :class:`ClientGone` raised, for there is nobody to answer."""
        if not scene.hands:
            return [], 0.0
        try:
            q = self.queues[name]
            waits = q.busy or q.queued_units > 0  # an idle queue runs it at once: nothing to watch
            future = q.submit(Job(scene), deadline=deadline)
            if gone is None or not waits:
                return await future
            # the client going away cancels the future, and the queue drops it before inference
            return await unless_gone(future, gone, "while its request waited")
        except queue.QueueFull as exc:
            raise Unavailable(f"overloaded: {exc}; retry shortly", code="queue_full") from exc
        except queue.Draining as exc:
            raise Unavailable(str(exc), code="draining") from exc
        except queue.DeadlineExceeded as exc:
            raise DeadlineExceeded(str(exc)) from exc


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
        from app import imaging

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
        on a blank frame: a fresh MediaPipe graph spends 45–57 ms on its first frame, ≈20 ms after
        (``bench/overheads.py``).
        A blank frame has no hand, so nothing is tracked from it."""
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
        (:mod:`app.scenes`) come without one."""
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


async def _timed(work: Awaitable[_T]) -> tuple[_T, float]:
    t = time.perf_counter()
    out = await work
    return out, time.perf_counter() - t


def ms(seconds: float) -> float:
    return round(seconds * 1000.0, 3)


def new_timings(**given: float) -> dict[str, float]:
    """The response's ``timings_ms``, in milliseconds."""
    return {"decode": 0.0, "hands": 0.0, "objects": 0.0, "queue": 0.0, "inference": 0.0,
            "total": 0.0, **given}  # fmt: skip


class Pipeline:
    """What ``POST /predict`` and the stream run."""

    def __init__(
        self,
        predictor: Predictor,
        hands: HandFinder,
        settings: Settings,
        on_detect: Callable[[float], None] | None = None,
        objects: ObjectFinder | None = None,
    ) -> None:
        self.predictor = predictor
        self.hands = hands
        self.settings = settings
        self._on_detect = on_detect
        self.objects = objects or ObjectFinder(
            None, "no object detector is loaded", max_waiting=settings.max_image_queue
        )
        from app.scenes import SceneCache

        self.scenes = SceneCache(
            self.objects, settings.detector_refresh_s, settings.detector_change_threshold
        )

    def deadline(self, header_ms: float | None) -> float:
        budget = header_ms if header_ms is not None else self.settings.deadline_ms
        return time.monotonic() + budget / 1000.0

    async def predict_keypoints(
        self, req: PredictRequest, model: str | None, deadline: float, gone: Gone | None = None
    ) -> dict[str, Any]:
        start = time.perf_counter()
        chosen = self.predictor.model(model or req.model)
        objects = objects_from_request(req.objects, self.settings)
        hands = [(h.landmarks, h.handedness) for h in req.hands]
        scene = build_scene(req.image.width, req.image.height, objects, hands, self.settings)
        return await self.answer(scene, chosen, req.top_k, deadline, start, new_timings(), gone)

    async def predict_image(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        """The answer for an encoded frame (the arguments of :meth:`_image`)."""
        result, _ = await self._image(*args, **kwargs)
        return result

    async def predict_image_annotated(
        self, *args: Any, **kwargs: Any
    ) -> tuple[dict[str, Any], bytes]:
        """The answer, and the frame with it drawn on as a JPEG (:mod:`app.annotate`)."""
        from app.annotate import draw, encode_jpeg

        result, rgb = await self._image(*args, **kwargs)
        jpeg = await asyncio.get_running_loop().run_in_executor(
            None, lambda: encode_jpeg(draw(rgb, result))
        )
        return result, jpeg

    async def _image(
        self,
        data: bytes,
        objects: Sequence[ObjectIn] | None,
        top_k: int | None,
        model: str | None,
        deadline: float,
        gone: Gone | None = None,
        queries: Sequence[str] | None = None,
        scene: str | None = None,
    ) -> tuple[dict[str, Any], npt.NDArray[np.uint8]]:
        """``objects`` from the client, or ``None`` to let the detector find them (looking for
        ``queries``, or the configured list). With ``scene``, the detections of that scene id
        are reused (re-detected in the background when due, :mod:`app.scenes`); only its first
        frame waits for the detector."""
        start = time.perf_counter()
        chosen = self.predictor.model(model)
        if len(data) > self.settings.max_body_bytes:
            raise PayloadTooLarge(
                f"the image is {len(data)} bytes; at most {self.settings.max_body_bytes} are taken "
                "(MMITF_MAX_BODY_BYTES)"
            )
        if objects is None and not self.objects.available:
            raise InvalidInput(
                f"{self.objects.status}. Send the objects with the image: a multipart field "
                "`objects`, the JSON list of {label, centroid | box}",
                code="objects_required",
            )
        client_objects = None if objects is None else objects_from_request(objects, self.settings)
        if client_objects is not None or scene is not None:  # hands first, objects from them
            decoded, found, decode_s, took = await self.hands.decode_and_detect_async(
                data, deadline, gone
            )
            timings = new_timings(decode=ms(decode_s))
        else:  # decode, then hands and objects at once, each in its own thread
            t = time.perf_counter()
            decoded = await asyncio.get_running_loop().run_in_executor(
                None, lambda: decode_frame(data, self.settings)
            )
            timings = new_timings(decode=ms(time.perf_counter() - t))
            (found, took), (detected, objects_took) = await asyncio.gather(
                _timed(self.hands.detect_async(decoded.rgb, deadline, gone)),
                _timed(self.objects.detect(decoded.rgb, queries, deadline, gone)),
            )
            client_objects = detected[: self.settings.max_objects]
            timings["objects"] = ms(objects_took)
        if client_objects is None:  # a scene id: its cached detections
            t = time.perf_counter()
            assert scene is not None  # the only way here without client objects
            entry = self.scenes.get(scene)
            current = entry.observe(decoded.rgb, [h.landmarks for h in found], queries)
            if current is None:  # the scene's first frame: its detection is awaited
                current = await entry.wait()
            if current is None:
                raise Unavailable(
                    f"the object detector failed on this scene: {entry.error}",
                    code="detector_failed",
                )
            client_objects = current[: self.settings.max_objects]
            timings["objects"] = ms(time.perf_counter() - t)
        timings["hands"] = ms(took)
        if self._on_detect is not None:
            self._on_detect(took)
        frame = build_scene(
            decoded.width,
            decoded.height,
            client_objects,
            [(h.landmarks, h.handedness) for h in found[: self.settings.max_hands]],
            self.settings,
            detected=True,
        )
        result = await self.answer(frame, chosen, top_k, deadline, start, timings, gone)
        return result, decoded.rgb

    async def answer(
        self,
        scene: Scene,
        chosen: LoadedModel,
        top_k: int | None,
        deadline: float,
        start: float,
        timings: dict[str, float],
        gone: Gone | None = None,
    ) -> dict[str, Any]:
        t = time.perf_counter()
        scores, inference = await self.predictor.score(chosen.name, scene, deadline, gone)
        timings["inference"] = ms(inference)
        timings["queue"] = ms(max(0.0, time.perf_counter() - t - inference))
        return response(scene, chosen, scores, top_k, start, timings)


def response(
    scene: Scene,
    chosen: LoadedModel,
    scores: Sequence[HandScores],
    top_k: int | None,
    start: float,
    timings: dict[str, float],
) -> dict[str, Any]:
    """The ``POST /predict`` response for a scored scene."""
    timings["total"] = ms(time.perf_counter() - start)
    return {
        "image": {"width": scene.width, "height": scene.height},
        "objects": [o.as_json() for o in scene.objects],
        "hands": rank(scene, scores, top_k),
        "model": {"name": chosen.name, "version": chosen.version},
        "timings_ms": timings,
    }
