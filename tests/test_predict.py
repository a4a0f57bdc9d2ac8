"""POST /predict, keypoints and frames, through the app with the shipped weights."""

from __future__ import annotations

import io
import json
import threading
import time
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.http.predict import FORM_FIELDS
from app.main import create_app
from app.schemas.answers import PredictResponse
from app.settings import Settings

from .helpers import (
    DEFAULT_MODEL,
    HAND_PHOTOS,
    ROOT,
    TABLETOP,
    WEIGHTS,
    body,
    busy,
    error_of,
    need,
    png_of,
    pointing_hand,
    settings,
    until_waiting,
)

# ----------------------------------------------------------------------------- keypoints


def test_keypoints_json_answers_the_contract(client) -> None:  # type: ignore[no-untyped-def]
    r = client.post("/predict", json=body())
    assert r.status_code == 200, r.text
    out = r.json()
    PredictResponse.model_validate(out)  # the documented schema, field for field
    assert set(out) == {"image", "objects", "hands", "model", "timings_ms"}
    assert out["image"] == {"width": 640, "height": 480}
    assert out["objects"][1]["centroid"] == [530.0, 130.0] and out["objects"][1]["box"] is not None
    assert all(o["source"] == "client" and o["score"] is None for o in out["objects"])
    hand = out["hands"][0]
    assert hand["handedness"] == "Right" and len(hand["landmarks"]) == 21
    assert hand["pointing"] is True and hand["target"]["label"] == "below"
    scores = [o["score"] for o in hand["ranking"]]
    assert scores == sorted(scores, reverse=True) and len(scores) == 2
    assert 0 <= hand["no_object_score"] <= 1
    assert out["model"]["name"] == DEFAULT_MODEL and len(out["model"]["version"]) == 12
    assert set(out["timings_ms"]) == {
        "decode",
        "hands",
        "objects",
        "queue",
        "inference",
        "space",
        "total",
    }


def test_every_model_answers_calibrated_probabilities(client) -> None:  # type: ignore[no-untyped-def]
    """probability per object and no_object_probability sum to 1 and are the manifest's
    temperature applied to the model's own logits (recomputed here from the ONNX file)."""
    from app.features import encode_batch
    from app.inference.calibration import baseline_logits, probabilities
    from app.inference.engine import BaselineEngine, MMITFEngine

    manifest = json.loads((ROOT / "weights" / "manifest.json").read_text())
    req = body()
    lm = np.array([req["hands"][0]["landmarks"]])
    centroids = np.array([[[300.0, 420.0], [530.0, 130.0]]])
    for name, entry in manifest["files"].items():
        out = client.post("/predict", json=body(model=entry["kind"])).json()
        hand = out["hands"][0]
        probs = {o["index"]: o["probability"] for o in hand["ranking"]}
        assert sum(probs.values()) + hand["no_object_probability"] == pytest.approx(1.0)
        ranked = [o["probability"] for o in hand["ranking"]]
        assert ranked == sorted(ranked, reverse=True)  # the same order as the scores
        if hand["target"] is not None:
            assert hand["target"]["probability"] == max(ranked) > hand["no_object_probability"]
        t = entry["calibration"]["temperature"]
        if entry["kind"] == "baseline":
            scores = BaselineEngine(ROOT / "weights" / name).scores(lm, [centroids[0]])[0]
            expected = probabilities(baseline_logits(scores), t)
        else:
            feats = encode_batch(lm, centroids, np.array([2]), np.array([[640.0, 480.0]]))
            _, logits = MMITFEngine(ROOT / "weights" / name).run(feats)
            expected = probabilities(logits[0], t)
        got = [probs[0], probs[1], hand["no_object_probability"]]
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-7)


def test_top_k_and_model_selection(client) -> None:  # type: ignore[no-untyped-def]
    out = client.post("/predict", json=body(top_k=1)).json()
    assert len(out["hands"][0]["ranking"]) == 1
    assert client.post("/predict", json=body(model="mmitf2")).json()["model"]["name"] == "mmitf2"
    r = client.post("/predict?model=baseline", json=body(model="mmitf2"))
    assert r.json()["model"]["name"] == "baseline"  # the query overrides the body


