"""The observation model: a frame's objects and hands, checked, and the answer built from a model's
scores (the ranked objects, the target, ``POST /predict``'s response).

Owns the request-side checks that need the limits (too many hands or objects, landmark shapes,
coordinates outside the image: 422s) and nothing that runs a model."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from pydantic import TypeAdapter, ValidationError

from app.depth.space import object_pixel
from app.errors import InvalidInput, _describe
from app.features import NUM_LANDMARKS, FeatureError, check_coordinates
from app.schemas.requests import CameraIn, HandIn, ObjectIn, PredictRequest
from app.settings import Settings

if TYPE_CHECKING:
    from app.depth.space import Camera
    from app.inference.engine import LoadedModel

FloatArray = npt.NDArray[np.float64]
MAX_SHAPE_M = 0.5  # a hand's world landmarks lie within this of its centre


@dataclass(frozen=True)
class ObservedObject:
    """An object of the frame as the response reports it."""

    index: int
    label: str | None
    centroid: tuple[float, float]
    box: tuple[float, float, float, float] | None
    score: float | None  # a detector's confidence; None for the client's objects
    source: str  # "client" or "detector"
    position: tuple[float, float, float] | None = None  # the client's, the answer's frame

    def as_json(self) -> dict[str, Any]:
        return {"index": self.index, "label": self.label, "centroid": self.centroid,
                "box": self.box, "score": self.score, "source": self.source}  # fmt: skip


@dataclass(frozen=True)
class Hand:
    """A hand to score: its landmarks (pixels) and handedness (the person's own hand)."""

    landmarks: FloatArray  # (21, 2)
    handedness: str | None
    shape: FloatArray | None = None  # the metric shape (21, 3), MediaPipe's world landmarks


@dataclass(frozen=True)
class Observation:
    """What a frame holds, checked and ready for the model."""

    width: int
    height: int
    objects: list[ObservedObject]
    centroids: FloatArray  # (N, 2)
    hands: list[Hand]


_OBJECTS = TypeAdapter(list[ObjectIn])
_CAMERA = TypeAdapter(CameraIn)


def keypoints_request(doc: Any) -> PredictRequest:
    """A keypoints request (``POST /predict``'s JSON body, however it came: a request's, a
    stream's message, the keypoints model's tensors), checked: a 422 naming what is wrong."""
    try:
        return PredictRequest.model_validate(doc)
    except ValidationError as exc:
        raise InvalidInput(_describe(exc.errors())) from exc


def objects_in(doc: Any) -> list[ObjectIn]:
    """A request's objects (the JSON list of ``{label, centroid | box}``), checked: a 422."""
    try:
        return _OBJECTS.validate_python(doc)
    except ValidationError as exc:
        raise InvalidInput(f"objects: {_describe(exc.errors())}") from exc


def camera_in(doc: Any) -> CameraIn:
    """A request's camera (``POST /predict``'s multipart ``camera``, a stream's config, the
    image model's ``camera`` tensor), checked: a 422 (``invalid_camera``)."""
    try:
        return _CAMERA.validate_python(doc)
    except ValidationError as exc:
        raise InvalidInput(f"camera: {_describe(exc.errors())}", code="invalid_camera") from exc


def objects_from_request(
    objects: Sequence[ObjectIn], settings: Settings, camera: Camera | None = None
) -> list[ObservedObject]:
    """The client's objects as observed (an object given by its 3D position alone is where
    ``camera`` projects it; without a camera, a 422)."""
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
        elif o.centroid is not None:
            centroid = o.centroid
        elif camera is None:
            raise InvalidInput(
                f"object {i} has a position and no pixels: send the camera (fx, fy, cx, cy) "
                "to project it, or its centroid or box",
                code="camera_required",
            )
        else:
            assert o.position is not None  # the schema's check: one of the three
            centroid = object_pixel(o.position, camera, i)
        out.append(ObservedObject(i, o.label, centroid, o.box, None, "client", o.position))
    return out


def hands_from_request(hands: Sequence[HandIn]) -> list[Hand]:
    """A keypoints request's hands, unchecked (:func:`build_observation` checks them)."""
    return [
        Hand(np.asarray(h.landmarks, dtype=np.float64), h.handedness,
             None if h.world_landmarks is None else np.asarray(h.world_landmarks, np.float64))
        for h in hands
    ]  # fmt: skip


def keypoints_observation(
    req: PredictRequest, settings: Settings, camera: Camera | None = None
) -> Observation:
    """A client's keypoints request as observed: its objects (placed by ``camera`` where they
    come as positions) and hands, checked (422 on anything unusable)."""
    objects = objects_from_request(req.objects, settings, camera)
    hands = hands_from_request(req.hands)
    return build_observation(req.image.width, req.image.height, objects, hands, settings)


def build_observation(
    width: int,
    height: int,
    objects: list[ObservedObject],
    hands: Sequence[Hand],
    settings: Settings,
    *,
    detected: bool = False,
) -> Observation:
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
    for i, hand in enumerate(hands):
        lm = np.asarray(hand.landmarks, dtype=np.float64)
        if lm.shape != (NUM_LANDMARKS, 2):
            raise InvalidInput(
                f"hand {i} has {len(lm)} landmarks; MediaPipe's 21 (x, y) points are expected",
                code="invalid_landmarks",
            )
        shape = None if hand.shape is None else np.asarray(hand.shape, dtype=np.float64)
        if shape is not None and shape.shape != (NUM_LANDMARKS, 3):
            raise InvalidInput(
                f"hand {i} has {len(shape)} world_landmarks; MediaPipe's 21 (x, y, z) points "
                "in metres are expected",
                code="invalid_landmarks",
            )
        if shape is not None and np.abs(shape).max() > MAX_SHAPE_M:
            raise InvalidInput(
                f"hand {i}'s world_landmarks lie over {MAX_SHAPE_M:g} m from the hand's centre: "
                "they are MediaPipe's, in metres",
                code="invalid_landmarks",
            )
        checked.append(Hand(lm, hand.handedness, shape))
    try:
        check_coordinates(
            [] if detected else [h.landmarks for h in checked],
            centroids,
            (width, height),
            settings.coordinate_margin,
        )
    except FeatureError as exc:
        raise InvalidInput(str(exc), code="invalid_coordinates") from exc
    return Observation(width, height, objects, centroids, checked)


@dataclass(frozen=True)
class HandScores:
    """One hand's answer from a model: per token (its objects, then the non-object token) the
    model's score and the calibrated probability (``app/inference/calibration.py``; they sum to
    1)."""

    scores: FloatArray  # (N + 1,)
    probabilities: FloatArray  # (N + 1,)


def rank(
    observation: Observation, scored: Sequence[HandScores], top_k: int | None
) -> list[dict[str, Any]]:
    """The response's hands: objects ranked by score, the top token as the answer."""
    n = len(observation.objects)
    objects = observation.objects
    out = []
    for i, (hand, s) in enumerate(zip(observation.hands, scored, strict=True)):
        values = s.scores.tolist()
        probs = s.probabilities.tolist()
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


def ms(seconds: float) -> float:
    return round(seconds * 1000.0, 3)


def new_timings(**given: float) -> dict[str, float]:
    """The response's ``timings_ms``, in milliseconds."""
    return {"decode": 0.0, "hands": 0.0, "objects": 0.0, "queue": 0.0, "inference": 0.0,
            "space": 0.0, "total": 0.0, **given}  # fmt: skip


def response(
    observation: Observation,
    chosen: LoadedModel,
    scores: Sequence[HandScores],
    top_k: int | None,
    start: float,
    timings: dict[str, float],
) -> dict[str, Any]:
    """The ``POST /predict`` response for a scored observation."""
    timings["total"] = ms(time.perf_counter() - start)
    return {
        "image": {"width": observation.width, "height": observation.height},
        "objects": [o.as_json() for o in observation.objects],
        "hands": rank(observation, scores, top_k),
        "model": {"name": chosen.name, "version": chosen.version},
        "timings_ms": timings,
    }
