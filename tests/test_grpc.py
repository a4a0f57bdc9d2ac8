"""The Open Inference Protocol over gRPC (app/grpc/), as Triton's own client speaks it:
``tritonclient.grpc`` against a real ``mmitf serve`` with ``MMITF_GRPC_PORT``: metadata equal to
HTTP ``/v2``'s, inference equal to HTTP's for the graphs and the keypoints models, the protocol's
errors as status codes, keys, the health service and server reflection. The gRPC side's tensor
parsing is also checked in process, on the messages themselves."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import grpc
import httpx
import numpy as np
import pytest
import tritonclient.grpc as tgrpc
import tritonclient.http as thttp
from tritonclient.utils import InferenceServerException

from app.errors import BadRequest, InvalidInput
from app.grpc import health_pb2, reflection_pb2
from app.grpc import inference_pb2 as pb
from app.grpc import tensors as grpc_tensors
from app.openinference import KEYPOINTS_SIGNATURE

from .helpers import (
    SCENE,
    free_port,
    graph_inputs,
    keypoint_arrays,
    running_service,
    triton_inputs,
)

KEY = "grpc-test-key"


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    grpc_port = free_port()
    with running_service(
        tmp_path_factory.mktemp("grpc"), MMITF_GRPC_PORT=str(grpc_port), MMITF_LOG_LEVEL="warning"
    ) as (_, port):
        yield {
            "http": f"127.0.0.1:{port}",
            "grpc": f"127.0.0.1:{grpc_port}",
            "client": tgrpc.InferenceServerClient(url=f"127.0.0.1:{grpc_port}"),
            "http_client": thttp.InferenceServerClient(url=f"127.0.0.1:{port}"),
        }


def _names(url: str) -> list[str]:
    info = httpx.get(f"http://{url}/info", timeout=10).json()
    return [n for m in sorted(info["models"]) for n in (m, f"{m}-keypoints")]


@pytest.mark.system
def test_metadata_and_readiness_equal_http(service) -> None:  # type: ignore[no-untyped-def]
    client, http = service["client"], service["http_client"]
    assert client.is_server_live() and client.is_server_ready()
    assert client.get_server_metadata(as_json=True) == http.get_server_metadata()
    for name in _names(service["http"]):
        got = client.get_model_metadata(name, as_json=True)
        for t in [*got["inputs"], *got["outputs"]]:  # protobuf's JSON writes int64 as strings
            t["shape"] = [int(d) for d in t["shape"]]
        assert got == http.get_model_metadata(name), name
        assert client.is_model_ready(name)
        assert client.is_model_ready(name, got["versions"][0])
    assert not client.is_model_ready("mmitf3", "0000")
    assert not client.is_model_ready("no-such-model")


def _keypoints() -> list[Any]:
    """:data:`SCENE` as the keypoints model's inputs, for ``tritonclient.grpc``."""
    return triton_inputs(tgrpc.InferInput, keypoint_arrays())


@pytest.mark.system
def test_the_batch_sizes_are_counted_by_the_transport_a_request_came_by(service) -> None:  # type: ignore[no-untyped-def]
    """``mmitf_request_batch_size_hands{transport}``: a request of each transport is counted
    under its own (http, websocket, grpc), in the model's queue that served it."""
    import json
    import re

    from websockets.sync.client import connect

    def counts() -> dict[str, float]:
        text = httpx.get(f"http://{service['http']}/metrics", timeout=10).text
        found = re.findall(r'^mmitf_request_batch_size_hands_count\{model="mmitf3-gated",'
                           r'transport="(\w+)"\} (\S+)$', text, re.M)  # fmt: skip
        return {t: float(n) for t, n in found}

    before = counts()
    httpx.post(f"http://{service['http']}/predict", json=SCENE, timeout=10).raise_for_status()
    service["client"].infer("mmitf3-gated-keypoints", _keypoints())
    with connect(f"ws://{service['http']}/stream") as ws:
        ws.send(json.dumps(SCENE))
        assert json.loads(ws.recv(timeout=30))["type"] == "prediction"
    after = counts()
    assert {t: after[t] - before.get(t, 0.0) for t in after} == {
        "http": 1.0, "grpc": 1.0, "websocket": 1.0}  # fmt: skip


