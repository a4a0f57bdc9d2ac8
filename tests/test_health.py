"""Health, readiness, ``/info`` and ``/metrics``, and what the start checks, through the app with
the shipped weights."""

from __future__ import annotations

import json
import threading
import time

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings

from .helpers import (
    DEFAULT_MODEL,
    WEIGHTS,
    body,
    error_of,
    png_of,
    settings,
)

# ----------------------------------------------------------------------------- health


def test_health_ready_info_and_metrics(client) -> None:  # type: ignore[no-untyped-def]
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json() == {"status": "ready"}
    info = client.get("/info").json()
    manifest = json.loads((WEIGHTS / "manifest.json").read_text())
    assert set(info["models"]) == {e["kind"] for e in manifest["files"].values()}
    assert info["default_model"] == DEFAULT_MODEL == manifest["default"]
    served = info["models"][DEFAULT_MODEL]
    assert served["evaluation"]["test"]["accuracy"] > 0.5 and served["temperature"] > 0
    assert "hand" in served["inputs"] and info["models"]["mmitf3"]["calibration"]["hands"] > 0
    assert info["limits"]["max_objects"] == 63 and info["objects"]["detector"] is None
    assert info["stream"] == {"max_streams": 16, "tracking": True, "backlog": 3, "palm_every": 3}
    assert info["space"] == {"lines": ["index_line", "index_mcp_tip", "index_pip_tip"],
                             "default_line": "index_line", "depth_range_m": [0.1, 10.0],
                             "focal_share": [0.05, 50.0], "ray_error_deg": 5.0}  # fmt: skip
    assert info["batching"]["max_image_queue"] == 64
    client.post("/predict", json=body())
    text = client.get("/metrics").text
    for name in ("mmitf_requests_total", "mmitf_request_seconds_bucket", "mmitf_queue_depth_hands",
                 "mmitf_queue_wait_seconds", "mmitf_batch_size_hands_bucket",
                 "mmitf_inference_seconds", "mmitf_detector_seconds",
                 "mmitf_stream_frames_dropped_total", "mmitf_rejected_total"):  # fmt: skip
        assert name in text
    assert 'route="/predict",status="200"' in text


def test_metrics_count_each_request_by_route_status_and_rejection_reason() -> None:
    from prometheus_client.parser import text_string_to_metric_families

    def samples(c: TestClient) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
        families = text_string_to_metric_families(c.get("/metrics").text)
        return {(s.name, tuple(sorted(s.labels.items()))): s.value
                for f in families for s in f.samples}  # fmt: skip

    with TestClient(create_app(settings())) as c:
        for _ in range(3):
            assert c.post("/predict", json=body()).status_code == 200
        for _ in range(2):
            assert c.post("/predict", content=b"{", headers={"content-type": "application/json"}
                          ).status_code == 400  # fmt: skip
        assert c.post("/predict", content=b"x", headers={"content-type": "text/plain"}
                      ).status_code == 415  # fmt: skip
        assert c.get("/nowhere").status_code == 404
        got = samples(c)
    ok = (("route", "/predict"), ("status", "200"))
    assert got[("mmitf_requests_total", ok)] == 3
    assert got[("mmitf_request_seconds_count", ok)] == 3
    assert got[("mmitf_requests_total", (("route", "/predict"), ("status", "400")))] == 2
    assert got[("mmitf_rejected_total", (("reason", "client_400"),))] == 2
    assert got[("mmitf_rejected_total", (("reason", "client_415"),))] == 1
    assert got[("mmitf_requests_total", (("route", "unmatched"), ("status", "404")))] == 1
    assert (("mmitf_rejected_total", (("reason", "client_404"),))) not in got  # not a rejection
    assert (("mmitf_rejected_total", (("reason", "client_200"),))) not in got


def test_a_request_dropped_in_the_queue_is_counted_once_as_rejected_and_once_as_dropped(  # type: ignore[no-untyped-def]
    tmp_path, monkeypatch
) -> None:
    """One request served, one whose deadline passes while it waits behind a batch that hangs
    (``app/inference/faults.py``), one refused while draining: each outcome has exactly its
    counts, the queue's drop in ``mmitf_queue_dropped_total`` and the answer in
    ``mmitf_rejected_total``, each once; the inference time is the batch's own."""
    from concurrent.futures import ThreadPoolExecutor

    from prometheus_client.parser import text_string_to_metric_families

    faults = tmp_path / "faults.json"
    monkeypatch.setenv("MMITF_TEST_FAULTS", str(faults))
    deadline = "X-Request-Deadline-Ms"
    with TestClient(create_app(settings())) as c:
        faults.write_text(json.dumps({"mode": "hang", "seconds": 0.6, "model": DEFAULT_MODEL}))
        with ThreadPoolExecutor(2) as pool:
            slow = pool.submit(c.post, "/predict", json=body(), headers={deadline: "10000"})
            time.sleep(0.2)  # its batch hangs on the inference thread now
            late = pool.submit(c.post, "/predict", json=body(), headers={deadline: "150"})
            assert error_of(late.result()) == (504, "deadline_exceeded")
            assert slow.result().status_code == 200
        faults.write_text("")
        state = c.app.state.service  # type: ignore[attr-defined]
        state.draining = True
        assert error_of(c.post("/predict", json=body())) == (503, "draining")
        state.draining = False
        families = {f.name: f for f in text_string_to_metric_families(c.get("/metrics").text)}

    def values(name: str) -> dict[tuple[tuple[str, str], ...], float]:
        return {tuple(sorted(s.labels.items())): s.value for s in families[name].samples
                if s.name == name + "_total" or s.name == name}  # fmt: skip

    assert values("mmitf_rejected") == {
        (("reason", "deadline"),): 1.0, (("reason", "unavailable"),): 1.0
    }  # fmt: skip
    assert values("mmitf_queue_dropped") == {
        (("model", DEFAULT_MODEL), ("reason", "deadline")): 1.0
    }
    requests = values("mmitf_requests")
    assert requests[(("route", "/predict"), ("status", "200"))] == 1
    assert requests[(("route", "/predict"), ("status", "504"))] == 1
    assert requests[(("route", "/predict"), ("status", "503"))] == 1
    inference = {s.labels["model"]: s.value for s in families["mmitf_inference_seconds"].samples
                 if s.name == "mmitf_inference_seconds_sum"}  # fmt: skip
    assert 0.6 <= inference[DEFAULT_MODEL] < 1.5  # the hang, on the inference thread


