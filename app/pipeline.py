"""What every transport runs, for a request or a stream's frame: a frame (or a client's keypoints)
through the image side (its decoding, :mod:`app.hands`, :mod:`app.vision`), the observation
(:mod:`app.observation`) and the model side (:mod:`app.inference.predictor`) to the answer. Each
step hands its result down to the next; nothing returns to an earlier one."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from app.errors import DeadlineExceeded, InvalidInput, Unavailable
from app.gone import Gone
from app.hands.batched import Hands
from app.hands.tracking import HandTrack
from app.inference.engine import LoadedModel
from app.inference.predictor import Predictor
from app.observation import (
    Observation,
    ObservedObject,
    build_observation,
    ms,
    new_timings,
    objects_from_request,
    response,
)
from app.schemas import ObjectIn, PredictRequest
from app.settings import Settings
from app.vision import decode as imaging
from app.vision.detection_cache import SceneCache, SceneDetections
from app.vision.lines import ImageLine
from app.vision.object_finder import ObjectFinder

_T = TypeVar("_T")


async def _timed(work: Awaitable[_T]) -> tuple[_T, float]:
    t = time.perf_counter()
    out = await work
    return out, time.perf_counter() - t


@dataclass(frozen=True)
class ImageRequest:
    """An encoded frame and how to answer it. Its objects: ``objects`` from the client; else the
    detections of ``scene`` (a ``POST /predict`` scene id: reused, re-detected in the background
    when due, only its first frame waits) or of ``detections`` (a stream's own: never waited
    for; the answer's ``detection`` says how old they are); else the detector's on this frame,
    looking for ``queries`` (or the configured list). ``track``: a stream's hands, followed from
    its last frame (:class:`app.hands.tracking.HandTrack`)."""

    data: bytes
    objects: Sequence[ObjectIn] | None = None
    top_k: int | None = None
    model: str | None = None
    queries: Sequence[str] | None = None
    scene: str | None = None
    detections: SceneDetections | None = None
    track: HandTrack | None = None


class Pipeline:
    """What ``POST /predict``, the Open Inference Protocol's models and the streams run."""

    def __init__(
        self,
        predictor: Predictor,
        hands: Hands,
        settings: Settings,
        on_detect: Callable[[float], None] | None = None,
        objects: ObjectFinder | None = None,
    ) -> None:
        self.predictor = predictor
        self.hands = hands
        self.settings = settings
        self._on_detect = on_detect
        # requests' and streams' frames are decoded here (at most MMITF_MAX_IMAGE_QUEUE wait)
        self.decoding = ImageLine(
            "image decoding", "decode", settings.max_image_queue, threads=settings.decode_threads
        )
        self.objects = objects or ObjectFinder(
            None, "no object detector is loaded", max_waiting=settings.max_image_queue
        )
        self.scenes = SceneCache(
            self.objects, settings.detector_refresh_s, settings.detector_change_threshold
        )

    def warm_up(self) -> None:
        """Each step's first run, which pays for lazy initialisation, done before any request."""
        imaging.warm_up()
        self.hands.warm_up()
        self.objects.warm_up()

    def close(self) -> None:
        self.decoding.close()
        self.scenes.close()

    async def predict_keypoints(
        self, req: PredictRequest, model: str | None, deadline: float, gone: Gone | None = None
    ) -> dict[str, Any]:
        start = time.perf_counter()
        chosen = self.predictor.model(model or req.model)
        observation = self.keypoints_observation(req)
        return await self.answer(
            observation, chosen, req.top_k, deadline, start, new_timings(), gone
        )

    def keypoints_observation(self, req: PredictRequest) -> Observation:
        """A client's hands and objects, checked (422 on anything unusable)."""
        objects = objects_from_request(req.objects, self.settings)
        hands = [(h.landmarks, h.handedness) for h in req.hands]
        return build_observation(req.image.width, req.image.height, objects, hands, self.settings)

    async def predict_image(
        self, req: ImageRequest, deadline: float, gone: Gone | None = None
    ) -> dict[str, Any]:
        """The answer for an encoded frame."""
        result, _ = await self._image(req, deadline, gone)
        return result

    async def predict_image_annotated(
        self, req: ImageRequest, deadline: float, gone: Gone | None = None
    ) -> tuple[dict[str, Any], bytes]:
        """The answer, and the frame with it drawn on as a JPEG (:mod:`app.vision.drawing`)."""
        from app.vision.drawing import draw, encode_jpeg

        result, rgb = await self._image(req, deadline, gone)
        jpeg = await asyncio.get_running_loop().run_in_executor(
            None, lambda: encode_jpeg(draw(rgb, result))
        )
        return result, jpeg

    async def decode(
        self, data: bytes, deadline: float | None = None, gone: Gone | None = None
    ) -> tuple[imaging.Decoded, float]:
        """The frame, checked against the image limits and decoded on the decode line, and the
        seconds that took; not decoded when the client has gone by its turn (``gone``)."""
        s = self.settings

        def job() -> tuple[imaging.Decoded, float]:
            t = time.perf_counter()
            decoded = imaging.decode(data, max_pixels=s.max_image_pixels, max_side=s.max_image_side)
            return decoded, time.perf_counter() - t

        return await self.decoding.run(job, deadline, gone)

    async def _image(
        self, req: ImageRequest, deadline: float, gone: Gone | None
    ) -> tuple[dict[str, Any], npt.NDArray[np.uint8]]:
        start = time.perf_counter()
        chosen = self.predictor.model(req.model)
        if req.objects is None and not self.objects.available:
            raise InvalidInput(
                f"{self.objects.status}. Send the objects with the image: a multipart field "
                '`objects`, the JSON list of {label, centroid | box} (on a stream, {"type": '
                '"objects", "objects": [...]} before the frames)',
                code="objects_required",
            )
        settings = self.settings
        objects = None if req.objects is None else objects_from_request(req.objects, settings)
        cached = req.scene is not None or req.detections is not None
        decoded, decode_s = await self.decode(req.data, deadline, gone)
        timings = new_timings(decode=ms(decode_s))
        if objects is not None or cached:  # hands first, objects from them
            found, took = await self.hands.find(decoded.rgb, deadline, req.track)
        else:  # hands and objects at once
            (found, took), (detected, objects_took) = await asyncio.gather(
                self.hands.find(decoded.rgb, deadline, req.track),
                _timed(self.objects.detect(decoded.rgb, req.queries, deadline, gone)),
            )
            objects = detected[: settings.max_objects]
            timings["objects"] = ms(objects_took)
        detection = None
        if objects is None:  # a scene's or a stream's cached detections
            t = time.perf_counter()
            objects = await self._cached(req, decoded.rgb, [h.landmarks for h in found])
            timings["objects"] = ms(time.perf_counter() - t)
            if req.detections is not None:
                detection = req.detections.status()
        timings["hands"] = ms(took)
        if self._on_detect is not None:
            self._on_detect(took)
        observation = build_observation(
            decoded.width,
            decoded.height,
            objects,
            [(h.landmarks, h.handedness) for h in found[: settings.max_hands]],
            settings,
            detected=True,
        )
        result = await self.answer(observation, chosen, req.top_k, deadline, start, timings, gone)
        if detection is not None:
            result["detection"] = detection
        return result, decoded.rgb

    async def _cached(
        self, req: ImageRequest, rgb: npt.NDArray[np.uint8], hands: list[Any]
    ) -> list[ObservedObject]:
        """The objects of the request's scene id (its first frame waits for the detector) or of
        its stream's detections (never waited for: none until the first detection ends)."""
        limit = self.settings.max_objects
        if req.detections is not None:
            return (req.detections.observe(rgb, hands, req.queries) or [])[:limit]
        assert req.scene is not None  # the only other way here
        entry = self.scenes.get(req.scene)
        current = entry.observe(rgb, hands, req.queries)
        if current is None:  # the scene's first frame: its detection is awaited
            current = await entry.wait()
        if current is None:
            raise Unavailable(
                f"the object detector failed on this scene: {entry.error}", code="detector_failed"
            )
        return current[:limit]

    async def answer(
        self,
        observation: Observation,
        chosen: LoadedModel,
        top_k: int | None,
        deadline: float,
        start: float,
        timings: dict[str, float],
        gone: Gone | None = None,
    ) -> dict[str, Any]:
        t = time.perf_counter()
        scores, inference = await self.predictor.score(chosen.name, observation, deadline, gone)
        timings["inference"] = ms(inference)
        timings["queue"] = ms(max(0.0, time.perf_counter() - t - inference))
        answer = response(observation, chosen, scores, top_k, start, timings)
        # the deadline's promise is "served within it, or a 504": an event loop that lags under
        # overload may make the answer after its scores came in time
        if time.monotonic() > deadline:
            raise DeadlineExceeded("the request's deadline passed while its answer was made")
        return answer