@pytest.mark.parametrize("model", ["mmitf3-hand-loc", "mmitf3-gated", "baseline"])
@pytest.mark.system
def test_keypoints_infer_equals_http(service, model: str) -> None:  # type: ignore[no-untyped-def]
    client, http = service["client"], service["http_client"]
    name = f"{model}-keypoints"
    got = client.infer(name, _keypoints(), request_id="robot-7")
    want = http.infer(name, triton_inputs(thttp.InferInput, keypoint_arrays(), binary_data=True))
    for out in ("scores", "probabilities"):
        np.testing.assert_allclose(got.as_numpy(out), want.as_numpy(out), rtol=1e-6, atol=1e-7)
        assert got.as_numpy(out).shape == (len(SCENE["hands"]), len(SCENE["objects"]) + 1)
    response = got.get_response()
    assert response.id == "robot-7" and response.model_name == name


@pytest.mark.parametrize("model", ["mmitf3-hand-loc", "mmitf2"])
@pytest.mark.system
def test_graph_infer_equals_http(service, model: str) -> None:  # type: ignore[no-untyped-def]
    client, http = service["client"], service["http_client"]
    meta = http.get_model_metadata(model)
    feeds = graph_inputs([t["name"] for t in meta["inputs"]])
    g_inputs, h_inputs = [], []
    for t in meta["inputs"]:
        a = feeds[t["name"]].astype(bool if t["datatype"] == "BOOL" else np.float32)
        for cls, bucket in ((tgrpc.InferInput, g_inputs), (thttp.InferInput, h_inputs)):
            i = cls(t["name"], list(a.shape), t["datatype"])
            i.set_data_from_numpy(a)
            bucket.append(i)
    got, want = client.infer(model, g_inputs), http.infer(model, h_inputs)
    assert {o.name for o in got.get_response().outputs} == {"scores", "logits"}
    for out in ("scores", "logits"):
        np.testing.assert_allclose(got.as_numpy(out), want.as_numpy(out), rtol=1e-6, atol=1e-7)


def _infer_call(url: str) -> Any:
    channel = grpc.insecure_channel(url)
    return channel.unary_unary(
        "/inference.GRPCInferenceService/ModelInfer",
        request_serializer=lambda m: m.SerializeToString(),
        response_deserializer=pb.ModelInferResponse.FromString,
    )


def _keypoints_request(change: Callable[[Any], Any] | None = None) -> Any:
    """A keypoints request in typed contents, ``change`` applied to it."""
    req = pb.ModelInferRequest(model_name="mmitf3-keypoints")
    for name, a in keypoint_arrays().items():
        dtype = "INT32" if a.dtype == np.int32 else "FP32"
        t = req.inputs.add(name=name, datatype=dtype, shape=list(a.shape))
        field = grpc_tensors.CONTENTS[dtype]
        getattr(t.contents, field).extend(a.ravel().tolist())
    if change is not None:
        change(req)
    return req


@pytest.mark.system
def test_typed_contents_answer_as_raw_ones(service) -> None:  # type: ignore[no-untyped-def]
    answer = _infer_call(service["grpc"])(_keypoints_request())
    raw = service["client"].infer("mmitf3-keypoints", _keypoints())
    scores = np.frombuffer(answer.raw_output_contents[0], dtype=np.float32).reshape(2, 4)
    np.testing.assert_array_equal(scores, raw.as_numpy("scores"))


def _reshape(tensor: Any, shape: list[int]) -> None:
    del tensor.shape[:]
    tensor.shape.extend(shape)


def _status(call: Any, request: Any, **kwargs: Any) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as info:
        call(request, **kwargs)
    return info.value.code(), info.value.details()


