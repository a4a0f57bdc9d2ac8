"""The 3D answers over the service's transports, in process (``app/depth/space.py``): a
simulated RGB-D frame as a controller sends it (keypoints and a depth PNG, ``mmitf rgbd``), a
frame of pixels with depth over ``POST /predict``, the websocket and the image model over V2;
each bad depth or camera a clear 4xx that changes nothing else. (gRPC: ``tests/test_grpc.py``.)"""

from __future__ import annotations

import json
import math
from typing import Any

import cv2
import numpy as np
import pytest

from .helpers import TO_ROBOT, depth_frame, error_of, png16


@pytest.fixture(scope="module")
def rgbd() -> tuple[dict[str, Any], bytes, dict[str, Any]]:
    """Held-out simulated scene 8003's first frame: one hand points at object 4, 1.1 m away."""
    from model_export.rgbd import as_request, frame_of

    return as_request(frame_of(8003, 0))


def _keypoints(client: Any, request: dict[str, Any], depth: bytes | None = None) -> Any:
    files: dict[str, Any] = {"keypoints": ("k.json", json.dumps(request), "application/json")}
    if depth is not None:
        files["depth"] = ("depth.png", depth, "image/png")
    return client.post("/predict", files=files)


def _angle(a: Any, b: Any) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    cos = a @ b / np.linalg.norm(a) / np.linalg.norm(b)
    return math.degrees(math.acos(float(np.clip(cos, -1, 1))))


def test_a_controllers_keypoints_and_depth_answer_in_the_robots_frame(client, rgbd) -> None:  # type: ignore[no-untyped-def]
    request, png, truth = rgbd
    r = _keypoints(client, request, png)
    assert r.status_code == 200, r.text
    a = r.json()
    assert a["space"]["frame"] == "robot" and a["space"]["depth"] is True
    table = a["space"]["table"]
    assert table["source"] == "fitted" and abs(table["point"][2]) < 0.01  # robot z = 0
    assert _angle(table["normal"], [0, 0, 1]) < 1
    (hand,), (true_hand,) = a["hands"], truth["hands"]
    space = hand["space"]
    assert space["placed_by"] == "depth" and space["reason"] is None
    assert _angle(space["ray"]["direction"], true_hand["ray"]["direction"]) < 6
    assert np.linalg.norm(np.subtract(space["ray"]["origin"], true_hand["ray"]["origin"])) < 0.03
    place = np.asarray(space["pointed_place"]["point"])
    assert np.linalg.norm(place - true_hand["pointed_place"]) < 0.04
    assert space["pointed_place"]["across_m"] > 0 and len(space["landmarks"]) == 21
    errors = [np.linalg.norm(np.subtract(o["position"], t)) for o, t in
              zip(a["objects"], truth["objects"], strict=True) if t is not None]  # fmt: skip
    assert np.median(errors) < 0.03
    assert all(o["position_source"] == "depth" for o in a["objects"])
    assert all(x["angle_deg"] is not None for x in hand["ranking"])
    # the ranking stays MM-ITF's: the same with and without the 3D side
    plain = {k: v for k, v in json.loads(json.dumps(request)).items() if k != "camera"}
    for h in plain["hands"]:
        del h["world_landmarks"]
    b = client.post("/predict", json=plain).json()
    assert "space" not in b and "space" not in b["hands"][0]
    assert [x["index"] for x in b["hands"][0]["ranking"]] == [x["index"] for x in hand["ranking"]]
    assert hand["target"]["index"] == true_hand["target"] == b["hands"][0]["target"]["index"]


def test_without_depth_the_shape_and_the_clients_table_place_the_hand(client, rgbd) -> None:  # type: ignore[no-untyped-def]
    request, _, truth = rgbd
    r = client.post("/predict", json=request)  # the camera, no depth
    assert r.status_code == 200, r.text
    space = r.json()["hands"][0]["space"]
    assert space["placed_by"] == "pixels" and space["ray"] is not None
    assert space["pointed_place"] is None and "no depth" in space["reason"]
    assert r.json()["space"]["table_reason"].startswith("no depth frame")
    table = {"normal": [0, 0, 1], "point": [0, 0, 0]}
    with_table = {**request, "camera": {**request["camera"], "table": table}}
    space = client.post("/predict", json=with_table).json()["hands"][0]["space"]
    assert space["pointed_place"] is not None and space["reason"] is None
    miss = np.linalg.norm(np.subtract(space["pointed_place"]["point"],
                                      truth["hands"][0]["pointed_place"]))  # fmt: skip
    assert miss < 0.25  # placed by its size alone: about a tenth of the distance
    # pixels alone and no depth: no ray, and why
    bare = json.loads(json.dumps(request))
    del bare["hands"][0]["world_landmarks"]
    space = client.post("/predict", json=bare).json()["hands"][0]["space"]
    assert space["ray"] is None and "world_landmarks" in space["reason"]


