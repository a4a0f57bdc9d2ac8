"""Stream events a controller can act on: each hand tracked across a stream's frames, its target
probabilities smoothed over time, and ``selected`` / ``released`` when a choice is stable.

Per stream (``WS /stream``), every answered frame goes through :class:`EventTracker`:

1. **Tracking.** Each hand of the frame is matched to a track of the same handedness whose
   wrist was nearest, within ``match_distance`` (a share of the image's diagonal), nearest pairs
   first; an unmatched hand starts a track (ids ``0, 1, ...`` per stream). A track that has no
   hand for ``lost_ms`` ends.
2. **Smoothing.** A track keeps an exponential moving average of its probabilities (each
   object's by its index, and "not pointing"), with a *time constant*, not a frame count:
   a frame ``dt`` after the last moves the average by ``1 - exp(-dt / smoothing_ms)``, so 10 and
   30 frames a second, or dropped frames, smooth alike. A frame without the hand decays nothing:
   the track just waits.
3. **Selection, with hysteresis.** A track's candidate is its smoothed best object when that
   object's smoothed probability is at least ``select_threshold`` (and it stays the candidate
   while it is the best and at least ``release_threshold``); once the same candidate has held
   for ``hold_ms``, ``selected`` is emitted. A selected object is ``released`` when its
   smoothed probability falls below ``release_threshold`` (lower than ``select_threshold``, so
   noise near the threshold does not toggle) or the hand is lost; another object that then
   qualifies is selected after its own hold.

Each prediction a stream sends carries the frame's ``events`` (usually none), each
``{"type": "event", "event": "selected" | "released", "track": id, "handedness",
"object": {"index", "label"}, "probability", "held_ms"}`` (for ``selected``) or ``"reason":
"not_pointing" | "another_object" | "hand_lost"`` (for ``released``). The objects are keyed
by their index in the stream's scene: a new ``objects`` message resets every track's average.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

NONE = -1  # the "not pointing" token's key
MAX_MS = 60_000.0  # the longest smoothing, hold or lost time a stream may ask for
MAX_TRACKS = 16  # tracks a stream keeps at once: a new one beyond ends the longest unseen


@dataclass(frozen=True)
class EventSettings:
    """A stream's event settings (its ``config`` message may set each)."""

    smoothing_ms: float = 150.0
    select_threshold: float = 0.6
    release_threshold: float = 0.4
    hold_ms: float = 300.0
    lost_ms: float = 500.0
    match_distance: float = 0.2

    def check(self) -> str | None:
        """Why these settings cannot work, if they cannot."""
        if not 0 < self.release_threshold < self.select_threshold <= 1:
            return "release_threshold must be above 0 and below select_threshold, at most 1"
        if not all(0 <= v <= MAX_MS for v in (self.smoothing_ms, self.hold_ms, self.lost_ms)):
            return f"smoothing_ms, hold_ms and lost_ms must be from 0 to {MAX_MS:g}"
        if not 0 < self.match_distance <= 1:
            return "match_distance must be above 0 and at most 1 (a share of the diagonal)"
        return None


@dataclass
class HandState:
    """A hand followed across a stream's frames (its id is the events' ``track``): its smoothed
    probabilities, its candidate and what it has selected."""

    id: int
    handedness: str | None
    wrist: tuple[float, float]
    seen: float  # seconds (the stream's clock) of its last frame
    probabilities: dict[int, float] = field(default_factory=dict)
    labels: dict[int, str] = field(default_factory=dict)
    candidate: int | None = None
    candidate_since: float = 0.0
    selected: int | None = None