def test_no_hands_and_no_objects(client) -> None:  # type: ignore[no-untyped-def]
    out = client.post("/predict", json=body(hands=[])).json()
    assert out["hands"] == []
    out = client.post("/predict", json=body(objects=[])).json()
    hand = out["hands"][0]
    assert hand["pointing"] is False and hand["target"] is None and hand["ranking"] == []


@pytest.mark.parametrize(
    ("payload", "status", "code"),
    [
        (b"{not json", 400, "bad_request"),
        (b"[" * 5000 + b"]" * 5000, 400, "bad_request"),  # deeper than orjson takes
        (b'{"a":' * 2000 + b"1" + b"}" * 2000, 400, "bad_request"),  # Python's json: RecursionError
        (json.dumps(body()).encode("utf-16"), 400, "bad_request"),  # Python's json reads it
        (b'{"image": {"width": 640, "height": 480}, "hands": [], "objects": [], "x": 1}', 422,
         "invalid_input"),
        (json.dumps(body(hands=[{"landmarks": [[1, 2]] * 20}])).encode(), 422, "invalid_landmarks"),
        (json.dumps(body(hands=[{"landmarks": [[1e6, 2]] * 21}])).encode(), 422,
         "invalid_coordinates"),
        (json.dumps(body(objects=[{"label": "x"}])).encode(), 422, "invalid_input"),
        (json.dumps(body(objects=[{"box": [10, 10, 5, 5]}])).encode(), 422, "invalid_input"),
        (json.dumps(body(objects=[{"centroid": [1, 1]}] * 64)).encode(), 422, "too_many_objects"),
        (json.dumps(body(hands=[{"landmarks": pointing_hand()}] * 5)).encode(), 422,
         "too_many_hands"),
        (json.dumps(body(model="gpt")).encode(), 422, "invalid_input"),
        (json.dumps(body(top_k=0)).encode(), 422, "invalid_input"),
        (json.dumps(body(image={"width": 0, "height": 480})).encode(), 422, "invalid_input"),
    ],
)  # fmt: skip
def test_bad_keypoint_bodies_get_a_clear_4xx(client, payload, status, code) -> None:  # type: ignore[no-untyped-def]
    r = client.post("/predict", content=payload, headers={"content-type": "application/json"})
    assert error_of(r) == (status, code), r.text


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity"])
def test_nan_and_infinity_are_422_not_500(client, token) -> None:  # type: ignore[no-untyped-def]
    text = json.dumps(body()).replace("300.0", token, 1)
    r = client.post("/predict", content=text, headers={"content-type": "application/json"})
    assert error_of(r) == (422, "invalid_coordinates")
    assert "finite" in r.json()["error"]["message"]


def test_a_far_coordinate_is_named_readably(client) -> None:  # type: ignore[no-untyped-def]
    r = client.post("/predict", json=body(hands=[{"landmarks": [[1e300, 2.5]] * 21}]))
    assert error_of(r) == (422, "invalid_coordinates")
    assert "landmark 0 at (1e+300, 2.5) lies far outside the 640x480 image" in r.text, r.text


def test_too_large_and_unsupported_bodies(client) -> None:  # type: ignore[no-untyped-def]
    big = b"{" + b" " * (11 * 1024 * 1024) + b"}"
    r = client.post("/predict", content=big, headers={"content-type": "application/json"})
    assert error_of(r) == (413, "too_large") and "MMITF_MAX_BODY_BYTES" in r.text
    r = client.post("/predict", content=b"x", headers={"content-type": "text/plain"})
    assert error_of(r) == (415, "unsupported_media_type")