@pytest.mark.system
def test_protocol_errors_have_their_status_codes(service) -> None:  # type: ignore[no-untyped-def]
    call = _infer_call(service["grpc"])
    INVALID, NOT_FOUND = grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.NOT_FOUND

    def named(name: str) -> Any:
        return lambda r: setattr(r, "model_name", name)

    cases: list[tuple[Any, grpc.StatusCode, str]] = [
        (_keypoints_request(named("nope")), NOT_FOUND, "no model 'nope'"),
        (
            _keypoints_request(lambda r: setattr(r, "model_version", "0000")),
            NOT_FOUND,
            "not '0000'",
        ),
        (_keypoints_request(lambda r: r.inputs.pop()), INVALID, "missing input(s) image_size"),
        (
            _keypoints_request(lambda r: setattr(r.inputs[2], "datatype", "FP32")),
            INVALID,
            "is INT32",
        ),
        (
            _keypoints_request(lambda r: r.inputs[0].contents.fp32_contents.pop()),
            INVALID,
            "values in contents.fp32_contents",
        ),
        (
            _keypoints_request(
                lambda r: r.inputs[0].contents.fp32_contents.__setitem__(0, float("nan"))
            ),
            INVALID,
            "NaN",
        ),
        (
            _keypoints_request(lambda r: _reshape(r.inputs[1], [2, 3])),
            INVALID,
            "axis 1 is 3, must be 2",
        ),
        (
            _keypoints_request(lambda r: r.raw_input_contents.append(b"\0" * 4)),
            INVALID,
            "raw_input_contents for 3 inputs",
        ),
        (
            _keypoints_request(lambda r: r.outputs.add(name="logits")),
            INVALID,
            "'logits' is not an output",
        ),
        (pb.ModelInferRequest(model_name="mmitf3-keypoints"), INVALID, "no inputs"),
    ]
    for request, code, says in cases:
        got, details = _status(call, request)
        assert (got, True) == (code, says in details), (details, says)
    # a deadline that cannot be met: the request's own (1 µs: the service refuses it at once),
    # and the call's: 1 ms for a frame whose hands alone take several ms of CPU (a keypoints
    # call can be served inside the 1 ms that gRPC rounds a shorter deadline up to)
    timed = _keypoints_request(lambda r: setattr(r.parameters["timeout"], "int64_param", 1))
    got, details = _status(call, timed)
    assert got == grpc.StatusCode.DEADLINE_EXCEEDED and "deadline" in details, details
    with pytest.raises(InferenceServerException) as info:
        service["client"].infer("mmitf3-image", _frame_inputs(), client_timeout=0.001)
    assert info.value.status() == "StatusCode.DEADLINE_EXCEEDED", info.value.message()
    # over MMITF_MAX_BODY_BYTES (10 MiB): gRPC's own limit
    big = _keypoints_request()
    big.raw_input_contents.extend([b"\0" * (11 << 20)])
    got, _ = _status(call, big)
    assert got == grpc.StatusCode.RESOURCE_EXHAUSTED


def test_the_tensor_parse_checks_what_the_http_side_checks() -> None:
    """In process: the gRPC parse's refusals are the service's errors (400 and 422)."""
    ok = grpc_tensors.parse(_keypoints_request(), KEYPOINTS_SIGNATURE)
    assert ok.tensors["landmarks"].shape == (2, 21, 2) and ok.outputs == ["scores", "probabilities"]
    with pytest.raises(InvalidInput, match="NaN"):
        grpc_tensors.parse(
            _keypoints_request(
                lambda r: r.inputs[1].contents.fp32_contents.__setitem__(0, float("inf"))
            ),
            KEYPOINTS_SIGNATURE,
        )
    req = _keypoints_request()
    req.parameters["timeout"].int64_param = 2500
    assert grpc_tensors.parse(req, KEYPOINTS_SIGNATURE).timeout_ms == 2.5
    req.parameters["timeout"].string_param = "soon"
    with pytest.raises(BadRequest, match="timeout"):
        grpc_tensors.parse(req, KEYPOINTS_SIGNATURE)


@pytest.mark.system
def test_health_and_reflection(service) -> None:  # type: ignore[no-untyped-def]
    channel = grpc.insecure_channel(service["grpc"])
    check = channel.unary_unary(
        "/grpc.health.v1.Health/Check",
        request_serializer=lambda m: m.SerializeToString(),
        response_deserializer=health_pb2.HealthCheckResponse.FromString,
    )
    serving = health_pb2.HealthCheckResponse.SERVING
    assert check(health_pb2.HealthCheckRequest()).status == serving
    assert (
        check(health_pb2.HealthCheckRequest(service="inference.GRPCInferenceService")).status
        == serving
    )
    assert (
        _status(check, health_pb2.HealthCheckRequest(service="other"))[0]
        == grpc.StatusCode.NOT_FOUND
    )
    for version in ("v1alpha", "v1"):
        info = channel.stream_stream(
            f"/grpc.reflection.{version}.ServerReflection/ServerReflectionInfo",
            request_serializer=lambda m: m.SerializeToString(),
            response_deserializer=reflection_pb2.ServerReflectionResponse.FromString,
        )
        R = reflection_pb2.ServerReflectionRequest
        listed, found, missing = info(
            iter(
                [
                    R(list_services=""),
                    R(file_containing_symbol="inference.GRPCInferenceService"),
                    R(file_containing_symbol="no.Such"),
                ]
            )
        )
        names = {s.name for s in listed.list_services_response.service}
        assert {
            "inference.GRPCInferenceService",
            "grpc.health.v1.Health",
            f"grpc.reflection.{version}.ServerReflection",
        } <= names
        from google.protobuf import descriptor_pb2

        (raw,) = found.file_descriptor_response.file_descriptor_proto
        fd = descriptor_pb2.FileDescriptorProto.FromString(raw)
        assert fd.package == "inference"
        assert "ModelStreamInfer" in [m.name for m in fd.service[0].method]
        assert missing.error_response.error_code == grpc.StatusCode.NOT_FOUND.value[0]