def test_objects_given_by_their_position_alone_are_projected(client, rgbd) -> None:  # type: ignore[no-untyped-def]
    request, png, truth = rgbd
    objects = [{"label": o["label"], "position": t}
               for o, t in zip(request["objects"], truth["objects"], strict=True)]  # fmt: skip
    r = _keypoints(client, {**request, "objects": objects}, png)
    assert r.status_code == 200, r.text
    a = r.json()
    for given, out in zip(request["objects"], a["objects"], strict=True):
        x0, y0, x1, y1 = given["box"]  # the centre's projection lies inside the object's box
        assert x0 - 3 <= out["centroid"][0] <= x1 + 3 and y0 - 3 <= out["centroid"][1] <= y1 + 3
        assert out["position_source"] == "client" and out["box"] is None
    assert a["hands"][0]["target"]["index"] == truth["hands"][0]["target"]
    # without the camera a position cannot be put on the image
    plain = {k: v for k, v in request.items() if k != "camera"}
    assert error_of(client.post("/predict", json={**plain, "objects": objects})) == (
        422, "camera_required")  # fmt: skip
    behind = [{"position": [0.0, 0.0, 5.0]}]  # above the camera, out of its view
    assert error_of(client.post("/predict", json={**request, "objects": behind})) == (
        422, "invalid_coordinates")  # fmt: skip


def _scaled_shape(request: dict[str, Any], times: float) -> dict[str, Any]:
    hand = request["hands"][0]
    shape = (np.array(hand["world_landmarks"]) * times).tolist()
    return {**request, "hands": [{**hand, "world_landmarks": shape}]}


