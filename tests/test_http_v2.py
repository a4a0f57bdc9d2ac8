"""The Open Inference Protocol (KServe V2), as Triton's own client speaks it: ``tritonclient[http]``
against a real ``mmitf serve`` (metadata, readiness, inference on the graphs and on the
keypoints models, equal to ``POST /predict``'s answers; the protocol's errors), and the
batching of many requests' tensors in one run."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import onnxruntime as ort
import pytest
import tritonclient.http as triton
from tritonclient.utils import InferenceServerException

from app.features import encode_batch
from app.inference.batches import TensorJob, tensor_batch
from app.inference.tensors import graph_signature
from app.main import openapi_spec

from .helpers import SCENE, WEIGHTS, graph_inputs, keypoint_arrays, running_service, triton_inputs


@pytest.fixture(scope="module")
def faults(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The service's fault control file (``app/inference/faults.py``): empty, no fault."""
    path = tmp_path_factory.mktemp("v2-faults") / "faults.json"
    path.write_text("")
    return path


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory, faults: Path) -> Iterator[tuple[str, Any]]:
    with running_service(tmp_path_factory.mktemp("v2"), MMITF_LOG_LEVEL="warning",
                         MMITF_TEST_FAULTS=str(faults)) as (_, port):  # fmt: skip
        url = f"127.0.0.1:{port}"
        yield url, triton.InferenceServerClient(url=url)


def predict(url: str, model: str) -> dict[str, Any]:
    r = httpx.post(f"http://{url}/predict", params={"model": model}, json=SCENE, timeout=10)
    assert r.status_code == 200, r.text
    body: dict[str, Any] = r.json()
    return body


def token_order(answer: dict[str, Any], field: str) -> np.ndarray[Any, Any]:
    """``/predict``'s per-hand ranking put back in the objects' order, then "not pointing"."""
    rows = []
    for hand in answer["hands"]:
        by_index = {o["index"]: o[field] for o in hand["ranking"]}
        none = hand["no_object_" + field]
        rows.append([by_index[i] for i in range(len(SCENE["objects"]))] + [none])
    return np.array(rows)


def _keypoints(binary: bool) -> list[Any]:
    """:data:`SCENE` as the keypoints model's inputs, for ``tritonclient.http``."""
    return triton_inputs(triton.InferInput, keypoint_arrays(), binary_data=binary)


@pytest.mark.system
def test_server_and_model_metadata_and_readiness(service) -> None:  # type: ignore[no-untyped-def]
    """Server metadata, liveness and readiness; every served model's graph and keypoints model
    listed with its version, ready, and its tensors named, typed and shaped as the graph has
    them."""
    url, client = service
    assert client.is_server_live() and client.is_server_ready()
    meta = client.get_server_metadata()
    assert meta["name"] == "mmitf" and "binary_tensor_data" in meta["extensions"]
    info = httpx.get(f"http://{url}/info", timeout=10).json()
    served = info["models"]
    assert "mmitf3-hand-loc" in served
    for name, m in served.items():
        graph = client.get_model_metadata(name)
        assert graph["versions"] == [m["version"]] and graph["platform"] == "onnxruntime_onnx"
        session = ort.InferenceSession(str(WEIGHTS / m["file"]), providers=["CPUExecutionProvider"])
        dtypes = {"tensor(float)": "FP32", "tensor(bool)": "BOOL"}
        for got, want in ((graph["inputs"], session.get_inputs()),
                          (graph["outputs"], session.get_outputs())):  # fmt: skip
            assert [t["name"] for t in got] == [a.name for a in want]
            assert [t["datatype"] for t in got] == [dtypes[a.type] for a in want]
            assert [t["shape"] for t in got] == [
                [d if isinstance(d, int) else -1 for d in a.shape] for a in want
            ]
        assert client.is_model_ready(name) and client.is_model_ready(name, m["version"])
        keypoints = client.get_model_metadata(f"{name}-keypoints", m["version"])
        assert [t["name"] for t in keypoints["inputs"]] == ["landmarks", "centroids", "image_size"]
        assert [t["name"] for t in keypoints["outputs"]] == ["scores", "probabilities"]
    assert not client.is_model_ready("mmitf3-hand-loc", "0000")  # no such version


