"""WS /stream (``app/http/stream.py``): frames, keypoints, the objects and config messages, bad
messages, a flood answered newest-first, and the stream's place among ``MMITF_MAX_STREAMS``."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.schemas.answers import PredictResponse
from app.settings import Settings

from .helpers import TABLETOP, WEIGHTS, body, need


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


@pytest.mark.timeout(60)  # a bad message taken silently leaves its receive waiting
def test_bad_messages_get_errors_and_the_connection_stays_open(client, cubes) -> None:  # type: ignore[no-untyped-def]
    with client.websocket_connect("/stream") as ws:
        for bad in ["{nope", "[1, 2]", json.dumps({"type": "dance"}),
                    json.dumps({"type": "objects", "objects": [{"label": "x"}]}),
                    json.dumps({"type": "config", "model": "gpt"}),
                    json.dumps({"type": "config", "model": ["mmitf3"]}),  # was a TypeError
                    json.dumps({"type": "config", "model": 3}),
                    json.dumps({"type": "config", "top_k": True}),
                    json.dumps({"type": "config", "max_hand": 1}),  # misspelt: was ignored
                    json.dumps({"type": ["config"]}),
                    json.dumps({"type": "objects", "objects": cubes, "scene": "t"}),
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
    metrics = client.get("/metrics").text
    assert 'mmitf_stream_errors_total{code="invalid_image"} ' in metrics
    assert 'mmitf_stream_errors_total{code="unknown_model"} ' in metrics


def test_a_message_over_the_body_limit_gets_an_error_and_the_stream_goes_on(client, cubes) -> None:  # type: ignore[no-untyped-def]
    """It was not checked: a frame of any size up to uvicorn's 16 MiB was held and decoded."""
    limit = client.app.state.service.settings.max_body_bytes
    with client.websocket_connect("/stream") as ws:
        ws.send_text(json.dumps({"type": "objects", "objects": cubes}))
        ws.send_bytes(b"\xff\xd8\xff" + b"\0" * limit)
        msg = ws.receive_json()
        assert msg["type"] == "error" and msg["error"]["code"] == "too_large", msg
        assert msg["seq"] == 0 and "MMITF_MAX_BODY_BYTES" in msg["error"]["message"]
        ws.send_text(" " * (limit + 1))
        msg = ws.receive_json()
        assert msg["error"]["code"] == "too_large" and "seq" not in msg
        ws.send_bytes((TABLETOP / "frame1.jpg").read_bytes())
        msg = ws.receive_json()
        assert msg["type"] == "prediction" and msg["seq"] == 1
        assert msg["hands"][0]["target"]["label"] == "red"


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


