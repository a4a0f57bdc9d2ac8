"""WS /stream: frames, the objects message, bad messages, and a flood answered newest-first."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.schemas import PredictResponse
from app.settings import Settings

from .conftest import ROOT, TABLETOP, need
from .test_api import body

WEIGHTS = ROOT / "weights"


@pytest.fixture(scope="module")
def client():  # type: ignore[no-untyped-def]
    with TestClient(create_app(Settings(weights_dir=WEIGHTS))) as c:
        yield c


@pytest.fixture(scope="module")
def cubes():  # type: ignore[no-untyped-def]
    need(TABLETOP)
    notes = json.loads((TABLETOP / "annotations.json").read_text())["frame1.jpg"]
    return [{"label": o["label"], "box": o["box"]} for o in notes["objects"]]


def test_frames_after_an_objects_message(client, cubes) -> None:  # type: ignore[no-untyped-def]
    frame = (TABLETOP / "frame1.jpg").read_bytes()
    with client.websocket_connect("/stream") as ws:
        ws.send_text(json.dumps({"type": "objects", "objects": cubes}))
        for expected_seq in range(3):
            ws.send_bytes(frame)
            msg = ws.receive_json()
            assert msg["type"] == "prediction", msg
            PredictResponse.model_validate({k: v for k, v in msg.items()
                                            if k not in ("type", "seq", "dropped")})  # fmt: skip
            assert msg["seq"] == expected_seq and msg["dropped"] == 0
            assert msg["hands"][0]["target"]["label"] == "red"
            assert msg["objects"][0]["source"] == "client"


def test_keypoint_messages_and_config(client) -> None:  # type: ignore[no-untyped-def]
    with client.websocket_connect("/stream") as ws:
        ws.send_text(json.dumps({"type": "config", "model": "baseline", "top_k": 1}))
        ws.send_text(json.dumps(body()))
        msg = ws.receive_json()
        assert msg["type"] == "prediction" and msg["seq"] == 0
        assert msg["model"]["name"] == "baseline"
        assert msg["hands"][0]["target"]["label"] == "below"


def test_bad_messages_get_errors_and_the_connection_stays_open(client, cubes) -> None:  # type: ignore[no-untyped-def]
    with client.websocket_connect("/stream") as ws:
        for bad in ["{nope", "[1, 2]", json.dumps({"type": "dance"}),
                    json.dumps({"type": "objects", "objects": [{"label": "x"}]}),
                    json.dumps({"type": "config", "model": "gpt"}),
                    json.dumps(body(hands=[{"landmarks": [[1, 2]]}]))]:  # fmt: skip
            ws.send_text(bad)
            msg = ws.receive_json()
            assert msg["type"] == "error" and msg["error"]["code"], msg
        ws.send_bytes(b"not an image")
        msg = ws.receive_json()
        assert msg["type"] == "error" and msg["error"]["code"] == "objects_required"
        ws.send_text(json.dumps({"type": "objects", "objects": cubes}))
        ws.send_bytes(b"not an image")
        msg = ws.receive_json()
        assert msg["type"] == "error" and msg["error"]["code"] == "invalid_image"
        assert msg["seq"] == 2  # the bad keypoints frame was 0, the first binary frame 1
        ws.send_text(json.dumps(body()))  # still serving
        assert ws.receive_json()["type"] == "prediction"


def test_a_flood_is_answered_newest_first_with_drops(client, cubes) -> None:  # type: ignore[no-untyped-def]
    frame = (TABLETOP / "frame1.jpg").read_bytes()
    sent = 25
    with client.websocket_connect("/stream") as ws:
        ws.send_text(json.dumps({"type": "objects", "objects": cubes}))
        for _ in range(sent):
            ws.send_bytes(frame)
        answers = []
        while not answers or answers[-1]["seq"] != sent - 1:
            answers.append(ws.receive_json())
    seqs = [a["seq"] for a in answers]
    assert seqs == sorted(seqs) and seqs[-1] == sent - 1  # the newest frame is always answered
    dropped = sum(a["dropped"] for a in answers)
    assert dropped > 0 and dropped + len(answers) == sent  # every frame answered or counted
    assert len(answers) < sent


def test_the_stream_is_refused_before_the_service_is_ready() -> None:
    app = create_app(Settings(weights_dir=WEIGHTS))
    c = TestClient(app)
    from starlette.websockets import WebSocketDisconnect

    with pytest.raises(WebSocketDisconnect) as info, c.websocket_connect("/stream") as ws:
        ws.receive_json()
    assert info.value.code == 1013


def test_a_stream_takes_an_initialised_detector_and_the_spares_refill_when_it_ends(
    client, cubes
) -> None:  # type: ignore[no-untyped-def]
    import time

    hands = client.app.state.service.hands
    deadline = time.monotonic() + 30
    while len(hands._spares) < 1 and time.monotonic() < deadline:  # refilled after earlier tests
        time.sleep(0.05)
    spare = hands._spares[-1]
    frame = (TABLETOP / "frame1.jpg").read_bytes()
    with client.websocket_connect("/stream") as ws:
        ws.send_text(json.dumps({"type": "objects", "objects": cubes}))
        ws.send_bytes(frame)
        assert ws.receive_json()["hands"][0]["target"]["label"] == "red"
        assert spare not in hands._spares  # this connection took it
        assert not hands._spares  # and none is made while the stream runs
    while not hands._spares and time.monotonic() < deadline:
        time.sleep(0.05)
    assert hands._spares and hands._spares[-1] is not spare  # a new one once it ended


def test_a_stream_that_connects_while_the_spare_is_made_waits_for_it(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """One MediaPipe start-up, not two side by side, when a stream comes right after another."""
    from app.pipeline import HandFinder

    hands = HandFinder(Settings(weights_dir=WEIGHTS))
    made = []
    real = hands.stream_detector

    def counted():  # type: ignore[no-untyped-def]
        made.append(1)
        return real()

    monkeypatch.setattr(hands, "stream_detector", counted)
    try:
        hands.fill_spares()
        first = hands.take_stream_detector()
        hands.release_stream_detector(first)  # the refill starts in the background
        second = hands.take_stream_detector()  # ... and is waited for, not duplicated
        assert second is not first and len(made) == 2 and not hands._spares
        second.close()
    finally:
        hands.close()


def test_config_max_hands_tracks_fewer_hands_and_keeps_the_spare(client) -> None:  # type: ignore[no-untyped-def]
    import time

    need(TABLETOP)
    notes = json.loads((TABLETOP / "annotations.json").read_text())["frame15.jpg"]
    objects = [{"label": o["label"], "box": o["box"]} for o in notes["objects"]]
    frame = (TABLETOP / "frame15.jpg").read_bytes()  # two hands, neither pointing
    hands = client.app.state.service.hands
    deadline = time.monotonic() + 30
    while len(hands._spares) < 1 and time.monotonic() < deadline:  # refilled after earlier tests
        time.sleep(0.05)
    spare = hands._spares[-1]
    with client.websocket_connect("/stream") as ws:
        ws.send_text(json.dumps({"type": "objects", "objects": objects}))
        ws.send_text(json.dumps({"type": "config", "max_hands": 1}))
        ws.send_bytes(frame)
        msg = ws.receive_json()
        assert msg["type"] == "prediction" and len(msg["hands"]) == 1, msg
        assert hands._spares == [spare]  # a detector of its own: the spare tracks up to four
        for bad in (0, 5, "1", True, 1.5):
            ws.send_text(json.dumps({"type": "config", "max_hands": bad}))
            err = ws.receive_json()
            assert err["type"] == "error" and err["error"]["code"] == "bad_message", err
            assert "max_hands" in err["error"]["message"]
        ws.send_bytes(frame)  # a bad config changes nothing
        assert len(ws.receive_json()["hands"]) == 1
        ws.send_text(json.dumps({"type": "config"}))  # back to the default, MMITF_MAX_HANDS
        ws.send_bytes(frame)
        msg = ws.receive_json()
        assert len(msg["hands"]) == 2 and not any(h["pointing"] for h in msg["hands"])
        assert spare not in hands._spares  # now it took the spare