@pytest.mark.system
def test_keys_are_the_http_sides(tmp_path: Path) -> None:
    grpc_port = free_port()
    with running_service(
        tmp_path, MMITF_GRPC_PORT=str(grpc_port), MMITF_API_KEYS=KEY, MMITF_LOG_LEVEL="warning"
    ):
        url = f"127.0.0.1:{grpc_port}"
        client = tgrpc.InferenceServerClient(url=url)
        with pytest.raises(InferenceServerException) as info:
            client.get_server_metadata()
        assert info.value.status() == "StatusCode.UNAUTHENTICATED"
        with pytest.raises(InferenceServerException):
            client.get_server_metadata(headers={"authorization": "Bearer wrong"})
        assert (
            client.get_server_metadata(headers={"authorization": f"Bearer {KEY}"}).name == "mmitf"
        )
        assert client.infer(
            "mmitf3-keypoints",
            _keypoints(),
            headers={"x-api-key": KEY},
        ).as_numpy("scores").shape == (2, 4)
        channel = grpc.insecure_channel(url)  # the health service stays open (MMITF_OPEN_PROBES)
        check = channel.unary_unary(
            "/grpc.health.v1.Health/Check",
            request_serializer=lambda m: m.SerializeToString(),
            response_deserializer=health_pb2.HealthCheckResponse.FromString,
        )
        assert (
            check(health_pb2.HealthCheckRequest()).status == health_pb2.HealthCheckResponse.SERVING
        )


def test_without_the_grpc_extra_the_default_port_is_off_and_a_chosen_one_stops_the_start(
    monkeypatch, caplog
) -> None:  # type: ignore[no-untyped-def]
    import sys

    from app.grpc.server import GrpcUnavailable, enabled
    from app.settings import Settings

    monkeypatch.setitem(sys.modules, "grpc", None)  # import grpc raises ModuleNotFoundError
    monkeypatch.delenv("MMITF_GRPC_PORT")
    assert Settings().grpc_port == 8001 and not enabled(Settings())
    assert "pip install 'mmitf[grpc]'" in caplog.text
    with pytest.raises(GrpcUnavailable, match=r"MMITF_GRPC_PORT=8002 needs the grpc extra"):
        enabled(Settings(grpc_port=8002))
    monkeypatch.setenv("MMITF_GRPC_PORT", "8003")
    with pytest.raises(GrpcUnavailable, match="MMITF_GRPC_PORT=0 to serve HTTP only"):
        enabled(Settings())
    assert not enabled(Settings(grpc_port=0))


def _image_inputs(module: Any, jpeg: bytes, objects: np.ndarray[Any, Any], kind: str) -> list[Any]:
    image = module.InferInput("image", [1], "BYTES")
    frame = np.array([jpeg], dtype=object)
    if module is thttp:
        image.set_data_from_numpy(frame, binary_data=True)
    else:
        image.set_data_from_numpy(frame)
    where = module.InferInput(kind, list(objects.shape), "FP32")
    where.set_data_from_numpy(objects)
    return [image, where]


