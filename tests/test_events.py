"""Stream events (``app/events.py``) on synthetic sequences with known answers: steady pointing,
a switch between two objects, flicker near the threshold, a hand that drops out, 10 and 30
frames a second; and the config message that sets them, over a real stream."""

from __future__ import annotations

import json
from typing import Any

import pytest

from app.errors import InvalidInput
from app.events import EventSettings, EventTracker
from app.settings import Settings
from app.streams.messages import Config, parse_text

from .helpers import body

LABELS = ("mug", "cube", "ball")


def hand(probs: list[float], none: float | None = None, *, wrist: tuple[float, float] = (300, 300),
         handedness: str = "Right") -> dict[str, Any]:  # fmt: skip
    """A response's hand: these probabilities for objects 0, 1, 2 (the rest not pointing)."""
    rest = 1.0 - sum(probs) if none is None else none
    return {
        "handedness": handedness,
        "landmarks": [list(wrist)] + [[wrist[0] + k, wrist[1] - k] for k in range(1, 21)],
        "ranking": [
            {"index": i, "label": LABELS[i], "probability": p} for i, p in enumerate(probs)
        ],
        "no_object_probability": rest,
    }


def run(frames: list[tuple[float, list[dict[str, Any]]]],
        settings: EventSettings | None = None) -> list[tuple[float, dict[str, Any]]]:  # fmt: skip
    """Feed (time in s, hands) frames; the events with the time they came."""
    tracker = EventTracker(settings)
    out = []
    for t, hands in frames:
        out += [(t, e) for e in tracker.update(t, 640, 480, hands)]
    return out


def steady(fps: float, seconds: float, probs: list[float], start: float = 0.0):  # type: ignore[no-untyped-def]
    n = round(seconds * fps)
    return [(start + k / fps, [hand(probs)]) for k in range(n)]


def kinds(events: list[tuple[float, dict[str, Any]]]) -> list[tuple[str, int, str | None]]:
    return [(e["event"], e["object"]["index"], e.get("reason")) for _, e in events]


def test_steady_pointing_is_selected_once_after_the_hold() -> None:
    events = run(steady(30, 2.0, [0.05, 0.85, 0.05]))
    assert kinds(events) == [("selected", 1, None)]
    t, e = events[0]
    assert 0.3 <= t <= 0.3 + 2 / 30  # the hold (300 ms), and at most two frames
    assert e["object"]["label"] == "cube" and e["track"] == 0 and e["handedness"] == "Right"
    assert e["held_ms"] >= 300 and e["probability"] == pytest.approx(0.85)


@pytest.mark.parametrize("fps", [10, 30])
def test_the_hold_is_a_time_not_a_frame_count(fps: int) -> None:
    """At 10 and 30 frames a second the same pointing is selected at the same time, to within
    a frame; after a switch the smoothed change takes the same time too."""
    frames = steady(fps, 1.5, [0.9, 0.05, 0.0]) + steady(fps, 1.5, [0.02, 0.9, 0.0], start=1.5)
    events = run(frames)
    assert kinds(events) == [("selected", 0, None), ("released", 0, "another_object"),
                             ("selected", 1, None)]  # fmt: skip
    times = [t for t, _ in events]
    assert 0.3 <= times[0] <= 0.3 + 1 / fps + 1e-9
    # object 0's average falls below 0.4 within ln(0.9 / 0.4) time constants of the switch
    assert 1.5 <= times[1] <= 1.5 + 0.15 * 1.0 + 1 / fps
    assert times[2] - times[1] >= 0.3 - 1 / fps  # object 1 held for its own hold


def test_flicker_near_the_threshold_does_not_toggle() -> None:
    """Probabilities that jump between 0.3 and 0.9 frame by frame (averaging 0.6): smoothed,
    one selection, never released; unsmoothed, each 0.3 (under the release threshold) would
    end the hold, so nothing is ever selected."""
    frames = [(k / 30, [hand([0.9 if k % 2 else 0.3, 0.05, 0.0])]) for k in range(150)]
    assert kinds(run(frames)) == [("selected", 0, None)]
    assert run(frames, EventSettings(smoothing_ms=0)) == []


def test_a_hand_that_drops_out_is_released_and_a_new_one_is_a_new_track() -> None:
    frames = steady(30, 1.0, [0.9, 0.0, 0.0])
    frames += [(1.0 + k / 30, []) for k in range(30)]  # gone for a second
    frames += steady(30, 1.0, [0.9, 0.0, 0.0], start=2.0)
    events = run(frames)
    assert kinds(events) == [("selected", 0, None), ("released", 0, "hand_lost"),
                             ("selected", 0, None)]  # fmt: skip
    last_seen = 29 / 30
    assert last_seen + 0.5 - 1e-9 <= events[1][0] <= last_seen + 0.5 + 2 / 30  # lost_ms after
    assert [e["track"] for _, e in events] == [0, 0, 1]