@pytest.mark.parametrize("binary", [True, False], ids=["binary", "json"])
@pytest.mark.parametrize("model", ["mmitf3-hand-loc", "mmitf3", "baseline"])
@pytest.mark.system
def test_keypoints_model_answers_as_predict_does(service, model: str, binary: bool) -> None:  # type: ignore[no-untyped-def]
    """Two hands and three objects as a controller has them, in raw tensors or JSON: each hand's
    scores and probabilities equal ``/predict``'s (within float32)."""
    url, client = service
    outputs = [triton.InferRequestedOutput(n, binary_data=binary)
               for n in ("scores", "probabilities")]  # fmt: skip
    result = client.infer(
        f"{model}-keypoints",
        triton_inputs(triton.InferInput, keypoint_arrays(), binary_data=binary),
        outputs=outputs,
    )
    answer = predict(url, model)
    scores, probs = result.as_numpy("scores"), result.as_numpy("probabilities")
    assert scores.dtype == np.float32 and scores.shape == (2, 4)
    np.testing.assert_allclose(scores, token_order(answer, "score"), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(probs, token_order(answer, "probability"), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-5)
    assert result.get_response()["model_name"] == f"{model}-keypoints"


@pytest.mark.parametrize("model", ["mmitf3-hand-loc", "mmitf2"])
@pytest.mark.system
def test_graph_answers_its_own_tensors_as_predict_does(service, model: str) -> None:  # type: ignore[no-untyped-def]
    """The graph itself, fed the features of the scene: its scores are ``/predict``'s; asking
    for no outputs gets them all, raw (as Triton does)."""
    url, client = service
    meta = client.get_model_metadata(model)
    feeds = graph_inputs([t["name"] for t in meta["inputs"]])
    inputs = []
    for t in meta["inputs"]:
        a = feeds[t["name"]].astype(bool if t["datatype"] == "BOOL" else np.float32)
        i = triton.InferInput(t["name"], list(a.shape), t["datatype"])
        i.set_data_from_numpy(a)
        inputs.append(i)
    result = client.infer(model, inputs)
    got = {o["name"] for o in result.get_response()["outputs"]}
    assert got == {"scores", "logits"}
    np.testing.assert_allclose(
        result.as_numpy("scores"), token_order(predict(url, model), "score"), rtol=1e-5, atol=1e-6
    )


@pytest.mark.system
def test_protocol_errors(service, faults) -> None:  # type: ignore[no-untyped-def]
    """A wrong shape, a wrong datatype, a missing input, NaN, an all-padding mask, an unknown
    model or version, a deadline under the header's minimum and a passed deadline: each the
    protocol's ``{"error": ...}`` with its status, through the real client."""
    url, client = service

    def status_of(call: Any) -> tuple[str | None, str]:
        with pytest.raises(InferenceServerException) as err:
            call()
        return err.value.status(), err.value.message()

    def keypoints(**change: Any) -> list[Any]:
        inputs = _keypoints(True)
        for k, i in enumerate(inputs):
            if i.name() in change:
                a, dtype = change[i.name()]
                inputs[k] = triton.InferInput(i.name(), list(a.shape), dtype)
                inputs[k].set_data_from_numpy(a)
        return inputs

    bad_shape = keypoints(landmarks=(np.zeros((1, 20, 2), np.float32), "FP32"))
    status, message = status_of(lambda: client.infer("mmitf3-keypoints", bad_shape))
    assert status == "400" and "landmarks" in message and "21" in message
    bad_type = keypoints(landmarks=(np.zeros((1, 21, 2), np.float64), "FP64"))
    status, message = status_of(lambda: client.infer("mmitf3-keypoints", bad_type))
    assert status == "400" and "FP32" in message
    nan = np.full((1, 21, 2), np.nan, np.float32)
    with_nan = keypoints(landmarks=(nan, "FP32"))
    status, message = status_of(lambda: client.infer("mmitf3-keypoints", with_nan))
    assert status == "422" and "NaN" in message
    status, message = status_of(
        lambda: client.infer(
            "mmitf3-keypoints",
            _keypoints(True)[:2],
        )
    )
    assert status == "400" and "image_size" in message
    status, message = status_of(lambda: client.infer("nope", _keypoints(True)))
    assert status == "404" and "mmitf3-hand-loc-keypoints" in message
    status, _ = status_of(
        lambda: client.infer("mmitf3-keypoints", _keypoints(True), model_version="0000")
    )
    assert status == "404"
    too_short = {"X-Request-Deadline-Ms": "0.001"}  # under 1 ms: no deadline to meet
    status, message = status_of(
        lambda: client.infer(
            "mmitf3-keypoints",
            _keypoints(True),
            headers=too_short,
        )
    )
    assert status == "422" and "x-request-deadline-ms" in message
    # a deadline that passes while its batch hangs (app/inference/faults.py) is a 504
    faults.write_text(json.dumps({"mode": "hang", "seconds": 0.6, "model": "mmitf3"}))
    try:
        passed = {"X-Request-Deadline-Ms": "150"}
        status, message = status_of(
            lambda: client.infer(
                "mmitf3-keypoints",
                _keypoints(True),
                headers=passed,
            )
        )
        assert status == "504"
    finally:
        faults.write_text("")
    time.sleep(0.6)  # the hanging batch ends before the next requests
    # a graph's mask that hides every token: nothing to score, refused before the model
    meta = client.get_model_metadata("mmitf3")
    feeds = graph_inputs([t["name"] for t in meta["inputs"]])
    feeds["mask"] = np.ones_like(feeds["mask"], dtype=bool)
    inputs = []
    for t in meta["inputs"]:
        a = feeds[t["name"]].astype(bool if t["datatype"] == "BOOL" else np.float32)
        inputs.append(triton.InferInput(t["name"], list(a.shape), t["datatype"]))
        inputs[-1].set_data_from_numpy(a)
    status, message = status_of(lambda: client.infer("mmitf3", inputs))
    assert status == "422" and "mask" in message
    # the same errors' bodies, as plain HTTP sees them
    r = httpx.post(f"http://{url}/v2/models/mmitf3/infer", content=b"{", timeout=10)
    assert r.status_code == 400 and set(r.json()) == {"error"}
    r = httpx.post(f"http://{url}/v2/models/mmitf3/infer", json={"inputs": []}, timeout=10)
    assert r.status_code == 400 and "inputs" in r.json()["error"]
    too_long = {"Inference-Header-Content-Length": "99"}
    r = httpx.post(f"http://{url}/v2/models/mmitf3/infer", content=b"{}", headers=too_long)
    assert r.status_code == 400 and "Inference-Header-Content-Length" in r.json()["error"]
    assert client.is_server_ready()  # none of it changed anything
    # served before the routing, still counted under the operation's own route
    metrics = httpx.get(f"http://{url}/metrics", timeout=10).text
    assert 'route="/v2/models/{name}/infer",status="400"' in metrics
    assert 'route="/v2/models/{name}/infer",status="504"' in metrics


def test_the_infer_routes_document_their_body_and_the_deadline_header() -> None:
    """The infer routes' JSON body is among the components (every ``$ref`` of the document
    resolves), and they declare ``X-Request-Deadline-Ms`` as ``/predict`` does, with its
    range: a deadline under 1 ms is a 422, not a 504."""
    spec = openapi_spec()
    schemas = spec["components"]["schemas"]

    def refs(node: Any) -> Iterator[str]:
        if isinstance(node, dict):
            for key, value in node.items():
                yield from [value] if key == "$ref" else refs(value)
        elif isinstance(node, list):
            for value in node:
                yield from refs(value)

    assert {r.rsplit("/", 1)[1] for r in refs(spec)} <= set(schemas)
    assert schemas["V2InferRequest"]["properties"]["inputs"]["minItems"] == 1

    def header(op: dict[str, Any]) -> dict[str, Any]:
        (found,) = [p for p in op["parameters"] if p["in"] == "header"]
        return found

    predict = header(spec["paths"]["/predict"]["post"])
    assert predict["name"] == "x-request-deadline-ms" and predict["schema"]["minimum"] == 1
    for path in ("/v2/models/{name}/infer", "/v2/models/{name}/versions/{version}/infer"):
        op = spec["paths"][path]["post"]
        body = op["requestBody"]["content"]["application/json"]["schema"]
        assert body == {"$ref": "#/components/schemas/V2InferRequest"}
        v2 = header(op)
        assert v2["name"] == predict["name"]
        assert {k: v2["schema"][k] for k in ("type", "minimum", "maximum")} == {
            k: predict["schema"][k] for k in ("type", "minimum", "maximum")
        }


def test_requests_with_different_objects_share_one_run() -> None:
    """The graph's queue stacks requests of 2 and 5 tokens in one run, padding the shorter
    (its mask True there): each gets what it gets alone."""
    session = ort.InferenceSession(str(WEIGHTS / "mmitf3.onnx"), providers=["CPUExecutionProvider"])
    sig = graph_signature(session)
    run = tensor_batch(session, sig)
    rng = np.random.default_rng(0)

    def job(tokens: int, rows: int) -> TensorJob:
        hands = rng.uniform(100, 400, (rows, 21, 2))
        cents = rng.uniform(0, 600, (rows, tokens - 1, 2))
        batch = encode_batch(
            hands, cents, np.full(rows, tokens - 1), np.tile([640, 480], (rows, 1))
        )
        feeds = {k: v for k, v in batch.as_inputs().items() if k in {s.name for s in sig.inputs}}
        return TensorJob(feeds, rows, tokens)

    jobs = [job(2, 1), job(5, 3), job(3, 2)]
    together = run(jobs)
    for j, (outputs, _) in zip(jobs, together, strict=True):
        ((alone, _),) = run([j])
        assert outputs["scores"].shape == (j.rows, j.tokens)
        np.testing.assert_allclose(outputs["scores"], alone["scores"], rtol=1e-6, atol=1e-7)


@pytest.mark.system
def test_probes_are_open_and_models_need_a_key(tmp_path: Path) -> None:
    """With API keys on, the V2 health probes stay open (as /healthz, /readyz) and everything
    else under /v2 asks for a key."""
    with running_service(tmp_path, MMITF_API_KEYS='["s3cret-key-0123456789"]',
                         MMITF_LOG_LEVEL="warning") as (_, port):  # fmt: skip
        base = f"http://127.0.0.1:{port}"
        assert httpx.get(f"{base}/v2/health/live", timeout=5).status_code == 200
        assert httpx.get(f"{base}/v2/health/ready", timeout=5).status_code == 200
        assert httpx.get(f"{base}/v2/models/mmitf3", timeout=5).status_code == 401
        key = {"Authorization": "Bearer s3cret-key-0123456789"}
        assert httpx.get(f"{base}/v2/models/mmitf3", headers=key, timeout=5).status_code == 200
        client = triton.InferenceServerClient(url=f"127.0.0.1:{port}")
        result = client.infer(
            "mmitf3-keypoints",
            _keypoints(True),
            headers=key,
        )
        assert result.as_numpy("scores").shape == (2, 4)