@pytest.mark.parametrize("kind", ["boxes", "centroids"])
@pytest.mark.system
def test_the_image_model_answers_a_frame_as_predict_does(service, kind: str) -> None:  # type: ignore[no-untyped-def]
    """One JPEG and its objects, over gRPC and over HTTP /v2: the scores, probabilities,
    landmarks and handedness of ``POST /predict`` with that frame, and its whole answer."""
    import json

    from .helpers import TABLETOP, need

    need(TABLETOP)
    jpeg = (TABLETOP / "frame1.jpg").read_bytes()
    notes = json.loads((TABLETOP / "annotations.json").read_text())["frame1.jpg"]
    boxes = np.array([o["box"] for o in notes["objects"]], dtype=np.float32)
    objects = boxes if kind == "boxes" else (boxes[:, :2] + boxes[:, 2:]) / 2
    as_objects = [{"box": b} if kind == "boxes" else {"centroid": b} for b in objects.tolist()]
    r = httpx.post(f"http://{service['http']}/predict", files={"image": ("f.jpg", jpeg)},
                   data={"objects": json.dumps(as_objects)}, timeout=30)  # fmt: skip
    assert r.status_code == 200, r.text
    want = r.json()
    (hand,) = want["hands"]
    got_grpc = service["client"].infer(
        "mmitf3-gated-image", _image_inputs(tgrpc, jpeg, objects, kind)
    )
    got_http = service["http_client"].infer(
        "mmitf3-gated-image", _image_inputs(thttp, jpeg, objects, kind),
        outputs=[thttp.InferRequestedOutput(n, binary_data=True) for n in
                 ("scores", "probabilities", "landmarks", "handedness", "answer")],
    )  # fmt: skip
    for got in (got_grpc, got_http):
        scores = got.as_numpy("scores")
        assert scores.shape == (1, len(objects) + 1)
        by_index = {o["index"]: o["score"] for o in hand["ranking"]}
        np.testing.assert_allclose(
            scores[0], [*[by_index[i] for i in range(len(objects))], hand["no_object_score"]],
            rtol=1e-6, atol=1e-7,
        )  # fmt: skip
        np.testing.assert_allclose(got.as_numpy("landmarks")[0], hand["landmarks"], atol=1e-3)
        assert got.as_numpy("handedness").tolist() == [hand["handedness"].encode()]
        answer = json.loads(got.as_numpy("answer")[0])
        assert answer["hands"][0]["target"]["index"] == hand["target"]["index"]
        assert notes["objects"][hand["target"]["index"]]["label"] == "red"
    # no objects, and no detector installed: what POST /predict says
    only_image = _image_inputs(tgrpc, jpeg, objects, kind)[:1]
    with pytest.raises(InferenceServerException) as info:
        service["client"].infer("mmitf3-gated-image", only_image)
    assert info.value.status() == "StatusCode.INVALID_ARGUMENT"
    assert "objects" in info.value.message()


@pytest.mark.system
def test_image_model_errors(service) -> None:  # type: ignore[no-untyped-def]
    client = service["client"]
    objects = np.array([[100.0, 100.0]], dtype=np.float32)

    def status(inputs: list[Any]) -> tuple[str, str]:
        with pytest.raises(InferenceServerException) as info:
            client.infer("mmitf3-image", inputs)
        return info.value.status(), info.value.message()

    code, says = status(_image_inputs(tgrpc, b"not an image", objects, "centroids"))
    assert code == "StatusCode.INVALID_ARGUMENT" and "image" in says
    both = _image_inputs(tgrpc, b"x", objects, "centroids")
    boxes = tgrpc.InferInput("boxes", [1, 4], "FP32")
    boxes.set_data_from_numpy(np.array([[0, 0, 10, 10]], dtype=np.float32))
    code, says = status([*both, boxes])
    assert code == "StatusCode.INVALID_ARGUMENT" and "not both" in says
    two = tgrpc.InferInput("image", [2], "BYTES")
    two.set_data_from_numpy(np.array([b"a", b"b"], dtype=object))
    code, says = status([two])
    assert code == "StatusCode.INVALID_ARGUMENT" and "axis 0 is 2, must be 1" in says


def _frame_inputs() -> list[Any]:
    from bench.load import frame

    jpeg, objects = frame(640, 480)
    boxes = np.array([o["box"] for o in objects], dtype=np.float32)
    image = tgrpc.InferInput("image", [1], "BYTES")
    image.set_data_from_numpy(np.array([jpeg], dtype=object))
    where = tgrpc.InferInput("boxes", list(boxes.shape), "FP32")
    where.set_data_from_numpy(boxes)
    return [image, where]


