"""The object detector: OWLv2's real code path on a tiny random checkpoint built here, offline.

Preprocessing, post-processing, NMS and centroids on hand-built cases; export to ONNX and parity
with transformers; the service's image path with the detector on; the errors when it is missing
or broken.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.schemas.answers import PredictResponse
from app.settings import Settings
from app.vision.objects import (
    CLIP_MEAN,
    CLIP_STD,
    DetectorError,
    OnnxObjectDetector,
    load_detector,
    nms,
    postprocess,
    preprocess,
)
from model_export.detector import TransformersObjectDetector

from .helpers import ROOT, busy, error_of, pointing_hand, until_waiting

pytest.importorskip("transformers")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):  # type: ignore[no-untyped-def]
    """A tiny random OWLv2 checkpoint and its ONNX export (threshold 0: random scores)."""
    from model_export.detector import build_tiny_checkpoint, export

    root = tmp_path_factory.mktemp("owl")
    checkpoint = build_tiny_checkpoint(root / "checkpoint")
    manifest = export(checkpoint, root / "onnx", queries=["mug", "bowl", "red cube"])
    return checkpoint, root / "onnx", manifest


def frame(width: int = 320, height: int = 200, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.full((height, width, 3), 90, dtype=np.uint8)
    for _ in range(5):  # a few flat coloured blocks, like cubes on a table
        x, y = rng.integers(0, width - 40), rng.integers(0, height - 40)
        img[y : y + 30, x : x + 30] = rng.integers(0, 255, 3)
    return img


# ----------------------------------------------------------------------------- pre / post


def test_preprocess_pads_bottom_right_to_a_square_and_normalises() -> None:
    img = np.full((50, 100, 3), 255, dtype=np.uint8)
    pixels, scale = preprocess(img, 64)
    assert pixels.shape == (1, 3, 64, 64) and pixels.dtype == np.float32
    assert scale == 100.0
    white = (1.0 - np.asarray(CLIP_MEAN)) / np.asarray(CLIP_STD)
    pad = (0.0 - np.asarray(CLIP_MEAN)) / np.asarray(CLIP_STD)
    np.testing.assert_allclose(pixels[0, :, 10, 32], white, atol=1e-5)  # the image: top half
    np.testing.assert_allclose(pixels[0, :, 50, 32], pad, atol=1e-5)  # the padding: bottom half


def test_nms_is_class_aware() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [1, 1, 11, 11], [50, 50, 60, 60]], float)
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    classes = np.array([0, 0, 1, 0])
    # box 1 overlaps box 0 (same class, IoU 0.68) and goes; box 2 is another class and stays
    assert nms(boxes, scores, classes, 0.3) == [0, 2, 3]
    assert nms(boxes, scores, classes, 0.9) == [0, 1, 2, 3]


def test_postprocess_scores_boxes_threshold_and_centroids() -> None:
    # two patches, two queries; boxes relative (cx, cy, w, h) to the padded square (side 200)
    logits = np.array([[3.0, -1.0], [-2.0, -4.0], [0.5, 2.0]])
    boxes = np.array([[0.25, 0.25, 0.1, 0.1], [0.5, 0.5, 0.2, 0.2], [0.9, 0.3, 0.4, 0.2]])
    out = postprocess(
        logits, boxes, 200.0, 200, 100, ["mug", "bowl"], threshold=0.5, iou=0.3, max_objects=10
    )
    assert [o.label for o in out] == ["mug", "bowl"]  # patch 1 is below the threshold
    assert out[0].box == (40.0, 40.0, 60.0, 60.0)
    assert out[0].centroid == (50.0, 50.0)
    assert out[0].score == pytest.approx(1 / (1 + np.exp(-3.0)), abs=1e-4)
    assert out[1].box == (140.0, 40.0, 200.0, 80.0)  # clipped to the image's width
    assert (
        postprocess(
            logits, boxes, 200.0, 200, 100, ["mug", "bowl"], threshold=0.5, iou=0.3, max_objects=1
        )
        == out[:1]
    )


# ----------------------------------------------------------------------------- export and parity


def test_export_matches_transformers(tiny) -> None:  # type: ignore[no-untyped-def]
    checkpoint, onnx_dir, manifest = tiny
    parity = manifest["parity"]
    assert parity["within_tolerance"] and parity["boxes_max_abs"] <= 1e-3
    assert set(manifest["files"]) >= {"detector_image.onnx", "detector_text.onnx"}
    # the served path against transformers on the same real-sized frame and another query list
    onnx = OnnxObjectDetector(onnx_dir, threshold=0.0)
    ref = TransformersObjectDetector(checkpoint, threshold=0.0)
    pixels, _ = preprocess(frame(), onnx.size)
    for queries in (onnx.queries, ("apple", "banana", "scissors", "soup can")):
        logits, boxes = ref.raw(pixels, queries)
        got_logits, got_boxes = onnx._image.run(
            ["logits", "boxes"], {"pixel_values": pixels, "query_embeds": onnx.embed(queries)[None]}
        )
        assert got_logits.shape == (1, logits.shape[0], len(queries))
        np.testing.assert_allclose(got_logits[0], logits, atol=1e-3)
        np.testing.assert_allclose(got_boxes[0], boxes, atol=1e-4)


def test_onnx_detector_finds_labelled_boxes_inside_the_image(tiny) -> None:  # type: ignore[no-untyped-def]
    _, onnx_dir, _ = tiny
    det = OnnxObjectDetector(onnx_dir, threshold=0.0, max_objects=8)
    img = frame(320, 200)
    found = det.detect(img)
    assert 0 < len(found) <= 8
    for o in found:
        assert o.label in det.queries
        x0, y0, x1, y1 = o.box
        assert 0 <= x0 < x1 <= 320 and 0 <= y0 < y1 <= 200
        assert 0.0 <= o.score <= 1.0
    assert {o.label for o in det.detect(img, ["cup"])} == {"cup"}


def test_a_missing_detector_is_reported_and_a_broken_one_refused(tmp_path, tiny) -> None:  # type: ignore[no-untyped-def]
    detector, status = load_detector(tmp_path / "absent")
    assert detector is None and "mmitf detector fetch" in status
    (tmp_path / "empty").mkdir()
    with pytest.raises(DetectorError, match="mmitf detector export"):
        load_detector(tmp_path / "empty")
    _, onnx_dir, _ = tiny
    broken = tmp_path / "broken"
    broken.mkdir()
    for f in onnx_dir.iterdir():
        (broken / f.name).write_bytes(f.read_bytes())
    (broken / "detector_image.onnx").write_bytes(b"not a model")
    with pytest.raises(DetectorError, match=r"detector\.json says"):
        load_detector(broken)
    manifest = json.loads((broken / "detector.json").read_text())
    manifest["files"]["detector_image.onnx"]["sha256"] = (
        __import__("hashlib").sha256(b"not a model").hexdigest()
    )
    (broken / "detector.json").write_text(json.dumps(manifest))
    with pytest.raises(DetectorError, match="cannot be loaded"):
        load_detector(broken)


def test_a_checkpoint_that_is_not_there_says_how_to_fetch_it(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from model_export.detector import export

    with pytest.raises(DetectorError, match="mmitf detector fetch"):
        export(tmp_path / "nothing-here", tmp_path / "out")


# ----------------------------------------------------------------------------- the service


def jpeg(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG")
    return buf.getvalue()


def test_the_image_path_uses_the_detector_when_no_objects_are_sent(tiny) -> None:  # type: ignore[no-untyped-def]
    _, onnx_dir, _ = tiny
    s = Settings(weights_dir=ROOT / "weights", detector_dir=onnx_dir, detector_threshold=0.0)
    with TestClient(create_app(s)) as client:
        info = client.get("/info").json()["objects"]
        assert info["detector"] and info["queries"] == ["mug", "bowl", "red cube"]
        r = client.post("/predict", content=jpeg(frame(320, 200)),
                        headers={"content-type": "image/jpeg"})  # fmt: skip
        assert r.status_code == 200, r.text
        out = PredictResponse.model_validate(r.json())
        assert out.objects and all(o.source == "detector" and o.box for o in out.objects)
        assert {o.label for o in out.objects} <= {"mug", "bowl", "red cube"}
        assert r.json()["timings_ms"]["objects"] > 0
        r = client.post("/predict?queries=cup,plate", content=jpeg(frame(320, 200)),
                        headers={"content-type": "image/jpeg"})  # fmt: skip
        assert r.status_code == 200 and {o["label"] for o in r.json()["objects"]} <= {
            "cup",
            "plate",
        }
        r = client.post("/predict?queries=cup,,plate", content=jpeg(frame()),
                        headers={"content-type": "image/jpeg"})  # fmt: skip
        assert error_of(r)[0] == 422
        # objects sent with the image still win over the detector
        files = {"image": ("f.jpg", jpeg(frame(320, 200)), "image/jpeg")}
        data = {"objects": json.dumps([{"label": "given", "centroid": [10, 10]}])}
        r = client.post("/predict", files=files, data=data)
        assert [o["source"] for o in r.json()["objects"]] == ["client"]
        # the keypoints path is untouched
        r = client.post("/predict", json={
            "image": {"width": 640, "height": 480},
            "hands": [{"landmarks": pointing_hand()}],
            "objects": [{"label": "below", "centroid": [300, 420]}],
        })  # fmt: skip
        assert r.status_code == 200


def test_without_a_detector_an_image_needs_objects_and_says_how_to_install_one(tmp_path) -> None:  # type: ignore[no-untyped-def]
    s = Settings(weights_dir=ROOT / "weights", detector_dir=tmp_path / "none")
    with TestClient(create_app(s)) as client:
        assert client.get("/info").json()["objects"]["detector"] is None
        r = client.post("/predict", content=jpeg(frame()), headers={"content-type": "image/jpeg"})
        assert error_of(r) == (422, "objects_required")
        message = r.json()["error"]["message"]
        assert "objects" in message and "mmitf detector fetch" in message


def test_a_broken_detector_folder_stops_the_start(tmp_path: Path) -> None:
    (tmp_path / "detector").mkdir()
    s = Settings(weights_dir=ROOT / "weights", detector_dir=tmp_path / "detector")
    with pytest.raises(DetectorError, match=r"no detector\.json"), TestClient(create_app(s)):
        pass


@pytest.mark.slow
def test_mmitf_detector_tiny_export_and_predict(tmp_path, monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    """The commands a user runs: a tiny stand-in checkpoint, its export, a frame through it."""
    from PIL import Image

    from mmitf_cli.main import main

    assert main(["detector", "tiny", "--out", str(tmp_path / "ckpt")]) == 0
    out = tmp_path / "detector"
    assert main(["detector", "export", "--model", str(tmp_path / "ckpt"), "--out", str(out),
                 "--queries", "mug", "bowl"]) == 0  # fmt: skip
    capsys.readouterr()
    Image.fromarray(frame(320, 200)).save(tmp_path / "f.png")
    monkeypatch.setenv("MMITF_DETECTOR_DIR", str(out))
    monkeypatch.setenv("MMITF_DETECTOR_THRESHOLD", "0")
    assert main(["predict", str(tmp_path / "f.png"), "--queries", "cup"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["objects"] and {o["label"] for o in result["objects"]} == {"cup"}
    assert main(["detector", "export", "--model", str(tmp_path / "absent"),
                 "--out", str(tmp_path / "x")]) == 2  # fmt: skip
    assert "mmitf detector fetch" in capsys.readouterr().err
    # --check-images compares int8 with fp32, so it needs --int8, and images that exist
    assert main(["detector", "export", "--model", str(tmp_path / "ckpt"), "--out", str(out),
                 "--check-images", str(tmp_path)]) == 2  # fmt: skip
    assert "add --int8" in capsys.readouterr().err
    assert main(["detector", "export", "--model", str(tmp_path / "ckpt"), "--out", str(out),
                 "--int8", "--check-images", str(tmp_path / "nope.jpg")]) == 2  # fmt: skip
    assert "nope.jpg: no such file" in capsys.readouterr().err
    assert main(["detector", "export", "--model", str(tmp_path / "ckpt"), "--out", str(out),
                 "--int8", "--check-images", str(tmp_path)]) == 0  # fmt: skip
    assert json.loads(capsys.readouterr().out)["int8"]["detections"]["images"] == 1  # f.png


@pytest.mark.slow
def test_int8_export_serves_and_reports_its_error(tmp_path, tiny) -> None:  # type: ignore[no-untyped-def]
    import cv2
    import onnx

    from model_export.detector import export

    checkpoint, onnx_dir, _ = tiny
    with pytest.raises(DetectorError, match="--int8"):
        OnnxObjectDetector(onnx_dir, int8=True)  # exported without it
    photos = []
    for seed in (0, 1):
        photos.append(tmp_path / f"table{seed}.png")
        cv2.imwrite(str(photos[-1]), frame(320, 200, seed))
    queries = ["mug", "bowl"]
    manifest = export(checkpoint, tmp_path / "int8", queries=queries, int8=True,
                      check_images=photos)  # fmt: skip
    graph = onnx.load(str(tmp_path / "int8" / "detector_image.int8.onnx")).graph

    def scopes(node: onnx.NodeProto) -> str:
        return next(p.value for p in node.metadata_props if p.key == "pkg.torch.onnx.name_scopes")

    quantised = [n for n in graph.node if n.op_type == "MatMulInteger"]
    fp32 = [n for n in graph.node if n.op_type == "MatMul"]
    assert quantised and fp32  # the vision tower in int8, the heads kept in fp32
    assert all(".encoder.layers." not in scopes(n) for n in fp32)
    assert {s for n in fp32 for s in ("class_head", "box_head") if s in scopes(n)} == {
        "class_head", "box_head"}  # fmt: skip
    err = manifest["int8"]
    # the tiny model measured 0.06 on scores and 10 of the top 10 boxes kept
    assert err["scores_max_abs"] < 0.5 and err["top10_boxes_shared"] >= 8
    found = err["detections"]  # measured: 9 objects in fp32, all found by int8, none added
    assert found["images"] == 2 and found["fp32_objects"] > 0
    assert found["fp32_found_by_int8"] >= 0.75 and found["int8_not_in_fp32"] <= 2
    detector, status = load_detector(tmp_path / "int8", threshold=0.0, int8=True)
    assert detector is not None and "int8" in status
    assert detector.detect(frame(320, 200))


@pytest.mark.slow
def test_owl_vit_exports_too(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """OWL-ViT, OWLv2's predecessor, goes through the same export (preprocessing stays OWLv2's
    padding to a square, so its boxes are scaled the same way)."""
    from model_export.detector import build_tiny_checkpoint, export

    checkpoint = build_tiny_checkpoint(tmp_path / "ckpt", model_type="owlvit")
    manifest = export(checkpoint, tmp_path / "onnx", queries=["mug", "bowl"])
    assert manifest["model_type"] == "owlvit" and manifest["parity"]["within_tolerance"]
    found = OnnxObjectDetector(tmp_path / "onnx", threshold=0.0).detect(frame(320, 200))
    assert found and {o.label for o in found} <= {"mug", "bowl"}


@pytest.mark.timeout(120)
def test_images_waiting_for_the_detector_are_bounded_and_a_late_one_is_not_run(tiny) -> None:  # type: ignore[no-untyped-def]
    """While the object detector is busy (a job holding its thread here), one image without
    objects waits (MMITF_MAX_IMAGE_QUEUE=1) and the next is a 503; one whose deadline passed
    while it waited is a 504 without the detector running on it."""
    import threading
    import time

    _, onnx_dir, _ = tiny
    s = Settings(weights_dir=ROOT / "weights", detector_dir=onnx_dir, detector_threshold=0.0,
                 max_image_queue=1)  # fmt: skip
    with TestClient(create_app(s)) as client:
        finder = client.app.state.service.objects  # type: ignore[attr-defined]
        runs: list[int] = []
        real = finder.detector.detect

        def counted(*args, **kwargs):  # type: ignore[no-untyped-def]
            runs.append(1)
            return real(*args, **kwargs)

        finder.detector.detect = counted
        answers: dict[str, object] = {}
        body = jpeg(frame(320, 200))

        def send(name: str, headers: dict[str, str]) -> None:
            kind = {"content-type": "image/jpeg", **headers}
            answers[name] = client.post("/predict", content=body, headers=kind)

        free = busy(finder.line)
        first = threading.Thread(target=send, args=("first", {}))
        first.start()
        until_waiting(finder.line)
        r = client.post("/predict", content=body, headers={"content-type": "image/jpeg"})
        assert error_of(r) == (503, "queue_full") and "MMITF_MAX_IMAGE_QUEUE" in r.text
        free.set()
        first.join()
        assert answers["first"].status_code == 200 and runs == [1]  # type: ignore[attr-defined]

        free = busy(finder.line)
        late = threading.Thread(target=send, args=("late", {"x-request-deadline-ms": "150"}))
        late.start()
        until_waiting(finder.line)
        time.sleep(0.5)  # its deadline passes while it waits
        free.set()
        late.join()
        r = answers["late"]
        assert error_of(r) == (504, "deadline_exceeded")
        assert "while it waited for the object detector" in r.text  # type: ignore[attr-defined]
        assert runs == [1]  # the detector never saw it
