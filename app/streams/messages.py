"""What a stream's client may say besides its frames, checked the same on every transport: the
stream's ``objects`` and its ``config`` (model, top_k, max_hands, the camera for answers in
metres, and the event settings, ``app/events.py``). The websocket sends them as JSON text
messages (:func:`parse_text`, which also reads a keypoints request's JSON far enough to know it
is one); a gRPC stream as a request's parameters (``app/grpc/stream.py``). Anything else, or a
key a message does not take, is an :class:`InvalidInput` with code ``bad_message``
(``unknown_model`` for a model not served, ``invalid_camera`` for a camera that cannot be)."""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import orjson

from app.errors import InvalidInput
from app.events import EventSettings
from app.observation import camera_in, objects_from_request, objects_in
from app.schemas.requests import CameraIn, ObjectIn
from app.settings import Settings

EVENT_KEYS = frozenset(f.name for f in fields(EventSettings))
CONFIG_KEYS = frozenset({"model", "top_k", "max_hands", "camera", *EVENT_KEYS})
KEYS = {"objects": frozenset({"type", "objects"}), "config": CONFIG_KEYS | {"type"}}


@dataclass(frozen=True)
class Config:
    """A stream's settings; a config message sets all of them (one left out: its default)."""

    model: str | None = None  # the model of frames that name none
    top_k: int | None = None
    max_hands: int | None = None  # hands tracked, 1 to MMITF_MAX_HANDS; None: that
    events: EventSettings = field(default_factory=EventSettings)
    camera: CameraIn | None = None  # the stream's camera, for answers in metres


def bad(message: str) -> InvalidInput:
    return InvalidInput(message, code="bad_message")


def _integer(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def parse_text(
    text: str, settings: Settings, served: Collection[str]
) -> list[ObjectIn] | Config | dict[str, Any]:
    """A websocket's text message: the objects, the config, or a keypoints request (its JSON
    object, validated once the frame is admitted: :func:`keypoints`)."""
    try:
        payload = orjson.loads(text)
    except orjson.JSONDecodeError as exc:
        raise bad(f"the message is not valid JSON: {exc}") from exc
    if not isinstance(payload, dict):
        raise bad("a text message must be a JSON object")
    kind = payload.get("type")
    # as a request's body does, refuse what would be ignored (a misspelt key)
    if isinstance(kind, str) and kind in KEYS:
        unknown = sorted(set(payload) - KEYS[kind])
        if unknown:
            raise bad(
                f"the {kind} message has no {', '.join(map(repr, unknown))}; it takes "
                f"{', '.join(sorted(KEYS[kind] - {'type'}))}"
            )
    if kind == "objects":
        return objects(payload.get("objects"), settings)
    if kind == "config":
        return config(payload, settings, served)
    if kind in (None, "predict"):
        return {k: v for k, v in payload.items() if k != "type"}
    raise bad(
        f"unknown message type {kind!r}: send frames as binary, or JSON of type "
        "'objects', 'config' or a keypoints request"
    )


def objects(value: Any, settings: Settings) -> list[ObjectIn]:
    """The stream's objects (the JSON list of ``POST /predict``'s ``objects``), checked now
    against the limits."""
    found = objects_in(value)
    objects_from_request(found, settings)
    return found


def config(payload: Mapping[str, Any], settings: Settings, served: Collection[str]) -> Config:
    """The config the keys of ``payload`` give (unknown keys are the caller's to refuse)."""
    model, top_k, max_hands = payload.get("model"), payload.get("top_k"), payload.get("max_hands")
    if model is not None and (not isinstance(model, str) or model not in served):
        raise InvalidInput(f"no model {model!r}; served: {', '.join(served)}", code="unknown_model")
    if top_k is not None and (not _integer(top_k) or top_k < 1):
        raise bad("top_k must be an integer of at least 1")
    limit = settings.max_hands
    if max_hands is not None and (not _integer(max_hands) or not 1 <= max_hands <= limit):
        raise bad(f"max_hands must be an integer from 1 to {limit} (MMITF_MAX_HANDS)")
    given = {k: payload[k] for k in EVENT_KEYS if payload.get(k) is not None}
    for k, v in given.items():
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise bad(f"{k} must be a finite number")
    events = EventSettings(**{k: float(v) for k, v in given.items()})
    if (why := events.check()) is not None:
        raise bad(why)
    camera = payload.get("camera")
    if isinstance(camera, str | bytes):  # a gRPC parameter: the JSON object as a string
        try:
            camera = orjson.loads(camera)
        except orjson.JSONDecodeError as exc:
            raise InvalidInput(f"camera is not valid JSON: {exc}", code="invalid_camera") from exc
    return Config(model, top_k, max_hands, events, None if camera is None else camera_in(camera))