def _collect(client: Any) -> list[tuple[Any, Any]]:
    import queue

    got: queue.Queue[tuple[Any, Any]] = queue.Queue()
    client.start_stream(callback=lambda result, error: got.put((result, error)))
    return got  # type: ignore[return-value]


@pytest.mark.timeout(120)
@pytest.mark.system
def test_a_stream_answers_300_frames_at_30_a_second_in_order(service) -> None:  # type: ignore[no-untyped-def]
    """One ModelStreamInfer call, 300 frames sent at 30 a second: every one answered in order or
    counted as superseded (``dropped``), each answer with its request's id and seq, and the
    stream's events (a steadily pointing hand is selected)."""
    import json
    import time

    client = tgrpc.InferenceServerClient(url=service["grpc"])
    got = _collect(client)
    inputs, start = _frame_inputs(), time.perf_counter()
    for i in range(300):
        client.async_stream_infer("mmitf3-gated-image", inputs, request_id=f"frame-{i}")
        time.sleep(max(0.0, start + (i + 1) / 30 - time.perf_counter()))
    deadline = time.monotonic() + 10
    answers: list[Any] = []
    while time.monotonic() < deadline:
        answers.append(got.get(timeout=10))
        ids = [r.get_response().parameters["seq"].int64_param for r, _ in answers]
        dropped = sum(r.get_response().parameters["dropped"].int64_param for r, _ in answers)
        if len(answers) + dropped >= 300:
            break
    client.stop_stream()
    assert all(e is None for _, e in answers), [e for _, e in answers if e is not None][:3]
    assert ids == sorted(set(ids)) and len(ids) + dropped == 300 and ids[-1] == 299
    assert [r.get_response().id for r, _ in answers] == [f"frame-{i}" for i in ids]
    assert all(r.as_numpy("scores").shape == (1, 4) for r, _ in answers)
    events = [e for r, _ in answers
              for e in json.loads(r.get_response().parameters["events"].string_param)]  # fmt: skip
    assert [e["event"] for e in events] == ["selected"]


@pytest.mark.system
def test_a_failed_request_on_a_stream_gets_its_error_and_the_stream_goes_on(service) -> None:  # type: ignore[no-untyped-def]
    client = tgrpc.InferenceServerClient(url=service["grpc"])
    got = _collect(client)
    client.async_stream_infer("no-such-model", _frame_inputs(), request_id="bad")
    client.async_stream_infer("mmitf3-keypoints", _keypoints(), request_id="good")
    first, second = got.get(timeout=30), got.get(timeout=30)
    client.stop_stream()
    assert first[0] is None and "no model 'no-such-model'" in first[1].message()
    assert second[1] is None and second[0].get_response().id == "good"
    assert second[0].as_numpy("scores").shape == (2, 4)


@pytest.mark.timeout(120)
@pytest.mark.system
def test_a_drain_ends_a_stream_with_unavailable(tmp_path: Path) -> None:
    import signal
    import time

    grpc_port = free_port()
    with running_service(tmp_path, MMITF_GRPC_PORT=str(grpc_port), MMITF_LOG_LEVEL="warning",
                         MMITF_DRAIN_S="3") as (proc, _):  # fmt: skip
        client = tgrpc.InferenceServerClient(url=f"127.0.0.1:{grpc_port}")
        got = _collect(client)
        client.async_stream_infer(
            "mmitf3-keypoints",
            _keypoints(),
            request_id="before",
        )
        result, error = got.get(timeout=30)
        assert error is None and result.get_response().id == "before"
        proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 20
        ended = None
        while ended is None and time.monotonic() < deadline:
            result, error = got.get(timeout=20)
            if error is not None:
                ended = error
        assert ended is not None and ended.status() == "StatusCode.UNAVAILABLE", ended
        assert "shutting down" in ended.message()
        assert proc.wait(30) == 0
        client.stop_stream()