def test_a_passed_deadline_is_504(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """A deadline that passes while the request is served is a 504 at the deadline (its batch
    hangs, ``app/inference/faults.py``: the header's 1 ms minimum is no longer a deadline that
    has passed on arrival); a deadline the service can meet is served."""
    faults = tmp_path / "faults.json"
    monkeypatch.setenv("MMITF_TEST_FAULTS", str(faults))
    deadline = "X-Request-Deadline-Ms"
    with TestClient(create_app(settings())) as c:
        faults.write_text(json.dumps({"mode": "hang", "seconds": 0.6, "model": DEFAULT_MODEL}))
        t = time.monotonic()
        r = c.post("/predict", json=body(), headers={deadline: "150"})
        assert error_of(r) == (504, "deadline_exceeded")
        assert time.monotonic() - t < 0.55  # answered at its deadline, not after the batch
        faults.write_text("")
        assert c.post("/predict", json=body(), headers={deadline: "5000"}).status_code == 200


@pytest.mark.parametrize(
    ("query", "headers", "named"),
    [
        ("top_k=0", {}, "query.top_k"),
        ("top_k=two", {}, "query.top_k"),
        ("model=resnet", {}, "query.model"),
        ("annotate=perhaps", {}, "query.annotate"),
        ("scene=" + "s" * 129, {}, "query.scene"),
        ("queries=" + "q" * 2001, {}, "query.queries"),
        ("queries=mug,,bowl", {}, "query.queries"),
        ("queries=" + "q" * 65, {}, "query.queries"),
        ("queries=" + ",".join("q" * 33), {}, "query.queries"),
        ("", {"X-Request-Deadline-Ms": "-5"}, "header.x-request-deadline-ms"),
        ("", {"X-Request-Deadline-Ms": "soon"}, "header.x-request-deadline-ms"),
        ("", {"X-Request-Deadline-Ms": "inf"}, "header.x-request-deadline-ms"),
        # under the 1 ms minimum no service can answer in time; over an hour is no deadline
        ("", {"X-Request-Deadline-Ms": "0.001"}, "header.x-request-deadline-ms"),
        ("", {"X-Request-Deadline-Ms": "5e-324"}, "header.x-request-deadline-ms"),
        ("", {"X-Request-Deadline-Ms": "3600001"}, "header.x-request-deadline-ms"),
    ],
)
def test_bad_query_parameters_and_headers_are_422_naming_them(
    client, query, headers, named
) -> None:  # type: ignore[no-untyped-def]
    r = client.post(f"/predict?{query}", json=body(), headers=headers)
    assert error_of(r) == (422, "invalid_input")
    assert r.json()["error"]["message"].startswith(named)


def test_query_parameters_are_read_and_unknown_ones_ignored(client) -> None:  # type: ignore[no-untyped-def]
    r = client.post("/predict?model=baseline&top_k=1&utm_source=x", json=body())
    assert r.status_code == 200 and r.json()["model"]["name"] == "baseline"
    r = client.post("/predict?model=mmitf2&model=baseline", json=body())  # repeated: the last
    assert r.status_code == 200 and r.json()["model"]["name"] == "baseline"


def test_unknown_routes_answer_in_the_error_shape(client) -> None:  # type: ignore[no-untyped-def]
    assert error_of(client.get("/nope")) == (404, "not_found")
    assert error_of(client.get("/predict")) == (405, "method_not_allowed")
    # a 405 names the methods the route takes (RFC 9110)
    assert client.get("/predict").headers["allow"] == "POST"
    r = client.request("TRACE", "/healthz")
    assert error_of(r) == (405, "method_not_allowed")
    assert r.headers["allow"] == "GET"


# ----------------------------------------------------------------------------- images


def multipart(client, frame: str, annotations, **fields):  # type: ignore[no-untyped-def]
    objects = [{"label": o["label"], "box": o["box"]} for o in annotations[frame]["objects"]]
    data = {"objects": json.dumps(objects), **fields}
    image = (frame, (TABLETOP / frame).read_bytes(), "image/jpeg")
    return client.post("/predict", files={"image": image}, data=data)


@pytest.mark.parametrize("frame", ["frame1.jpg", "frame13.jpg"])
def test_tabletop_frames_give_the_annotated_cube(client, annotations, frame) -> None:  # type: ignore[no-untyped-def]
    r = multipart(client, frame, annotations)
    assert r.status_code == 200, r.text
    out = r.json()
    PredictResponse.model_validate(out)
    assert out["image"] == {"width": 700, "height": 950}
    assert len(out["hands"]) == 1
    hand = out["hands"][0]
    assert hand["pointing"] and hand["target"]["label"] == annotations[frame]["target"]
    # the person faces the camera and points with their right hand
    assert hand["handedness"] == "Right"
    assert out["timings_ms"]["hands"] > 0 and out["timings_ms"]["decode"] > 0


def test_frame15_has_two_hands_pointing_at_nothing(client, annotations) -> None:  # type: ignore[no-untyped-def]
    out = multipart(client, "frame15.jpg", annotations).json()
    assert len(out["hands"]) == 2
    assert [h["pointing"] for h in out["hands"]] == [False, False]
    assert all(h["target"] is None for h in out["hands"])
    assert {h["handedness"] for h in out["hands"]} == {"Left", "Right"}


def test_a_photo_without_a_hand_gives_no_hands(client) -> None:  # type: ignore[no-untyped-def]
    need(HAND_PHOTOS)
    photo = HAND_PHOTOS / "15_pic00020.jpg"
    r = client.post("/predict", files={"image": ("p.jpg", photo.read_bytes(), "image/jpeg")},
                    data={"objects": "[]"})  # fmt: skip
    assert r.status_code == 200 and r.json()["hands"] == []


def test_a_hand_reaching_past_a_close_crop_is_still_answered(client) -> None:  # type: ignore[no-untyped-def]
    """A close crop of frame1 that cuts the pointing hand: MediaPipe still finds it and puts
    its fingertips 37 % of the crop's height below its bottom edge, past the margin a client's
    landmarks may lie at (`MMITF_COORDINATE_MARGIN`, 25 %). The frame's own hands are not
    refused for that (it was a 422 "lies far outside the image")."""
    need(TABLETOP)
    import cv2

    whole = cv2.imread(str(TABLETOP / "frame1.jpg"))
    crop = whole[188:334, 92:313]  # around the hand, cut at 40 % of its height
    ok, data = cv2.imencode(".jpg", crop, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    r = client.post("/predict", files={"image": ("c.jpg", data.tobytes(), "image/jpeg")},
                    data={"objects": json.dumps([{"centroid": [100, 60]}])})  # fmt: skip
    assert r.status_code == 200, r.text
    (hand,) = r.json()["hands"]
    assert max(y for _, y in hand["landmarks"]) > 1.25 * crop.shape[0]
    # the same landmarks sent by a client are refused: the margin holds for them
    body = {
        "image": {"width": crop.shape[1], "height": crop.shape[0]},
        "hands": [{"landmarks": hand["landmarks"]}],
        "objects": [{"centroid": [100, 60]}],
    }
    assert error_of(client.post("/predict", json=body)) == (422, "invalid_coordinates")


@pytest.mark.timeout(120)
def test_images_waiting_to_be_decoded_are_bounded_and_a_late_one_is_not_run(annotations) -> None:  # type: ignore[no-untyped-def]
    """While the decode thread is busy (a job holding it here), one image waits
    (MMITF_MAX_IMAGE_QUEUE=1) and the next is a 503 with Retry-After; an image whose deadline
    passed while it waited is a 504, neither decoded nor shown to the hand models."""
    with TestClient(create_app(settings(max_image_queue=1, decode_threads=1))) as c:
        state = c.app.state.service  # type: ignore[attr-defined]
        hands, line = state.hands, state.pipeline.decoding
        runs: list[int] = []
        real = hands.find

        async def counted(*args, **kwargs):  # type: ignore[no-untyped-def]
            runs.append(1)
            return await real(*args, **kwargs)

        hands.find = counted
        answers: dict[str, Any] = {}

        def send(name: str, **kw: Any) -> None:
            answers[name] = multipart(c, "frame1.jpg", annotations, **kw)

        free = busy(line)
        first = threading.Thread(target=send, args=("first",))
        first.start()
        until_waiting(line)
        r = multipart(c, "frame1.jpg", annotations)  # one too many
        assert error_of(r) == (503, "queue_full") and r.headers["retry-after"]
        assert "MMITF_MAX_IMAGE_QUEUE" in r.text
        free.set()
        first.join()
        assert answers["first"].status_code == 200 and runs == [1]

        free = busy(line)
        late = threading.Thread(target=lambda: answers.update(late=c.post(
            "/predict", headers={"x-request-deadline-ms": "50"},
            files={"image": ("f.jpg", (TABLETOP / "frame1.jpg").read_bytes(), "image/jpeg")},
            data={"objects": "[]"})))  # fmt: skip
        late.start()
        until_waiting(line)
        time.sleep(0.2)  # its deadline passes while it waits
        free.set()
        late.join()
        assert error_of(answers["late"]) == (504, "deadline_exceeded")
        assert "while it waited for image decoding" in answers["late"].text
        assert runs == [1]  # the hand models never saw it


def test_multipart_options_and_baseline(client, annotations) -> None:  # type: ignore[no-untyped-def]
    out = multipart(client, "frame1.jpg", annotations, top_k="1", model="baseline").json()
    assert out["model"]["name"] == "baseline" and len(out["hands"][0]["ranking"]) == 1
    assert out["hands"][0]["target"]["label"] == "red"


def test_multipart_objects_may_come_as_a_file_part(client, annotations) -> None:  # type: ignore[no-untyped-def]
    """`curl -F objects=@objects.json` sends the objects as a file: it is read like the field."""
    objects = [{"label": o["label"], "box": o["box"]} for o in annotations["frame1.jpg"]["objects"]]
    files = {
        "image": ("frame1.jpg", (TABLETOP / "frame1.jpg").read_bytes(), "image/jpeg"),
        "objects": ("objects.json", json.dumps(objects).encode(), "application/json"),
    }
    r = client.post("/predict", files=files)
    assert r.status_code == 200, r.text
    assert r.json()["hands"][0]["target"]["label"] == "red"
    # a fifth file is one too many (image, objects, camera and depth are four)
    extra = {k: ("x", b"x", "image/jpeg") for k in ("camera", "depth", "extra")}
    assert error_of(client.post("/predict", files={**files, **extra})) == (400, "bad_request")
    # a file part that is not UTF-8 is bad JSON, not a 500
    files = {"image": files["image"], "objects": ("objects.json", b"\xff\xfe[]", "text/plain")}
    r = client.post("/predict", files=files)
    assert error_of(r) == (400, "bad_request") and "objects field" in r.text, r.text


def test_multipart_refuses_unknown_and_repeated_fields(client, annotations) -> None:  # type: ignore[no-untyped-def]
    """As the JSON body refuses unknown keys: a misspelt `objects` would run the detector (or
    ask for objects that were sent), and a second image would go unanswered."""
    objects = json.dumps([{"label": o["label"], "box": o["box"]}
                          for o in annotations["frame1.jpg"]["objects"]])  # fmt: skip
    image = ("frame1.jpg", (TABLETOP / "frame1.jpg").read_bytes(), "image/jpeg")
    r = client.post("/predict", files={"image": image}, data={"objcts": objects})
    assert error_of(r) == (422, "invalid_input") and "'objcts'" in r.text, r.text
    r = client.post(
        "/predict", files=[("image", image), ("image", image)], data={"objects": objects}
    )
    assert error_of(r) == (422, "invalid_input") and "2 `image` fields" in r.text, r.text
    r = client.post(
        "/predict", files={"image": image}, data={"objects": objects, "top_k": ["1", "2"]}
    )
    assert error_of(r) == (422, "invalid_input") and "`top_k`" in r.text, r.text
    r = client.post("/predict", files={"image": image}, data={"objects": objects})
    assert r.status_code == 200, r.text
    body = client.get("/openapi.json").json()["paths"]["/predict"]["post"]["requestBody"]
    form = body["content"]["multipart/form-data"]["schema"]
    assert set(form["properties"]) == set(FORM_FIELDS) and form["additionalProperties"] is False


def test_a_raw_image_without_objects_says_to_send_them(client, annotations) -> None:  # type: ignore[no-untyped-def]
    r = client.post("/predict", content=(TABLETOP / "frame1.jpg").read_bytes(),
                    headers={"content-type": "image/jpeg"})  # fmt: skip
    assert error_of(r) == (422, "objects_required")
    assert "objects" in r.json()["error"]["message"]


def test_a_frame_whose_answer_fails_midway_is_not_answered_twice(annotations) -> None:  # type: ignore[no-untyped-def]
    """A send that fails once a frame's answer has started (the connection broke) reaches the
    server as it is: no error answer is started after it."""
    objects = json.dumps([{"label": o["label"], "box": o["box"]}
                          for o in annotations["frame1.jpg"]["objects"]])  # fmt: skip
    image = ("frame1.jpg", (TABLETOP / "frame1.jpg").read_bytes(), "image/jpeg")
    app = create_app(settings())

    async def breaking(scope, receive, send):  # type: ignore[no-untyped-def]
        async def send_until_the_body(message):  # type: ignore[no-untyped-def]
            if scope.get("path") == "/predict" and message["type"] == "http.response.body":
                raise OSError("the connection broke")
            await send(message)

        await app(scope, receive, send_until_the_body)

    with TestClient(breaking) as c, pytest.raises(OSError, match="the connection broke"):
        c.post("/predict", files={"image": image}, data={"objects": objects})


def test_an_http_exception_from_a_frame_is_answered_in_the_error_shape(  # type: ignore[no-untyped-def]
    annotations, monkeypatch
) -> None:
    """Starlette's HTTPException raised while a frame is served gets its own status, headers
    and the error shape (nothing raises one there today)."""
    from starlette.exceptions import HTTPException

    from app.http import predict

    async def teapot(*_args):  # type: ignore[no-untyped-def]
        raise HTTPException(418, "a teapot", headers={"X-Teapot": "yes"})

    monkeypatch.setattr(predict, "_frame", teapot)
    image = ("frame1.jpg", (TABLETOP / "frame1.jpg").read_bytes(), "image/jpeg")
    with TestClient(create_app(settings())) as c:
        r = c.post("/predict", files={"image": image}, data={"objects": "[]"})
        assert error_of(r) == (418, "http_error") and r.headers["x-teapot"] == "yes"
        assert r.json()["error"]["message"] == "a teapot"
        assert r.headers["x-request-id"] == r.json()["error"]["request_id"]


def png_header(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width`` x ``height`` pixels (with no pixels behind it)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = struct.pack(">I", zlib.crc32(kind + data))
        return struct.pack(">I", len(data)) + kind + data + crc

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IEND", b"")


def test_the_pixel_limit_stays_under_what_opencv_decodes() -> None:
    from pydantic import ValidationError

    from app.vision.decode import MAX_PIXELS_CAP

    assert MAX_PIXELS_CAP < 2**30
    with pytest.raises(ValidationError, match="max_image_pixels"):
        Settings(max_image_pixels=MAX_PIXELS_CAP + 1)


def test_bad_images_get_a_clear_4xx(client) -> None:  # type: ignore[no-untyped-def]
    def send(data: bytes, kind: str = "image/jpeg"):  # type: ignore[no-untyped-def]
        return client.post("/predict", files={"image": ("x", data, kind)}, data={"objects": "[]"})

    assert error_of(send(b"not an image at all")) == (422, "invalid_image")
    assert error_of(send(b"")) == (422, "invalid_image")
    need(TABLETOP)
    whole = (TABLETOP / "frame1.jpg").read_bytes()
    r = send(whole[: len(whole) // 2])
    assert error_of(r) == (422, "invalid_image") and "truncated" in r.text
    # a camera's maker trailer after the end marker (a Samsung's: 184 bytes) is not the image
    r = send(whole + (b"\0" * 16 + b"SEFH" + bytes(range(256)))[:196] + b"SEFT")
    assert r.status_code == 200, r.text
    r = send(png_of(2000, 1500), "image/png")  # 3 MP > the fixture's 2 MP limit
    assert error_of(r) == (413, "image_too_large") and "MMITF_MAX_IMAGE_PIXELS" in r.text
    r = send(png_header(100_000, 100_000), "image/png")  # over what Pillow opens: was a 500
    assert error_of(r) == (413, "image_too_large") and "MMITF_MAX_IMAGE_SIDE" in r.text
    gif = io.BytesIO()
    from PIL import Image

    Image.new("RGB", (8, 8)).save(gif, format="GIF")
    assert error_of(send(gif.getvalue(), "image/gif"))[0] == 415
    r = client.post("/predict", files={"image": ("x", whole, "image/jpeg")},
                    data={"objects": "[{\"label\": 1"})  # fmt: skip
    assert error_of(r) == (400, "bad_request")
    r = client.post("/predict", files={"image": ("x", whole, "image/jpeg")},
                    data={"objects": "[{\"centroid\": [1]}]"})  # fmt: skip
    assert error_of(r) == (422, "invalid_input")
    r = client.post("/predict", data={"objects": "[]"}, files={"other": ("x", b"1", "text/plain")})
    assert error_of(r) == (422, "image_required")


def test_annotate_returns_the_frame_with_the_answer_drawn(client, annotations) -> None:  # type: ignore[no-untyped-def]
    import cv2

    frame = "frame1.jpg"
    notes = annotations[frame]
    r = multipart(client, frame, annotations)
    answer = r.json()
    r = client.post("/predict?annotate=true",
                    files={"image": (frame, (TABLETOP / frame).read_bytes(), "image/jpeg")},
                    data={"objects": json.dumps([{"label": o["label"], "box": o["box"]}
                                                 for o in notes["objects"]])})  # fmt: skip
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    drawn = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    original = cv2.imread(str(TABLETOP / frame))
    assert drawn.shape == original.shape
    hands = json.loads(r.headers["x-mmitf-hands"])
    target = answer["hands"][0]["target"]
    assert hands[0]["pointing"] and hands[0]["target"]["label"] == target["label"] == "red"
    # the target's box is drawn in the target colour (BGR here), the rest of the frame untouched
    x0, y0, x1, _ = (round(v) for v in answer["objects"][target["index"]]["box"])
    edge = drawn[y0, x0 + 5 : x1 - 5].astype(int)
    assert np.abs(edge - [60, 60, 255]).max(axis=1).min() < 60
    corner = (slice(0, 40), slice(660, 700))
    assert np.abs(drawn[corner].astype(int) - original[corner].astype(int)).mean() < 4
    # any label survives the header (ASCII-escaped JSON)
    labelled = [{"label": "tasse à café ☕", "box": o["box"]} for o in notes["objects"]]
    r = client.post("/predict?annotate=true",
                    files={"image": (frame, (TABLETOP / frame).read_bytes(), "image/jpeg")},
                    data={"objects": json.dumps(labelled)})  # fmt: skip
    assert r.status_code == 200
    assert json.loads(r.headers["x-mmitf-hands"])[0]["target"]["label"] == "tasse à café ☕"
    # Accept: image/jpeg asks for the same; a keypoints body cannot be drawn
    r = client.post("/predict", content=(TABLETOP / frame).read_bytes(),
                    headers={"content-type": "image/jpeg", "accept": "image/jpeg"})  # fmt: skip
    assert error_of(r) == (422, "objects_required")
    r = client.post("/predict?annotate=true", json=body())
    assert error_of(r) == (422, "annotate_needs_image")


def test_the_default_model_is_the_manifest_s_unless_set(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import shutil

    assert DEFAULT_MODEL != "mmitf2"
    with TestClient(create_app(settings(default_model="mmitf2"))) as c:
        assert c.get("/info").json()["default_model"] == "mmitf2"
        assert c.post("/predict", json=body()).json()["model"]["name"] == "mmitf2"
        named = c.post("/predict", json=body(model=DEFAULT_MODEL)).json()
        assert named["model"]["name"] == DEFAULT_MODEL
    # a manifest whose default is not among its files: the start fails and says what to set
    for f in WEIGHTS.iterdir():
        if f.is_file():
            shutil.copy(f, tmp_path / f.name)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["default"] = "mmitf3-hand"
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with (
        pytest.raises(RuntimeError, match="MMITF_DEFAULT_MODEL"),
        TestClient(create_app(Settings(weights_dir=tmp_path))),
    ):
        pass
    with TestClient(create_app(Settings(weights_dir=tmp_path, default_model="mmitf2"))) as c:
        assert c.get("/info").json()["default_model"] == "mmitf2"


@pytest.mark.parametrize(
    "raw",
    ["mug", "mug, red cube", "\tmug ,bowl\t", "a" * 64, ",".join("q" * 32), "mug\n", "x,\u00a0",
     "", " ", "mug,", ",mug", "mug,,bowl", "a" * 65, ",".join("q" * 33), "a, \t ,b"],
)  # fmt: skip
def test_the_queries_pattern_is_exactly_what_the_route_accepts(raw: str) -> None:
    """The OpenAPI document's pattern for ``queries`` and the route's split agree on every
    string, so a fuzzer that follows the document meets no surprise either way."""
    import re

    from app.errors import InvalidInput
    from app.http.predict import _queries
    from app.schemas.requests import QUERIES_PATTERN

    by_pattern = re.fullmatch(QUERIES_PATTERN, raw) is not None
    try:
        _queries(raw)
        by_route = True
    except InvalidInput:
        by_route = False
    assert by_pattern == by_route
