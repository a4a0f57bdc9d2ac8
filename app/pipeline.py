"""What ``POST /predict`` and the stream run: a frame (or a client's keypoints) through the
image side (:mod:`app.vision.finders`), the scene model (:mod:`app.scene`) and the model side
(:mod:`app.inference.predictor`) to the answer. Each step hands its result down to the next; nothing
returns to an earlier one."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Sequence
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from app.errors import InvalidInput, Unavailable
from app.gone import Gone
from app.inference.engine import LoadedModel
from app.inference.predictor import Predictor
from app.scene import Scene, build_scene, ms, new_timings, objects_from_request, response
from app.schemas import ObjectIn, PredictRequest
from app.settings import Settings
from app.vision.detection_cache import SceneCache
from app.vision.finders import HandFinder, ObjectFinder
from app.vision.tracker import Track

_T = TypeVar("_T")


async def _timed(work: Awaitable[_T]) -> tuple[_T, float]:
    t = time.perf_counter()
    out = await work
    return out, time.perf_counter() - t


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
        scene = self.keypoints_scene(req)
        return await self.answer(scene, chosen, req.top_k, deadline, start, new_timings(), gone)

    def keypoints_scene(self, req: PredictRequest) -> Scene:
        """A client's hands and objects, checked (422 on anything unusable)."""
        objects = objects_from_request(req.objects, self.settings)
        hands = [(h.landmarks, h.handedness) for h in req.hands]
        return build_scene(req.image.width, req.image.height, objects, hands, self.settings)

    async def predict_image(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        """The answer for an encoded frame (the arguments of :meth:`_image`)."""
        result, _ = await self._image(*args, **kwargs)
        return result

    async def predict_image_annotated(
        self, *args: Any, **kwargs: Any
    ) -> tuple[dict[str, Any], bytes]:
        """The answer, and the frame with it drawn on as a JPEG (:mod:`app.vision.drawing`)."""
        from app.vision.drawing import draw, encode_jpeg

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
        track: Track | None = None,
    ) -> tuple[dict[str, Any], npt.NDArray[np.uint8]]:
        """``objects`` from the client, or ``None`` to let the detector find them (looking for
        ``queries``, or the configured list). With ``scene``, the detections of that scene id
        are reused (re-detected in the background when due, :mod:`app.vision.detection_cache`);
        only its first
        frame waits for the detector. With ``track``, a stream's frame: its hands followed from
        the stream's last frame (:class:`app.vision.tracker.Track`)."""
        start = time.perf_counter()
        chosen = self.predictor.model(model)
        if objects is None and not self.objects.available:
            raise InvalidInput(
                f"{self.objects.status}. Send the objects with the image: a multipart field "
                "`objects`, the JSON list of {label, centroid | box}",
                code="objects_required",
            )
        client_objects = None if objects is None else objects_from_request(objects, self.settings)
        if client_objects is not None or scene is not None:  # hands first, objects from them
            decoded, found, decode_s, took = await self.hands.decode_and_find(
                data, deadline, gone, track
            )
            timings = new_timings(decode=ms(decode_s))
        else:  # decode, then hands and objects at once
            decoded, decode_s = await self.hands.decode(data, deadline, gone)
            timings = new_timings(decode=ms(decode_s))
            (found, took), (detected, objects_took) = await asyncio.gather(
                self.hands.find(decoded.rgb, deadline, track),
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