class EventTracker:
    """A stream's hands over time, and the events they give (the module's doc)."""

    def __init__(self, settings: EventSettings | None = None) -> None:
        self.settings = settings or EventSettings()
        self.tracks: list[HandState] = []
        self._next_id = 0

    def reset_objects(self) -> list[dict[str, Any]]:
        """The scene's objects changed: every average starts again (a selection is released)."""
        events = []
        for t in self.tracks:
            if t.selected is not None:
                events.append(_released(t, "another_object"))
            t.probabilities, t.candidate, t.selected = {}, None, None
        return events

    def update(
        self, now_s: float, width: int, height: int, hands: list[dict[str, Any]]
    ) -> list[dict[str, Any]]:
        """One answered frame at ``now_s`` (seconds, any monotonic clock): its hands as the
        response gives them (each with ``handedness``, ``landmarks``, ``ranking`` of every
        object with ``probability``, ``no_object_probability``). Sets each hand's ``track``
        and returns the events, in order."""
        s = self.settings
        diagonal = math.hypot(width, height) or 1.0
        events: list[dict[str, Any]] = []
        matched = self._match(hands, diagonal)
        for hand, track in zip(hands, matched, strict=True):
            if track is None:
                track = HandState(self._next_id, hand.get("handedness"), _wrist(hand), now_s)
                self._next_id += 1
                if len(self.tracks) >= MAX_TRACKS:
                    oldest = min(self.tracks, key=lambda t: t.seen)
                    if oldest.selected is not None:
                        events.append(_released(oldest, "hand_lost"))
                    self.tracks.remove(oldest)
                self.tracks.append(track)
                dt = math.inf  # the first frame sets the average
            else:
                dt = max(0.0, now_s - track.seen)
            track.wrist, track.seen = _wrist(hand), now_s
            hand["track"] = track.id
            self._smooth(track, hand, dt)
            events += self._select(track, now_s)
        for track in list(self.tracks):  # the ones without a hand for too long end
            if now_s - track.seen > s.lost_ms / 1000.0:
                if track.selected is not None:
                    events.append(_released(track, "hand_lost"))
                self.tracks.remove(track)
        return events

    def _match(self, hands: list[dict[str, Any]], diagonal: float) -> list[HandState | None]:
        limit = self.settings.match_distance * diagonal
        pairs = sorted(
            (math.dist(_wrist(h), t.wrist), i, j)
            for i, h in enumerate(hands)
            for j, t in enumerate(self.tracks)
            if t.handedness == h.get("handedness")
        )
        out: list[HandState | None] = [None] * len(hands)
        used: set[int] = set()
        for d, i, j in pairs:
            if d <= limit and out[i] is None and j not in used:
                out[i] = self.tracks[j]
                used.add(j)
        return out

    def _smooth(self, track: HandState, hand: dict[str, Any], dt: float) -> None:
        tau = self.settings.smoothing_ms / 1000.0
        a = 1.0 if tau <= 0 or math.isinf(dt) else 1.0 - math.exp(-dt / tau)
        now = {int(o["index"]): float(o["probability"]) for o in hand["ranking"]}
        now[NONE] = float(hand["no_object_probability"])
        track.labels.update({int(o["index"]): str(o["label"]) for o in hand["ranking"]})
        p = track.probabilities
        for k in set(p) | set(now):
            p[k] = p.get(k, now.get(k, 0.0)) + a * (now.get(k, 0.0) - p.get(k, now.get(k, 0.0)))

    def _select(self, track: HandState, now_s: float) -> list[dict[str, Any]]:
        s = self.settings
        p = track.probabilities
        events = []
        if track.selected is not None and p.get(track.selected, 0.0) < s.release_threshold:
            best_other = max((k for k in p if k != track.selected), key=p.__getitem__, default=NONE)
            events.append(_released(track, "not_pointing" if best_other == NONE
                                    else "another_object"))  # fmt: skip
            track.selected = None
        best = max(p, key=p.__getitem__) if p else NONE
        # the candidate qualifies at select_threshold and stays one down to release_threshold
        # (hysteresis here too: an average that wavers about the threshold keeps its hold)
        keep = s.release_threshold if best == track.candidate else s.select_threshold
        candidate = best if best != NONE and p[best] >= keep else None
        if candidate != track.candidate:
            track.candidate, track.candidate_since = candidate, now_s
        held_s = now_s - track.candidate_since
        if (
            candidate is not None
            and candidate != track.selected
            and track.selected is None
            and held_s >= s.hold_ms / 1000.0
        ):
            track.selected = candidate
            events.append({
                "type": "event", "event": "selected", "track": track.id,
                "handedness": track.handedness,
                "object": {"index": candidate, "label": track.labels.get(candidate)},
                "probability": round(p[candidate], 4), "held_ms": round(held_s * 1000.0, 1),
            })  # fmt: skip
        return events


def _wrist(hand: dict[str, Any]) -> tuple[float, float]:
    x, y = hand["landmarks"][0]
    return float(x), float(y)


def _released(track: HandState, reason: str) -> dict[str, Any]:
    k = track.selected
    assert k is not None
    return {"type": "event", "event": "released", "track": track.id,
            "handedness": track.handedness, "object": {"index": k, "label": track.labels.get(k)},
            "probability": round(track.probabilities.get(k, 0.0), 4), "reason": reason}  # fmt: skip
