"""The hands in frames (``app/hands/tracking.py``, through ``app/hands/landmarker.py``): on real
photos from ../shared/data, the same hands and landmarks as mediapipe 0.10.21's own runtime
(``tests/data/mediapipe_landmarks.json``, recorded by ``scripts/mediapipe_reference.py``); and
the palm detector's gate while hands are tracked."""

from __future__ import annotations

import csv
import json
from typing import Any

import numpy as np
import pytest

from app.hands.landmarker import HandLandmarker, read_rgb

from .helpers import HAND_PHOTOS, IMAGES, MEDIAPIPE_REFERENCE, TABLETOP, need

# MediaPipe labels hands as for a mirrored selfie; the service reports the person's own hand
OWN = {"Left": "Right", "Right": "Left"}


@pytest.fixture(scope="module")
def detector():
    with HandLandmarker(max_hands=2, min_detection_confidence=0.3) as d:
        yield d


def test_the_pointing_hand_of_a_tabletop_frame_is_the_persons_right(detector) -> None:
    need(TABLETOP)
    rgb = read_rgb(str(TABLETOP / "frame1.jpg"))
    hands = detector.detect(rgb)
    assert len(hands) == 1
    hand = hands[0]
    h, w = rgb.shape[:2]
    assert hand.landmarks.shape == (21, 2)
    assert (hand.landmarks >= 0).all() and (hand.landmarks <= [w, h]).all()
    # the person faces the camera and points with the hand on the image's left: their right hand
    assert hand.landmarks[8, 0] < w / 2
    assert hand.handedness == "Right"
    # the index finger points down the image, at the red cube below it
    assert hand.landmarks[8, 1] > hand.landmarks[5, 1] + 50


def test_two_open_hands_in_frame15(detector) -> None:
    need(TABLETOP)
    rgb = read_rgb(str(TABLETOP / "frame15.jpg"))
    hands = sorted(detector.detect(rgb), key=lambda hand: hand.landmarks[0, 0])
    assert len(hands) == 2
    # on the image's left is the person's right hand, on its right their left
    assert [hand.handedness for hand in hands] == ["Right", "Left"]


def test_hand_photos(detector) -> None:
    need(HAND_PHOTOS)
    with (HAND_PHOTOS / "labels.csv").open() as f:
        rows = list(csv.DictReader(f))
    found = {r["file"]: len(detector.detect(read_rgb(str(HAND_PHOTOS / r["file"])))) for r in rows}
    assert found["15_pic00020.jpg"] == 0  # the one photo where MediaPipe finds no hand
    assert sum(n > 0 for n in found.values()) == len(rows) - 1


def test_refuses_what_is_not_an_rgb_image(detector) -> None:
    with pytest.raises(ValueError, match="RGB uint8"):
        detector.detect(np.zeros((10, 10), dtype=np.uint8))
    with pytest.raises(ValueError, match="RGB uint8"):
        detector.detect(np.zeros((10, 10, 3), dtype=np.float32))


def test_read_rgb_refuses_a_file_that_is_not_an_image(tmp_path) -> None:
    bad = tmp_path / "x.jpg"
    bad.write_bytes(b"not a jpeg")
    with pytest.raises(ValueError, match="cannot read"):
        read_rgb(str(bad))


def reference() -> dict[str, Any]:
    doc: dict[str, Any] = json.loads(MEDIAPIPE_REFERENCE.read_text())
    return doc


def test_the_onnx_tracker_finds_what_mediapipe_finds_on_every_photo() -> None:
    """On every real photo and tabletop frame: the same hands as mediapipe 0.10.21's own
    runtime found, their landmarks within 1.5 % of the hand's size (median) and 4 % (95th
    percentile), the same handedness (issue 29's bar; measured: 0.003 % and 0.013 %)."""
    need(IMAGES)
    photos = reference()["static"]["photos"]
    assert len(photos) == 29
    errors = []
    with HandLandmarker(max_hands=2) as ours:
        for name, ref in photos.items():
            rgb = read_rgb(str(IMAGES / name))
            assert list(rgb.shape[1::-1]) == ref["size"], name
            mine = ours.detect(rgb)
            assert len(mine) == len(ref["hands"]), name
            for hand, theirs in zip(mine, ref["hands"], strict=True):
                points = np.array(theirs["landmarks"])
                size = np.linalg.norm(points.max(axis=0) - points.min(axis=0))
                errors.append(np.linalg.norm(hand.landmarks - points, axis=1) / size)
                assert hand.handedness == OWN[theirs["label"]], name
    errors = np.concatenate(errors)
    assert np.median(errors) <= 0.015 and np.percentile(errors, 95) <= 0.04


