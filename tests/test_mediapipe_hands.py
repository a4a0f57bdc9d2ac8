"""The old image path (``MMITF_HANDS=mediapipe``, app/vision/mediapipe_hands.py): MediaPipe
0.10.21's own runtime, through its public ``solutions.hands`` API. Skipped where mediapipe is not
installed (Python 3.13, or without the ``mediapipe`` extra)."""

from __future__ import annotations

import pytest

from app.vision.hands import read_rgb

from .conftest import TABLETOP, need

pytest.importorskip("mediapipe")

from app.vision.mediapipe_hands import MediaPipeHandDetector as HandDetector
from app.vision.mediapipe_hands import MediaPipeTrack


def test_the_old_path_reports_pixels_and_the_persons_own_hand() -> None:
    """What the wrapper adds to ``solutions.hands``: landmarks in pixels, and the label swapped
    to the person's own hand (frame1: their right hand, on the image's left; frame15: their two
    hands, right then left from the image's left), in photos and in tracking mode alike."""
    need(TABLETOP)
    for tracking in (False, True):
        with HandDetector(max_hands=4, tracking=tracking) as d:
            one = read_rgb(str(TABLETOP / "frame1.jpg"))
            (hand,) = d.detect(one)
            h, w = one.shape[:2]
            assert hand.handedness == "Right" and hand.landmarks[8, 0] < w / 2
            assert (hand.landmarks >= 0).all() and (hand.landmarks <= [w, h]).all()
        with HandDetector(max_hands=4, tracking=tracking) as d:
            two = sorted(d.detect(read_rgb(str(TABLETOP / "frame15.jpg"))),
                         key=lambda x: x.landmarks[0, 0])  # fmt: skip
            assert [x.handedness for x in two] == ["Right", "Left"]


def test_closing_a_detector_gives_its_memory_back_to_the_os(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """glibc keeps what a closed MediaPipe graph freed (≈50–75 MB) for reuse: a server whose
    streams come and go levelled off near 1 GB (``bench/stream_churn.py``). ``close`` trims."""
    import app.vision.mediapipe_hands as hands

    trim = hands._malloc_trim()
    assert trim is not None  # this machine's libc is glibc, as the Docker image's is
    calls: list[int] = []
    monkeypatch.setattr(hands, "_malloc_trim", lambda: lambda pad: calls.append(pad) or 1)
    HandDetector(tracking=True).close()
    assert calls == [0]


def test_the_service_serves_photos_and_streams_on_the_old_path() -> None:
    """``MMITF_HANDS=mediapipe``: a photo and a stream's frames answered, the stream's graph
    closed when it ends."""
    import json
    import time

    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import Settings

    from .conftest import ROOT

    need(TABLETOP)
    notes = json.loads((TABLETOP / "annotations.json").read_text())["frame1.jpg"]
    objects = [{"label": o["label"], "box": o["box"]} for o in notes["objects"]]
    frame = (TABLETOP / "frame1.jpg").read_bytes()
    settings = Settings(weights_dir=ROOT / "weights", hands="mediapipe")
    with TestClient(create_app(settings)) as c:
        hands = c.app.state.service.hands  # type: ignore[attr-defined]
        assert hands.name == "mediapipe"
        made = []
        real_new = hands.engine.new_track

        def new_track(max_hands: int, stream: bool):  # type: ignore[no-untyped-def]
            made.append((stream, real_new(max_hands, stream)))
            return made[-1][1]

        hands.engine.new_track = new_track
        r = c.post(
            "/predict",
            files={"image": ("f.jpg", frame, "image/jpeg")},
            data={"objects": json.dumps(objects)},
        )
        assert r.status_code == 200 and r.json()["hands"][0]["target"]["label"] == "red"
        # photos share the one static graph: none of a request's own (that cost 100 ms a photo
        # and was never closed)
        photo_graph = hands.engine._photo
        c.post("/predict", files={"image": ("f.jpg", frame, "image/jpeg")},
               data={"objects": json.dumps(objects)})  # fmt: skip
        assert photo_graph is not None and hands.engine._photo is photo_graph
        assert [stream for stream, _ in made] == [False, False]
        assert not any(isinstance(t, MediaPipeTrack) for _, t in made)
        with c.websocket_connect("/stream") as ws:
            ws.send_text(json.dumps({"type": "objects", "objects": objects}))
            for _ in range(3):
                ws.send_bytes(frame)
                assert ws.receive_json()["hands"][0]["target"]["label"] == "red"
            (track,) = [t for stream, t in made if stream]
            assert track.detector is not None  # a graph of its own
        deadline = time.monotonic() + 10
        while track.detector is not None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert track.ended and track.detector is None