@pytest.mark.timeout(120)
@pytest.mark.system
def test_streams_beyond_max_streams_are_refused_with_resource_exhausted(tmp_path: Path) -> None:
    """MMITF_MAX_STREAMS counts gRPC streams: the second of one allowed is refused with
    RESOURCE_EXHAUSTED, and one is taken again once the first has ended."""
    import contextlib
    import time

    grpc_port = free_port()
    with running_service(tmp_path, MMITF_GRPC_PORT=str(grpc_port), MMITF_MAX_STREAMS="1",
                         MMITF_LOG_LEVEL="warning"):  # fmt: skip
        url = f"127.0.0.1:{grpc_port}"
        first, second = (tgrpc.InferenceServerClient(url=url) for _ in range(2))
        got_first = _collect(first)
        first.async_stream_infer("mmitf3-keypoints", _keypoints(), request_id="one")
        assert got_first.get(timeout=30)[1] is None  # the first stream is open and served
        got_second = _collect(second)  # opened once the first holds the one place
        with contextlib.suppress(InferenceServerException):  # refused as it opened, maybe
            second.async_stream_infer(
                "mmitf3-keypoints",
                _keypoints(),
                request_id="two",
            )
        _, error = got_second.get(timeout=30)
        assert error is not None and error.status() == "StatusCode.RESOURCE_EXHAUSTED"
        assert "MMITF_MAX_STREAMS" in error.message()
        second.stop_stream()
        first.stop_stream()
        deadline = time.monotonic() + 10  # the first stream's place is given back as it ends
        while True:
            third = tgrpc.InferenceServerClient(url=url)
            got_third = _collect(third)
            with contextlib.suppress(InferenceServerException):
                third.async_stream_infer(
                    "mmitf3-keypoints",
                    _keypoints(),
                    request_id="three",
                )
            result, error = got_third.get(timeout=30)
            third.stop_stream()
            if error is None or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        assert error is None and result.get_response().id == "three"


def _depth_inputs(frame: dict[str, Any], camera: bool = True) -> list[Any]:
    import json

    boxes = np.array([o["box"] for o in json.loads(frame["objects"])], dtype=np.float32)
    named = {"image": np.array([frame["image"]], dtype=object), "boxes": boxes,
             "depth_png": np.array([frame["depth"]], dtype=object)}  # fmt: skip
    if camera:
        named["camera"] = np.array([frame["camera"].encode()], dtype=object)
    out = []
    for name, value in named.items():
        t = tgrpc.InferInput(name, list(value.shape), "BYTES" if value.dtype == object else "FP32")
        t.set_data_from_numpy(value)
        out.append(t)
    return out


@pytest.mark.system
def test_the_image_model_answers_in_metres_over_grpc_and_its_streams(service) -> None:  # type: ignore[no-untyped-def]
    """A frame with its camera and depth over gRPC: the rays, places and positions the answer
    holds; on a stream the camera is given once (a parameter), each frame bringing its depth."""
    import json

    from .helpers import depth_frame

    frame = depth_frame()
    got = service["client"].infer("mmitf3-gated-image", _depth_inputs(frame))
    answer = json.loads(got.as_numpy("answer")[0])
    space = answer["hands"][0]["space"]
    assert answer["space"]["frame"] == "robot" and space["placed_by"] == "depth"
    ray = [*space["ray"]["origin"], *space["ray"]["direction"]]
    np.testing.assert_allclose(got.as_numpy("rays")[0], ray, atol=1e-5)
    positions = [o["position"] for o in answer["objects"]]
    np.testing.assert_allclose(got.as_numpy("positions"), positions, atol=1e-5)
    with pytest.raises(InferenceServerException) as info:  # depth without its camera
        service["client"].infer("mmitf3-gated-image", _depth_inputs(frame, camera=False))
    assert info.value.status() == "StatusCode.INVALID_ARGUMENT" and "camera" in info.value.message()
    client = tgrpc.InferenceServerClient(url=service["grpc"])
    results = _collect(client)
    bare, camera = _depth_inputs(frame, camera=False), {"camera": frame["camera"]}
    client.async_stream_infer("mmitf3-gated-image", bare, request_id="first", parameters=camera)
    client.async_stream_infer("mmitf3-gated-image", bare, request_id="second")
    client.async_stream_infer("mmitf3-gated-image", [], request_id="bad",
                              parameters={"camera": '{"fx": 1}'})  # fmt: skip
    answers = [results.get(timeout=30) for _ in range(3)]
    client.stop_stream()
    served = [r for r, e in answers if e is None]
    assert [r.get_response().id for r in served] == ["first", "second"]
    for r in served:
        hand = json.loads(r.as_numpy("answer")[0])["hands"][0]
        assert hand["space"]["ray"] is not None
    (error,) = [e for _, e in answers if e is not None]
    assert "camera" in error.message()