def test_every_served_request_passes_the_router_and_its_span_names_the_route() -> None:
    """With MMITF_OTEL, FastAPI's own spans name each request by its route: the keypoints and
    frame POST /predict and the V2 infer route, errors included, as every other route."""
    from opentelemetry import trace
    from opentelemetry.sdk.trace import TracerProvider
    from opentelemetry.sdk.trace.export import SimpleSpanProcessor
    from opentelemetry.sdk.trace.export.in_memory_span_exporter import InMemorySpanExporter

    spans = InMemorySpanExporter()
    provider = trace.get_tracer_provider()
    if not isinstance(provider, TracerProvider):  # the process's first: set once, kept
        provider = TracerProvider()
        trace.set_tracer_provider(provider)
    provider.add_span_processor(SimpleSpanProcessor(spans))
    image = ("f.png", png_of(64, 48), "image/png")
    with TestClient(create_app(settings(otel=True))) as c:
        assert c.post("/predict", json=body()).status_code == 200
        assert c.post("/predict", files={"image": image}, data={"objects": "[]"}).status_code
        assert c.post(f"/v2/models/{DEFAULT_MODEL}-keypoints/infer", json={"inputs": []}
                      ).status_code == 400  # fmt: skip
        assert c.get("/nowhere").status_code == 404
    routes = [dict(s.attributes or {}).get("http.route") for s in spans.get_finished_spans()
              if s.name.startswith(("POST", "GET"))]  # fmt: skip
    spans.shutdown()
    # (the unknown path: a span with no route, as the framework names one)
    assert routes == ["/predict", "/predict", "/v2/models/{name}/infer", None], routes


def test_not_ready_before_startup() -> None:
    app = create_app(settings())
    c = TestClient(app)  # no `with`: the lifespan has not run
    r = c.get("/readyz")
    assert r.status_code == 503 and r.json() == {"status": "starting"}
    r = c.post("/predict", json=body())
    assert error_of(r) == (503, "not_ready") and r.headers["retry-after"] == "1"


def test_queue_full_is_503_with_retry_after() -> None:
    with TestClient(create_app(settings(max_queue=1))) as c:
        queue = c.app.state.service.predictor.queues[DEFAULT_MODEL]
        gate = threading.Event()
        run = queue._fn

        def held(jobs):  # type: ignore[no-untyped-def]
            gate.wait(10)
            return run(jobs)

        queue._fn = held
        results: list[int] = []

        def send() -> None:
            results.append(c.post("/predict", json=body()).status_code)

        threads = [threading.Thread(target=send) for _ in range(2)]
        for t in threads:
            t.start()
            time.sleep(0.3)  # the first is running, the second fills the queue
        r = c.post("/predict", json=body())
        assert error_of(r) == (503, "queue_full") and r.headers["retry-after"] == "1"
        gate.set()
        for t in threads:
            t.join(10)
        assert results == [200, 200]


def test_weights_that_differ_from_the_manifest_refuse_to_start(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import shutil

    from app.inference.engine import WeightsError

    for f in WEIGHTS.iterdir():
        if f.is_file():
            shutil.copy(f, tmp_path / f.name)
    (tmp_path / "mmitf2.onnx").write_bytes(b"not the exported file")
    with (
        pytest.raises(WeightsError, match="sha256"),
        TestClient(create_app(Settings(weights_dir=tmp_path))),
    ):
        pass
    (tmp_path / "mmitf2.onnx").unlink()
    with (
        pytest.raises(WeightsError, match="missing"),
        TestClient(create_app(Settings(weights_dir=tmp_path))),
    ):
        pass
    with (
        pytest.raises(WeightsError, match="no manifest"),
        TestClient(create_app(Settings(weights_dir=tmp_path / "nowhere"))),
    ):
        pass


def test_benchmark_routes_only_when_asked_and_never_in_the_spec() -> None:
    with TestClient(create_app(settings(bench_routes=True))) as c:
        assert c.post("/_bench/features", content=json.dumps(body())).json() == {"hands": 1}
        direct = c.post("/_bench/direct", content=json.dumps(body())).json()
        queued = c.post("/predict", json=body()).json()
        assert direct["hands"][0]["target"]["label"] == "below"
        # the baseline of the load benchmark answers what /predict answers, minus the queue
        assert direct.keys() == queued.keys()
        for d, q in ((direct, queued), (direct["hands"][0], queued["hands"][0])):
            assert {k: v for k, v in d.items() if k not in ("timings_ms", "ranking")} == {
                k: v for k, v in q.items() if k not in ("timings_ms", "ranking")}  # fmt: skip
        assert not any(p.startswith("/_bench") for p in c.app.openapi()["paths"])
    with TestClient(create_app(settings())) as c:
        assert c.post("/_bench/features", content=json.dumps(body())).status_code == 404
