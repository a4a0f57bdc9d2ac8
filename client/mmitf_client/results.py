"""Typed answers: what ``POST /predict`` and a stream's predictions hold (``docs/api.md``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from mmitf_client.space import HandSpace


@dataclass(frozen=True)
class RankedObject:
    index: int
    label: str
    score: float
    probability: float  # calibrated; with the hand's no_object_probability they sum to 1
    centroid: tuple[float, float]
    angle_deg: float | None = None  # with a camera: between the hand's ray and the object

    @classmethod
    def of(cls, d: dict[str, Any]) -> RankedObject:
        x, y = d["centroid"]
        angle = d.get("angle_deg")
        return cls(
            int(d["index"]),
            str(d["label"]),
            float(d["score"]),
            float(d["probability"]),
            (float(x), float(y)),
            None if angle is None else float(angle),
        )


@dataclass(frozen=True)
class Hand:
    index: int
    handedness: str | None
    landmarks: list[tuple[float, float]]
    pointing: bool
    target: RankedObject | None  # the answer: None when the hand does not point
    no_object_probability: float
    ranking: list[RankedObject]
    track: int | None = None  # on streams: the hand's track across frames
    space: HandSpace | None = None  # with a camera: the hand in metres

    @classmethod
    def of(cls, d: dict[str, Any]) -> Hand:
        return cls(
            index=int(d["index"]),
            handedness=d.get("handedness"),
            landmarks=[(float(x), float(y)) for x, y in d["landmarks"]],
            pointing=bool(d["pointing"]),
            target=RankedObject.of(d["target"]) if d.get("target") else None,
            no_object_probability=float(d["no_object_probability"]),
            ranking=[RankedObject.of(o) for o in d["ranking"]],
            track=d.get("track"),
            space=HandSpace.of(d["space"]) if d.get("space") else None,
        )


@dataclass(frozen=True)
class Event:
    """A stream's ``selected`` or ``released`` (``docs/api.md``, "Stream events")."""

    event: str  # "selected" | "released"
    track: int
    handedness: str | None
    object_index: int
    object_label: str | None
    probability: float
    held_ms: float | None = None  # selected
    reason: str | None = None  # released: not_pointing | another_object | hand_lost

    @classmethod
    def of(cls, d: dict[str, Any]) -> Event:
        return cls(
            str(d["event"]),
            int(d["track"]),
            d.get("handedness"),
            int(d["object"]["index"]),
            d["object"].get("label"),
            float(d["probability"]),
            d.get("held_ms"),
            d.get("reason"),
        )


@dataclass(frozen=True)
class Prediction:
    width: int
    height: int
    hands: list[Hand]
    model: str
    model_version: str
    timings_ms: dict[str, float]
    objects: list[dict[str, Any]] = field(default_factory=list)
    seq: int | None = None  # on streams: the frame's number
    dropped: int = 0  # on streams: frames skipped since the previous answer
    events: list[Event] = field(default_factory=list)  # on streams
    space: dict[str, Any] | None = None  # with a camera: the 3D answers' frame and the table
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def of(cls, d: dict[str, Any]) -> Prediction:
        return cls(
            width=int(d["image"]["width"]),
            height=int(d["image"]["height"]),
            hands=[Hand.of(h) for h in d["hands"]],
            model=str(d["model"]["name"]),
            model_version=str(d["model"]["version"]),
            timings_ms={k: float(v) for k, v in d["timings_ms"].items()},
            objects=list(d.get("objects", [])),
            seq=d.get("seq"),
            dropped=int(d.get("dropped", 0)),
            events=[Event.of(e) for e in d.get("events", [])],
            space=d.get("space"),
            raw=d,
        )

    @property
    def target(self) -> RankedObject | None:
        """The first pointing hand's target, if any hand points."""
        return next((h.target for h in self.hands if h.target is not None), None)