def test_a_hand_missing_for_less_than_lost_ms_keeps_its_selection() -> None:
    frames = steady(30, 1.0, [0.9, 0.0, 0.0])
    frames += [(1.0 + k / 30, []) for k in range(6)]  # 200 ms without it (MediaPipe lost it)
    frames += steady(30, 1.0, [0.9, 0.0, 0.0], start=1.2)
    assert kinds(run(frames)) == [("selected", 0, None)]


def test_stopping_pointing_releases_as_not_pointing() -> None:
    frames = steady(30, 1.0, [0.9, 0.0, 0.0]) + steady(30, 1.0, [0.02, 0.02, 0.0], start=1.0)
    assert kinds(run(frames)) == [("selected", 0, None), ("released", 0, "not_pointing")]


def test_two_hands_are_tracked_apart_by_handedness_and_place() -> None:
    frames = [(k / 30, [hand([0.9, 0.0, 0.0], wrist=(100, 300), handedness="Left"),
                        hand([0.0, 0.0, 0.9], wrist=(500, 300), handedness="Right")])
              for k in range(30)]  # fmt: skip
    frames += [(1 + k / 30, list(reversed(frames[0][1]))) for k in range(30)]  # order swapped
    events = run(frames)
    assert sorted((e["track"], e["handedness"], e["object"]["index"]) for _, e in events) == [
        (0, "Left", 0), (1, "Right", 2)]  # fmt: skip


def test_new_objects_reset_the_averages() -> None:
    tracker = EventTracker()
    for t, hands in steady(30, 1.0, [0.9, 0.0, 0.0]):
        tracker.update(t, 640, 480, hands)
    released = tracker.reset_objects()
    assert [(e["event"], e["reason"]) for e in released] == [("released", "another_object")]
    assert tracker.tracks[0].probabilities == {} and tracker.tracks[0].selected is None


def test_the_config_message_sets_the_event_settings() -> None:
    settings, served = Settings(), {"mmitf3": None}
    given = {"hold_ms": 100, "select_threshold": 0.7, "release_threshold": 0.5, "smoothing_ms": 50}
    message = parse_text(json.dumps({"type": "config", **given}), settings, served)
    assert isinstance(message, Config)
    assert message.events == EventSettings(smoothing_ms=50, select_threshold=0.7,
                                           release_threshold=0.5, hold_ms=100)  # fmt: skip
    for bad in ({"release_threshold": 0.7}, {"hold_ms": -1}, {"hold_ms": "1"}, {"lost_ms": 1e12},
                {"smoothing_ms": True}, {"match_distance": 0}, {"hold_ms": 1e999}):  # fmt: skip
        with pytest.raises(InvalidInput) as err:
            parse_text(json.dumps({"type": "config", **bad}).replace("Infinity", "1e999"), settings,
                  served)  # fmt: skip
        assert err.value.code == "bad_message"


def test_a_stream_sends_selected_in_its_predictions(client) -> None:  # type: ignore[no-untyped-def]
    """Over the websocket: steady keypoints with a short hold; the prediction that carries the
    selection names the object the hand points at."""
    import time

    with client.websocket_connect("/stream") as ws:
        ws.send_text(json.dumps({"type": "config", "hold_ms": 100, "smoothing_ms": 30}))
        selected = None
        for _ in range(40):
            ws.send_text(json.dumps(body(top_k=1)))
            m = ws.receive_json()
            assert m["type"] == "prediction" and len(m["hands"][0]["ranking"]) == 1
            assert m["hands"][0]["track"] == 0
            if m["events"]:
                selected = m["events"][0]
                break
            time.sleep(1 / 30)
        assert selected is not None and selected["event"] == "selected"
        assert selected["object"]["label"] == m["hands"][0]["target"]["label"]


def test_a_stream_keeps_at_most_max_tracks() -> None:
    """Hands that match no track (each a new one) cannot grow a stream's tracks without
    bound, however long lost_ms is."""
    from app.events import MAX_TRACKS

    tracker = EventTracker(EventSettings(lost_ms=60_000))
    for k in range(100):  # a handedness of its own: no track matches it
        tracker.update(k / 30, 640, 480, [hand([0.9, 0.0, 0.0], handedness=f"hand-{k}")])
    assert len(tracker.tracks) == MAX_TRACKS
    assert {t.id for t in tracker.tracks} == set(range(100 - MAX_TRACKS, 100))
