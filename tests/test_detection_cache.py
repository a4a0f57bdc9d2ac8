"""Detections cached per scene: stable indices, change detection outside the hands, background
re-detection on a stream and for ``POST /predict?scene=``, with the tiny OWLv2 built offline."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.observation import ObservedObject
from app.settings import Settings
from app.vision.detection_cache import SceneDetections, change, hand_mask, match, thumbnail
from app.vision.object_finder import ObjectFinder

from .helpers import ROOT, blocks, jpeg_of

pytest.importorskip("transformers")


@pytest.fixture(scope="module")
def detector_dir(tmp_path_factory):  # type: ignore[no-untyped-def]
    from model_export.detector import build_tiny_checkpoint, export

    root = tmp_path_factory.mktemp("owl-scenes")
    export(build_tiny_checkpoint(root / "checkpoint"), root / "onnx", queries=["mug", "bowl"])
    return root / "onnx"


def obj(label: str, box: tuple[float, float, float, float], index: int = -1) -> ObservedObject:
    x0, y0, x1, y1 = box
    return ObservedObject(index, label, ((x0 + x1) / 2, (y0 + y1) / 2), box, 0.9, "detector")


def test_match_keeps_indices_of_objects_that_stayed() -> None:
    before = [obj("mug", (0, 0, 10, 10), 0), obj("bowl", (50, 50, 70, 70), 1)]
    found = [
        obj("bowl", (52, 51, 72, 71)),  # moved a little: still object 1
        obj("mug", (100, 100, 110, 110)),  # somewhere else: a new mug
        obj("mug", (1, 0, 11, 10)),  # object 0
    ]
    out, next_index = match(before, found, 2)
    assert [(o.index, o.label, o.box) for o in out] == [
        (0, "mug", (1, 0, 11, 10)),
        (1, "bowl", (52, 51, 72, 71)),
        (2, "mug", (100, 100, 110, 110)),
    ]
    assert next_index == 3
    # an index is never reused: the bowl gone, a new bowl elsewhere is object 3
    out, next_index = match(out, [obj("bowl", (200, 0, 220, 20))], next_index)
    assert [o.index for o in out] == [3] and next_index == 4
    # same place, another label: another object
    out, _ = match([obj("mug", (0, 0, 10, 10), 0)], [obj("bowl", (0, 0, 10, 10))], 1)
    assert [o.index for o in out] == [1]


def test_change_ignores_the_hands_and_sees_a_moved_object() -> None:
    table = np.full((240, 320, 3), 100, dtype=np.uint8)
    table[150:190, 40:80] = 220  # an object
    hand = np.array([[200.0, 60.0], [260.0, 120.0]])  # a hand's landmarks span this box
    with_hand = table.copy()
    with_hand[50:130, 190:270] = 10  # the hand, drawn
    none = hand_mask([], 320, 240)
    assert change(thumbnail(table), none, thumbnail(table), none) == 0.0
    assert change(thumbnail(table), none, thumbnail(with_hand), hand_mask([hand], 320, 240)) == 0
    moved = table.copy()
    moved[150:190, 40:80] = 100
    moved[150:190, 120:160] = 220
    assert change(thumbnail(table), none, thumbnail(moved), none) > 0.03
    assert change(thumbnail(table), none, thumbnail(with_hand), none) > 0.03  # unmasked: changed


def test_a_scene_detects_once_then_again_when_it_changes(detector_dir) -> None:  # type: ignore[no-untyped-def]
    from app.vision.objects import OnnxObjectDetector

    async def main() -> None:
        finder = ObjectFinder(
            OnnxObjectDetector(detector_dir, threshold=0.0), "test", max_waiting=64
        )
        scene = SceneDetections(finder, refresh_s=0, change_threshold=0.01)
        img = blocks(320, 200)
        assert scene.observe(img, []) is None  # the first frame does not wait
        assert scene.running
        first = await scene.wait(30)
        assert first and scene.detections == 1
        assert scene.observe(img, []) == first  # unchanged: no new detection
        assert not scene.running and scene.detections == 1
        changed = 255 - img
        assert scene.observe(changed, []) == first  # the old objects, while it re-detects
        assert scene.running
        second = await scene.wait(30)
        assert scene.detections == 2
        assert scene.observe(img, []) == second  # the first view again: re-detected
        third = await scene.wait(30)
        assert scene.detections == 3
        assert {(o.label, o.box) for o in third or []} == {(o.label, o.box) for o in first}
        # an unchanged frame after that, with a hand moving over it: nothing new
        hand = np.array([[100.0, 50.0], [160.0, 120.0]])
        with_hand = img.copy()
        with_hand[40:130, 90:170] = 0
        assert scene.observe(with_hand, [hand]) == third and not scene.running
        finder.close()

    asyncio.run(main())


def test_a_timed_re_detection_of_an_unchanged_scene_keeps_every_index(detector_dir) -> None:  # type: ignore[no-untyped-def]
    from app.vision.objects import OnnxObjectDetector

    async def main() -> None:
        finder = ObjectFinder(
            OnnxObjectDetector(detector_dir, threshold=0.0), "test", max_waiting=64
        )
        scene = SceneDetections(finder, refresh_s=0.05, change_threshold=0.01)
        img = blocks(320, 200, seed=3)
        scene.observe(img, [])
        first = await scene.wait(30)
        await asyncio.sleep(0.06)
        assert scene.observe(img, []) == first and scene.running  # due by time
        second = await scene.wait(30)
        assert scene.detections == 2 and first and second
        assert [(o.index, o.label, o.box) for o in second] == [
            (o.index, o.label, o.box) for o in first
        ]
        assert scene.next_index == len(first)  # no index was spent on the re-detection
        finder.close()

    asyncio.run(main())


def detector_settings(detector_dir) -> Settings:  # type: ignore[no-untyped-def]
    return Settings(weights_dir=ROOT / "weights", detector_dir=detector_dir,
                    detector_threshold=0.0, detector_refresh_s=0)  # fmt: skip


def test_predict_with_a_scene_id_reuses_its_detections(detector_dir) -> None:  # type: ignore[no-untyped-def]
    with TestClient(create_app(detector_settings(detector_dir))) as client:
        pipeline = client.app.state.service.pipeline  # type: ignore[attr-defined]
        img = jpeg_of(blocks(320, 200))
        headers = {"content-type": "image/jpeg"}
        answers = [
            client.post("/predict?scene=table-1", content=img, headers=headers).json()
            for _ in range(3)
        ]
        assert answers[0]["objects"] and answers[0]["objects"] == answers[2]["objects"]
        assert pipeline.scenes.get("table-1").detections == 1
        r = client.post("/predict?scene=", content=img, headers={"content-type": "image/jpeg"})
        assert r.status_code == 422


def test_a_stream_without_objects_uses_background_detections(detector_dir) -> None:  # type: ignore[no-untyped-def]
    with (
        TestClient(create_app(detector_settings(detector_dir))) as client,
        client.websocket_connect("/stream") as ws,
    ):
        img = jpeg_of(blocks(320, 200))
        ws.send_bytes(img)
        first = json.loads(ws.receive_text())
        assert first["type"] == "prediction", first
        assert first["detection"]["ready"] is False and first["objects"] == []
        for _ in range(500):  # the detection lands while frames keep flowing
            ws.send_bytes(img)
            answer = json.loads(ws.receive_text())
            if answer["detection"]["ready"]:
                break
        assert answer["detection"]["ready"] and answer["detection"]["detections"] == 1
        assert answer["objects"] and {o["source"] for o in answer["objects"]} == {"detector"}
        metrics = client.get("/metrics").text
        key = 'mmitf_detector_seconds_count{detector="objects"}'
        count = next(line for line in metrics.splitlines() if line.startswith(key))
        assert float(count.split()[-1]) >= 1  # the background detection is timed too
        # objects sent by the client replace the detector's
        ws.send_text(json.dumps({"type": "objects",
                                 "objects": [{"label": "x", "centroid": [5, 5]}]}))  # fmt: skip
        ws.send_bytes(img)
        answer = json.loads(ws.receive_text())
        assert [o["label"] for o in answer["objects"]] == ["x"] and "detection" not in answer