@pytest.mark.parametrize(
    ("change", "status", "code", "says"),
    [
        (lambda r, d: (r, d[:, :-1]), 422, "invalid_depth", "aligned"),
        (lambda r, d: (r, (d // 256).astype(np.uint8)), 422, "invalid_depth", "16-bit"),
        (lambda r, d: (r, np.zeros_like(d)), 422, "invalid_depth", "no reading"),
        (lambda r, d: (r, b"not a png"), 422, "invalid_depth", "16-bit PNG"),
        (lambda r, d: ({**r, "camera": {**r["camera"], "cx": 900.0}}, d), 422,
         "invalid_camera", "principal point"),
        (lambda r, d: ({**r, "camera": {**r["camera"], "to_robot": (2 * TO_ROBOT).tolist()}}, d),
         422, "invalid_camera", "last row"),
        (lambda r, d: ({**r, "camera": {**r["camera"],
                                        "to_robot": np.diag([1, 1, 2, 1.0]).tolist()}}, d),
         422, "invalid_camera", "rigid"),
        (lambda r, d: ({**r, "camera": {**r["camera"], "distortion": [0.1, 0.2, 0.3]}}, d), 422,
         "invalid_camera", "4 or 5"),
        (lambda r, d: ({**r, "camera": {**r["camera"], "fx": -1.0}}, d), 422,
         "invalid_camera", "focal"),
        (lambda r, d: ({**r, "camera": {**r["camera"], "fy": 1e-12}}, d), 422,
         "invalid_camera", "pixels"),
        (lambda r, d: ({**r, "camera": {**r["camera"], "to_robot": [[1, 0, 0, 1e6], [0, 1, 0, 0],
                                                                   [0, 0, 1, 0], [0, 0, 0, 1]]}},
                       d), 422, "invalid_camera", "metres"),
        (lambda r, d: (_scaled_shape(r, 100), d), 422, "invalid_landmarks", "metres"),
        (lambda r, d: ({**r, "camera": {**r["camera"], "table": {"normal": [0, 0, 1],
                                                                 "point": [0, 0, 1e4]}}}, d),
         422, "invalid_camera", "metres"),
        (lambda r, d: ({**r, "camera": {**r["camera"], "depth_scale": 0}}, d), 422,
         "invalid_input", "depth_scale"),
        (lambda r, d: ({**r, "camera": {**r["camera"], "table": {"normal": [0, 0, 0],
                                                                 "point": [0, 0, 0]}}}, d),
         422, "invalid_camera", "normal"),
        (lambda r, d: ({k: v for k, v in r.items() if k != "camera"}, d), 422,
         "camera_required", "camera"),
    ],
)  # fmt: skip
def test_bad_depth_or_camera_gets_a_clear_4xx(client, rgbd, change, status, code, says) -> None:  # type: ignore[no-untyped-def]
    request, png, _ = rgbd
    depth = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    req, bad = change(json.loads(json.dumps(request)), depth)
    r = _keypoints(client, req, bad if isinstance(bad, bytes) else png16(bad))
    assert error_of(r) == (status, code) and says in r.json()["error"]["message"], r.text
    assert _keypoints(client, request, png).status_code == 200  # nothing else changed


@pytest.fixture(scope="module")
def frame() -> dict[str, Any]:
    return depth_frame()


def test_a_frame_with_depth_answers_in_3d_over_post_predict(client, frame) -> None:  # type: ignore[no-untyped-def]
    files = {"image": ("f.png", frame["image"], "image/png"),
             "objects": ("o.json", frame["objects"], "application/json"),
             "camera": ("c.json", frame["camera"], "application/json"),
             "depth": ("d.png", frame["depth"], "image/png")}  # fmt: skip
    r = client.post("/predict", files=files)
    assert r.status_code == 200, r.text
    a = r.json()
    (hand,) = a["hands"]
    space = hand["space"]
    assert space["placed_by"] == "depth" and space["ray"] is not None, space
    assert hand["target"]["label"] == "red"
    assert a["space"]["table"]["source"] == "fitted"
    assert abs(a["space"]["table"]["point"][2]) < 0.01
    tip = np.asarray(space["ray"]["origin"])
    assert 0.03 < tip[2] < 0.3  # the hand 0.25 m nearer the camera than the table: above it
    assert all(o["position"] is not None and abs(o["position"][2]) < 0.05 for o in a["objects"])
    assert a["timings_ms"]["space"] > 0
    # depth without a camera, and a camera without depth
    no_camera = {k: v for k, v in files.items() if k != "camera"}
    assert error_of(client.post("/predict", files=no_camera)) == (422, "camera_required")
    no_depth = {k: v for k, v in files.items() if k != "depth"}
    b = client.post("/predict", files=no_depth).json()
    assert b["space"]["depth"] is False and b["hands"][0]["space"]["placed_by"] == "pixels"
    bad = {**files, "camera": ("c.json", "{", "application/json")}
    assert error_of(client.post("/predict", files=bad)) == (400, "bad_request")
    bad = {**files, "camera": ("c.json", '{"fx": 1}', "application/json")}
    assert error_of(client.post("/predict", files=bad)) == (422, "invalid_camera")
    both = {"keypoints": ("k.json", "{}", "application/json"), "image": files["image"]}
    r = client.post("/predict", files=both)
    assert error_of(r) == (422, "invalid_input") and "depth alone" in r.text


def test_the_websocket_takes_a_camera_once_and_depth_beside_each_frame(client, frame) -> None:  # type: ignore[no-untyped-def]
    objects = json.loads(frame["objects"])
    image, depth = frame["image"], frame["depth"]
    message = b"RGBD" + len(image).to_bytes(4, "big") + image + depth
    with client.websocket_connect("/stream") as ws:
        ws.send_text(json.dumps({"type": "objects", "objects": objects}))
        ws.send_bytes(message)  # no camera yet: depth cannot be used
        err = ws.receive_json()
        assert err["type"] == "error" and err["error"]["code"] == "camera_required", err
        ws.send_text(json.dumps({"type": "config", "camera": {"fx": 1, "fy": 1, "cx": 0}}))
        err = ws.receive_json()
        assert err["type"] == "error" and err["error"]["code"] == "invalid_camera", err
        ws.send_text(json.dumps({"type": "config", "camera": json.loads(frame["camera"])}))
        ws.send_bytes(message)
        out = ws.receive_json()
        assert out["type"] == "prediction", out
        assert out["space"]["depth"] is True and out["hands"][0]["space"]["ray"] is not None
        ws.send_bytes(b"RGBD" + (10**6).to_bytes(4, "big") + image)  # a length past the end
        err = ws.receive_json()
        assert err["error"]["code"] == "invalid_depth" and "RGBD" in err["error"]["message"]
        ws.send_bytes(image)  # the colour frame alone: the camera still answers in metres
        out = ws.receive_json()
        assert out["type"] == "prediction" and out["space"]["depth"] is False


def _v2_inputs(frame: dict[str, Any], depth: str) -> list[Any]:
    import tritonclient.http as thttp

    objects = json.loads(frame["objects"])

    def tensor(name: str, value: np.ndarray[Any, Any], datatype: str) -> Any:
        t = thttp.InferInput(name, list(value.shape), datatype)
        t.set_data_from_numpy(value, binary_data=True)
        return t

    out = [
        tensor("image", np.array([frame["image"]], dtype=object), "BYTES"),
        tensor("boxes", np.array([o["box"] for o in objects], np.float32), "FP32"),
        tensor("camera", np.array([frame["camera"].encode()], dtype=object), "BYTES"),
    ]
    if depth == "depth":
        z = frame["metres"].copy()
        z[z == 0] = np.nan  # NaN is no reading, as 0 is
        out.append(tensor("depth", z, "FP32"))
    else:
        out.append(tensor("depth_png", np.array([frame["depth"]], dtype=object), "BYTES"))
    return out


@pytest.mark.parametrize("depth", ["depth", "depth_png"])
def test_the_image_model_takes_depth_as_metres_or_a_png(client, frame, depth: str) -> None:  # type: ignore[no-untyped-def]
    """V2 over HTTP, in Triton's client's own binary encoding: the rays, places and positions
    outputs are the answer's."""
    import tritonclient.http as thttp

    body, json_size = thttp.InferenceServerClient.generate_request_body(_v2_inputs(frame, depth))
    r = client.post("/v2/models/mmitf3-gated-image/infer", content=body,
                    headers={"Inference-Header-Content-Length": str(json_size),
                             "Content-Type": "application/octet-stream"})  # fmt: skip
    assert r.status_code == 200, r.text
    size = r.headers.get("Inference-Header-Content-Length")
    result = thttp.InferenceServerClient.parse_response_body(
        r.content, header_length=None if size is None else int(size)
    )
    answer = json.loads(result.as_numpy("answer")[0])
    space = answer["hands"][0]["space"]
    assert space["placed_by"] == "depth"
    rays, places = result.as_numpy("rays"), result.as_numpy("places")
    np.testing.assert_allclose(rays[0], [*space["ray"]["origin"], *space["ray"]["direction"]],
                               atol=1e-5)  # fmt: skip
    if space["pointed_place"] is not None:
        np.testing.assert_allclose(places[0], space["pointed_place"]["point"], atol=1e-5)
    positions = result.as_numpy("positions")
    np.testing.assert_allclose(positions, [o["position"] for o in answer["objects"]], atol=1e-5)
    # a depth of the wrong size, and both kinds at once
    inputs = _v2_inputs(frame, depth)
    if depth == "depth":
        small = thttp.InferInput("depth", [10, 10], "FP32")
        small.set_data_from_numpy(np.ones((10, 10), np.float32), binary_data=True)
        inputs[-1] = small
        want = (422, "aligned to the colour frame")
    else:
        inputs += _v2_inputs(frame, "depth")[-1:]
        want = (400, "not both")
    body, json_size = thttp.InferenceServerClient.generate_request_body(inputs)
    r = client.post("/v2/models/mmitf3-gated-image/infer", content=body,
                    headers={"Inference-Header-Content-Length": str(json_size)})  # fmt: skip
    assert r.status_code == want[0] and want[1] in r.json()["error"], r.text  # the protocol's


def test_the_image_model_takes_objects_by_their_positions_alone(client, frame) -> None:  # type: ignore[no-untyped-def]
    """V2's ``positions`` without pixels: each object is where the camera projects it."""
    import tritonclient.http as thttp

    first = client.post("/predict", files={
        "image": ("f.png", frame["image"], "image/png"),
        "objects": ("o.json", frame["objects"], "application/json"),
        "camera": ("c.json", frame["camera"], "application/json"),
        "depth": ("d.png", frame["depth"], "image/png")}).json()  # fmt: skip
    at = np.array([o["position"] for o in first["objects"]], np.float32)
    inputs = [i for i in _v2_inputs(frame, "depth_png") if i.name() != "boxes"]
    where = thttp.InferInput("positions", list(at.shape), "FP32")
    where.set_data_from_numpy(at, binary_data=True)
    body, json_size = thttp.InferenceServerClient.generate_request_body([*inputs, where])
    r = client.post("/v2/models/mmitf3-gated-image/infer", content=body,
                    headers={"Inference-Header-Content-Length": str(json_size)})  # fmt: skip
    assert r.status_code == 200, r.text
    size = r.headers.get("Inference-Header-Content-Length")
    result = thttp.InferenceServerClient.parse_response_body(
        r.content, header_length=None if size is None else int(size)
    )
    answer = json.loads(result.as_numpy("answer")[0])
    assert [o["position_source"] for o in answer["objects"]] == ["client"] * len(at)
    for given, out in zip(first["objects"], answer["objects"], strict=True):
        x0, y0, x1, y1 = given["box"]  # each projected into its own box
        assert x0 <= out["centroid"][0] <= x1 and y0 <= out["centroid"][1] <= y1
    red = next(o["index"] for o in first["objects"] if o["label"] == "red")
    assert answer["hands"][0]["target"]["index"] == red  # V2 objects have no labels
    np.testing.assert_allclose(result.as_numpy("positions"), at, atol=1e-4)