def test_a_stream_keeps_one_track(client, cubes, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """A connection makes its track on its first frame and keeps it for the frames after."""
    hands = client.app.state.service.hands
    made = []
    real_new = hands.new_track

    def new_track(max_hands=None):  # type: ignore[no-untyped-def]
        made.append(real_new(max_hands))
        return made[-1]

    monkeypatch.setattr(hands, "new_track", new_track)
    frame = (TABLETOP / "frame1.jpg").read_bytes()
    with client.websocket_connect("/stream") as ws:
        ws.send_text(json.dumps({"type": "objects", "objects": cubes}))
        for _ in range(3):
            ws.send_bytes(frame)
            assert ws.receive_json()["hands"][0]["target"]["label"] == "red"
        assert len(made) == 1
        assert made[0].frames == 3 and made[0].palm_frames == 1  # tracked after the first


def test_streams_tracks_look_for_more_hands_as_often_as_set() -> None:
    """``MMITF_STREAM_PALM_EVERY`` reaches every stream's track, those made for another
    ``max_hands`` too."""
    from app.hands.batched import Hands

    hands = Hands(Settings(weights_dir=WEIGHTS, stream_palm_every=3))
    for track in (hands.new_track(), hands.new_track(max_hands=1)):
        assert track.palm_every == 3 and track.follows
    assert hands.new_track(max_hands=1).max_hands == 1
    assert Hands(Settings(weights_dir=WEIGHTS, stream_tracking=False)).new_track().palm_every == 1


def test_config_max_hands_tracks_fewer_hands(client) -> None:  # type: ignore[no-untyped-def]
    need(TABLETOP)
    notes = json.loads((TABLETOP / "annotations.json").read_text())["frame15.jpg"]
    objects = [{"label": o["label"], "box": o["box"]} for o in notes["objects"]]
    frame = (TABLETOP / "frame15.jpg").read_bytes()  # two hands, neither pointing
    with client.websocket_connect("/stream") as ws:
        ws.send_text(json.dumps({"type": "objects", "objects": objects}))
        ws.send_text(json.dumps({"type": "config", "max_hands": 1}))
        ws.send_bytes(frame)
        msg = ws.receive_json()
        assert msg["type"] == "prediction" and len(msg["hands"]) == 1, msg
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


def test_a_burst_on_a_stream_that_keeps_up_is_answered_whole(client, cubes) -> None:  # type: ignore[no-untyped-def]
    """Through the websocket: paced frames (each answered well before the next), then three at
    once, which arrive while the first is processed: all answered, none dropped."""
    import time

    frame = (TABLETOP / "frame1.jpg").read_bytes()
    with client.websocket_connect("/stream") as ws:
        ws.send_text(json.dumps({"type": "objects", "objects": cubes}))
        for seq in range(10):
            ws.send_bytes(frame)
            assert ws.receive_json()["seq"] == seq
            time.sleep(0.1)
        for _ in range(3):
            ws.send_bytes(frame)
        answers = [ws.receive_json()]
        while answers[-1]["seq"] != 12:  # the newest is always answered
            answers.append(ws.receive_json())
    assert [a["seq"] for a in answers] == [10, 11, 12]
    assert all(a["type"] == "prediction" and a["dropped"] == 0 for a in answers)


@pytest.mark.timeout(60)  # without the fix the answer never comes
def test_an_unexpected_failure_fails_its_frame_only(client, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """A bug on the server's side (here: the pipeline raising) answers that frame with an
    ``internal`` error, like a 500 over HTTP, and the stream goes on."""
    pipeline = client.app.state.service.pipeline
    real = pipeline.predict_keypoints
    calls = []

    async def broken_once(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("boom")
        return await real(*args, **kwargs)

    monkeypatch.setattr(pipeline, "predict_keypoints", broken_once)
    with client.websocket_connect("/stream") as ws:
        ws.send_text(json.dumps(body()))
        err = ws.receive_json()
        assert err["type"] == "error" and err["seq"] == 0, err
        assert err["error"]["code"] == "internal", err
        assert err["error"]["message"] == "internal error: RuntimeError"
        ws.send_text(json.dumps(body()))
        msg = ws.receive_json()
        assert msg["type"] == "prediction" and msg["seq"] == 1


@pytest.mark.timeout(60)  # without the limit the refused stream's receive never ends
def test_streams_beyond_max_streams_are_refused_until_one_closes() -> None:
    import time

    from starlette.websockets import WebSocketDisconnect

    with TestClient(create_app(Settings(weights_dir=WEIGHTS, max_streams=1))) as c:
        state = c.app.state.service  # type: ignore[attr-defined]
        with c.websocket_connect("/stream") as first:
            first.send_text(json.dumps(body()))
            assert first.receive_json()["type"] == "prediction"
            with pytest.raises(WebSocketDisconnect) as info, c.websocket_connect("/stream") as ws:
                ws.receive_json()
            assert info.value.code == 1013 and "MMITF_MAX_STREAMS" in info.value.reason
            first.send_text(json.dumps(body()))  # the open one is unaffected
            assert first.receive_json()["type"] == "prediction"
        deadline = time.monotonic() + 10
        while state.streams and time.monotonic() < deadline:  # its close is handled by now
            time.sleep(0.02)
        with c.websocket_connect("/stream") as again:
            again.send_text(json.dumps(body()))
            assert again.receive_json()["type"] == "prediction"
        assert 'mmitf_rejected_total{reason="streams_full"} 1.0' in c.get("/metrics").text
