"""WS /stream's text messages, parsed and checked (``app/http/stream.py`` acts on them):
``objects``, ``config`` (with the stream's event settings, ``app/events.py``), or a keypoints
request. Anything else, or a key a message does not take, is an :class:`InvalidInput` with code
``bad_message`` (``unknown_model`` for a model not served)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import orjson
from pydantic import TypeAdapter, ValidationError

from app.errors import InvalidInput, _describe
from app.events import EventSettings
from app.scene import objects_from_request
from app.schemas import ObjectIn, PredictRequest
from app.settings import Settings

_OBJECTS = TypeAdapter(list[ObjectIn])
EVENT_KEYS = {f.name for f in fields(EventSettings)}
KEYS = {
    "objects": {"type", "objects"},
    "config": {"type", "model", "top_k", "max_hands", *EVENT_KEYS},
}


@dataclass(frozen=True)
class Config:
    model: str | None
    top_k: int | None
    max_hands: int | None
    events: EventSettings


def _bad(message: str) -> InvalidInput:
    return InvalidInput(message, code="bad_message")


def _integer(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def parse(text: str, settings: Settings, served: Any) -> list[ObjectIn] | Config | PredictRequest:
    """A text message: the objects, the config, or a keypoints request."""
    try:
        payload = orjson.loads(text)
    except orjson.JSONDecodeError as exc:
        raise _bad(f"the message is not valid JSON: {exc}") from exc
    if not isinstance(payload, dict):
        raise _bad("a text message must be a JSON object")
    kind = payload.get("type")
    # as a request's body does, refuse what would be ignored (a misspelt key)
    if isinstance(kind, str) and kind in KEYS:
        unknown = sorted(set(payload) - KEYS[kind])
        if unknown:
            raise _bad(
                f"the {kind} message has no {', '.join(map(repr, unknown))}; it takes "
                f"{', '.join(sorted(KEYS[kind] - {'type'}))}"
            )
    if kind == "objects":
        try:
            objects = _OBJECTS.validate_python(payload.get("objects"))
        except ValidationError as exc:
            raise _bad(f"objects: {_describe(exc.errors())}") from exc
        objects_from_request(objects, settings)  # the limits, checked now
        return objects
    if kind == "config":
        return _config(payload, settings, served)
    if kind in (None, "predict"):
        try:
            return PredictRequest.model_validate({k: v for k, v in payload.items() if k != "type"})
        except ValidationError as exc:
            raise _bad(_describe(exc.errors())) from exc
    raise _bad(
        f"unknown message type {kind!r}: send frames as binary, or JSON of type "
        "'objects', 'config' or a keypoints request"
    )


def _config(payload: dict[str, Any], settings: Settings, served: Any) -> Config:
    model, top_k, max_hands = payload.get("model"), payload.get("top_k"), payload.get("max_hands")
    if model is not None and (not isinstance(model, str) or model not in served):
        raise InvalidInput(f"no model {model!r}; served: {', '.join(served)}", code="unknown_model")
    if top_k is not None and (not _integer(top_k) or top_k < 1):
        raise _bad("top_k must be an integer of at least 1")
    limit = settings.max_hands
    if max_hands is not None and (not _integer(max_hands) or not 1 <= max_hands <= limit):
        raise _bad(f"max_hands must be an integer from 1 to {limit} (MMITF_MAX_HANDS)")
    given = {k: payload[k] for k in EVENT_KEYS if payload.get(k) is not None}
    for k, v in given.items():
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise _bad(f"{k} must be a finite number")
    events = EventSettings(**{k: float(v) for k, v in given.items()})
    if (why := events.check()) is not None:
        raise _bad(why)
    return Config(model, top_k, max_hands, events)