def test_tracking_finds_what_mediapipe_tracking_finds() -> None:
    """Frame after frame in video mode, the palm detector on every frame (MediaPipe's way): the
    same two hands and landmarks within half a pixel, on every frame."""
    need(IMAGES)
    video = reference()["video"]
    rgb = read_rgb(str(IMAGES / video["photo"]))
    with HandLandmarker(max_hands=4, tracking=True, palm_every=1) as ours:
        for frame in video["frames"]:
            mine = [hand.landmarks for hand in ours.detect(rgb)]
            assert len(mine) == len(frame) == 2
            for a, b in zip(mine, frame, strict=True):
                np.testing.assert_allclose(a, b["landmarks"], atol=0.5)


def test_a_stream_looks_for_more_hands_on_every_palm_every_th_frame() -> None:
    """Two hands in view, up to 4 tracked: the palm detector runs on frames 0, 2 and 4 with
    ``palm_every`` 2, on all six with 1, and the tracked hands' landmarks are the same."""
    need(TABLETOP)
    rgb = read_rgb(str(TABLETOP / "frame15.jpg"))
    with (
        HandLandmarker(max_hands=4, tracking=True, palm_every=1) as every,
        HandLandmarker(max_hands=4, tracking=True, palm_every=2) as second,
    ):
        for _ in range(6):
            a, b = every.detect(rgb), second.detect(rgb)
            assert len(a) == len(b) == 2
            for x, y in zip(a, b, strict=True):
                np.testing.assert_allclose(x.landmarks, y.landmarks, atol=1e-3)
                assert x.handedness == y.handedness
        assert (every.frames, every.palm_frames) == (6, 6)
        assert (second.frames, second.palm_frames) == (6, 3)


def test_with_no_hand_tracked_the_palm_detector_runs_on_every_frame() -> None:
    """A hand that comes into view is found on its first frame, however seldom the palm detector
    looks for more while a hand is tracked."""
    need(TABLETOP)
    rgb = read_rgb(str(TABLETOP / "frame1.jpg"))
    blank = np.zeros_like(rgb)
    with HandLandmarker(max_hands=4, tracking=True, palm_every=3) as d:
        assert d.detect(blank) == [] and d.detect(blank) == []
        assert len(d.detect(rgb)) == 1  # the third frame: no skip while nothing is tracked
        assert d.palm_frames == 1
        for _ in range(3):
            assert len(d.detect(rgb)) == 1
        assert d.palm_frames == 2  # frames 3 and 4 skipped it, frame 5 ran it


def test_with_as_many_hands_as_it_tracks_the_palm_detector_never_runs() -> None:
    need(TABLETOP)
    rgb = read_rgb(str(TABLETOP / "frame15.jpg"))
    with HandLandmarker(max_hands=2, tracking=True, palm_every=1) as d:
        for _ in range(4):
            assert len(d.detect(rgb)) == 2
        assert d.palm_frames == 1


def test_photos_run_the_palm_detector_on_every_image() -> None:
    need(TABLETOP)
    rgb = read_rgb(str(TABLETOP / "frame1.jpg"))
    with HandLandmarker(max_hands=4, palm_every=3) as d:
        assert d.palm_every == 1
        for _ in range(3):
            assert len(d.detect(rgb)) == 1
        assert d.palm_frames == 3


def test_palm_every_must_be_positive() -> None:
    with pytest.raises(ValueError, match="palm_every"):
        HandLandmarker(tracking=True, palm_every=0)


def test_a_hand_lost_where_the_palm_detector_did_not_look_is_looked_for_again() -> None:
    """frame1 four times, then frame15 (the same size): the hand tracked in frame1 is not where
    frame15's hands are, and the palm detector is not due. The frame is run again with it, and
    both of frame15's hands are found on it, as MediaPipe's own way finds them (it was []).
    The palm detector is then due again three frames later."""
    need(TABLETOP)
    one, two = read_rgb(str(TABLETOP / "frame1.jpg")), read_rgb(str(TABLETOP / "frame15.jpg"))
    assert one.shape == two.shape
    with (
        HandLandmarker(max_hands=4, tracking=True, palm_every=3) as d,
        HandLandmarker(max_hands=4, tracking=True, palm_every=1) as every,
    ):
        for _ in range(4):
            assert len(d.detect(one)) == len(every.detect(one)) == 1
        assert len(every.detect(two)) == 2
        assert len(d.detect(two)) == 2
        assert d.frames == 5  # the rerun is one frame to the caller
        before = d.palm_frames
        for _ in range(3):
            assert len(d.detect(two)) == 2
        assert d.palm_frames == before + 1  # two frames tracked, the third looked
