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

from app.depth.depthmap import DepthMap
from app.depth.space import Camera, camera_of, locate, read_depth
from app.errors import DeadlineExceeded, InvalidInput, Unavailable
from app.gone import Gone
from app.hands.batched import Hands
from app.hands.tracking import HandTrack
from app.inference.engine import LoadedModel
from app.inference.predictor import Predictor
from app.observation import (
    Hand,
    Observation,
    ObservedObject,
    build_observation,
    keypoints_observation,
    ms,
    new_timings,
    objects_from_request,
    response,
)
from app.schemas.requests import CameraIn, ObjectIn, PredictRequest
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
class Space:
    """A request's camera, checked, and its depth, read (``None``: it sent none)."""

    camera: Camera
    depth: DepthMap | None


@dataclass(frozen=True)
class ImageRequest:
    """An encoded frame and how to answer it. Its objects: ``objects`` from the client; else the
    detections of ``scene`` (a ``POST /predict`` scene id: reused, re-detected in the background
    when due, only its first frame waits) or of ``detections`` (a stream's own: never waited
    for; the answer's ``detection`` says how old they are); else the detector's on this frame,
    looking for ``queries`` (or the configured list). ``track``: a stream's hands, followed from
    its last frame (:class:`app.hands.tracking.HandTrack`). ``camera`` and ``depth``: the 3D
    answers (:mod:`app.depth.space`)."""

    data: bytes
    objects: Sequence[ObjectIn] | None = None
    top_k: int | None = None
    model: str | None = None
    queries: Sequence[str] | None = None
    scene: str | None = None
    detections: SceneDetections | None = None
    track: HandTrack | None = None
    camera: CameraIn | None = None  # for answers in metres (app.depth.space)
    depth: bytes | npt.NDArray[Any] | None = None  # a 16-bit PNG, or metres; needs the camera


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
        self,
        req: PredictRequest,
        model: str | None,
        deadline: float,
        gone: Gone | None = None,
        camera: CameraIn | None = None,
        depth: bytes | npt.NDArray[Any] | None = None,
    ) -> dict[str, Any]:
        """The answer for a client's keypoints; ``camera``: a stream's, where the request
        brings none; ``depth``: a depth frame aligned with the frame the landmarks are of."""
        start = time.perf_counter()
        chosen = self.predictor.model(model or req.model)
        given = req.camera or camera
        if depth is not None and given is None:
            raise _camera_required()
        cam = None if given is None else camera_of(given, req.image.width, req.image.height)
        observation = keypoints_observation(req, self.settings, cam)
        timings, space = new_timings(), None
        if cam is not None:
            depth_map = None
            if depth is not None:
                t = time.perf_counter()
                depth_map = await self.decoding.run(lambda: read_depth(depth, cam), deadline, gone)
                timings["decode"] = ms(time.perf_counter() - t)
            space = Space(cam, depth_map)
        return await self.answer(
            observation, chosen, req.top_k, deadline, start, timings, gone, space
        )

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
        self,
        data: bytes,
        deadline: float | None = None,
        gone: Gone | None = None,
        camera: CameraIn | None = None,
        depth: bytes | npt.NDArray[Any] | None = None,
    ) -> tuple[imaging.Decoded, Space | None, float]:
        """The frame, checked against the image limits and decoded on the decode line, with its
        camera checked against its size and its depth read (``camera``, ``depth``: 422s), and
        the seconds that took; not decoded when the client has gone by its turn (``gone``)."""
        s = self.settings

        def job() -> tuple[imaging.Decoded, Space | None, float]:
            t = time.perf_counter()
            decoded = imaging.decode(data, max_pixels=s.max_image_pixels, max_side=s.max_image_side)
            space = None
            if camera is not None:
                cam = camera_of(camera, decoded.width, decoded.height)
                space = Space(cam, None if depth is None else read_depth(depth, cam))
            return decoded, space, time.perf_counter() - t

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
        if req.depth is not None and req.camera is None:
            raise _camera_required()
        settings = self.settings
        objects = None
        if req.objects is not None and req.camera is None:  # checked before the decode
            objects = objects_from_request(req.objects, settings)
        cached = req.scene is not None or req.detections is not None
        decoded, space, decode_s = await self.decode(
            req.data, deadline, gone, req.camera, req.depth
        )
        if req.objects is not None and space is not None:  # with positions the camera places
            objects = objects_from_request(req.objects, settings, space.camera)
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
            [Hand(h.landmarks, h.handedness, h.shape) for h in found[: settings.max_hands]],
            settings,
            detected=True,
        )
        result = await self.answer(
            observation, chosen, req.top_k, deadline, start, timings, gone, space
        )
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
        space: Space | None = None,
    ) -> dict[str, Any]:
        """The answer to a checked observation: MM-ITF's ranking, and with ``space`` its 3D
        part, made on the decode line (:func:`app.depth.space.locate`)."""
        t = time.perf_counter()
        scores, inference = await self.predictor.score(chosen.name, observation, deadline, gone)
        timings["inference"] = ms(inference)
        timings["queue"] = ms(max(0.0, time.perf_counter() - t - inference))
        answer = response(observation, chosen, scores, top_k, start, timings)
        if space is not None:
            t = time.perf_counter()
            shapes = [h.shape for h in observation.hands]
            given = [o.position for o in observation.objects]
            await self.decoding.run(
                lambda: locate(answer, space.camera, space.depth, shapes, given), deadline, gone
            )
            timings["space"] = ms(time.perf_counter() - t)
            timings["total"] = ms(time.perf_counter() - start)
        # the deadline's promise is "served within it, or a 504": an event loop that lags under
        # overload may make the answer after its scores came in time
        if time.monotonic() > deadline:
            raise DeadlineExceeded("the request's deadline passed while its answer was made")
        return answer


def _camera_required() -> InvalidInput:
    return InvalidInput(
        "a depth frame needs the camera it is aligned with: send camera (fx, fy, cx, cy)",
        code="camera_required",
    )
