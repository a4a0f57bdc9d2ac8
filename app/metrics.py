"""Prometheus metrics, one registry per app (so tests can run several apps in one process)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
REJECTIONS = {
    499: "client_gone",
    503: "unavailable",
    504: "deadline",
}  # other 4xx but 404: client_<status>


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "mmitf_requests_total",
            "HTTP requests by route and status",
            ["route", "status"],
            registry=r,
        )
        self.latency = Histogram(
            "mmitf_request_seconds",
            "HTTP request latency by route and status",
            ["route", "status"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.queue_depth = Gauge(
            "mmitf_queue_depth_hands", "hands waiting in the batching queue", ["model"], registry=r
        )
        self.queue_wait = Histogram(
            "mmitf_queue_wait_seconds",
            "time from enqueue to the start of the batch",
            ["model"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.batch_size = Histogram(
            "mmitf_batch_size_hands",
            "hands per inference batch",
            ["model"],
            buckets=BATCH_BUCKETS,
            registry=r,
        )
        self.batch_size_by_transport = Histogram(
            "mmitf_request_batch_size_hands",
            "hands in the inference batch each request ran in, by model and by the transport "
            "the request came by (http, websocket, grpc)",
            ["model", "transport"],
            buckets=BATCH_BUCKETS,
            registry=r,
        )
        self.inference = Histogram(
            "mmitf_inference_seconds",
            "time a batch ran on the inference thread (its features, ONNX Runtime, the "
            "probabilities), by model",
            ["model"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.detector = Histogram(
            "mmitf_detector_seconds",
            "detector time per frame",
            ["detector"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.stream_dropped = Counter(
            "mmitf_stream_frames_dropped_total", "stream frames skipped for a newer one", registry=r
        )
        self.stream_frames = Counter(
            "mmitf_stream_frames_total", "stream frames answered", registry=r
        )
        self.stream_errors = Counter(
            "mmitf_stream_errors_total",
            "error messages sent on streams (a bad message, or a frame that failed), by code",
            ["code"],
            registry=r,
        )
        self.rejected = Counter(
            "mmitf_rejected_total",
            "requests answered with a refusal (by the reason their status gives: unavailable, "
            "deadline, client_gone, client_<status>), and streams refused or closed, by reason",
            ["reason"],
            registry=r,
        )
        self.queue_dropped = Counter(
            "mmitf_queue_dropped_total",
            "queued requests a batching queue dropped before inference: their deadline passed "
            "(deadline) or their client went away (client_gone); each is also answered, and "
            "counted in mmitf_rejected_total as such",
            ["model", "reason"],
            registry=r,
        )

        # each (route, status)'s children, looked up once: ``labels()`` costs a few µs a call
        self._per_request: dict[tuple[str, int], tuple[Any, Any, Any]] = {}

    def request(self, route: str, status: int, seconds: float) -> None:
        """One HTTP request answered: its count, its latency, and a rejection's reason."""
        children = self._per_request.get((route, status))
        if children is None:
            reason = REJECTIONS.get(status)
            if reason is None and 400 <= status < 500 and status != 404:
                reason = f"client_{status}"
            children = (
                self.requests.labels(route, str(status)),
                self.latency.labels(route, str(status)),
                self.rejected.labels(reason) if reason else None,
            )
            self._per_request[(route, status)] = children
        count, latency, rejected = children
        count.inc()
        latency.observe(seconds)
        if rejected is not None:
            rejected.inc()

    def observer(self, model: str) -> QueueObserver:
        return QueueObserver(self, model)

    def render(self) -> bytes:
        return generate_latest(self.registry)


class QueueObserver:
    """The batching queue's reports for one model (``app.inference.batcher.BatchObserver``), on
    that model's
    metric children, looked up once."""

    def __init__(self, metrics: Metrics, model: str) -> None:
        self.m = metrics
        self._depth = metrics.queue_depth.labels(model)
        self._size = metrics.batch_size.labels(model)
        self._inference = metrics.inference.labels(model)
        self._wait = metrics.queue_wait.labels(model)
        self._by_transport: dict[str, Any] = {}
        self._model = model

    def queue_depth(self, units: int) -> None:
        self._depth.set(units)

    def batch(
        self, size: int, units: int, waits_s: Sequence[float], run_s: float,
        origins: Sequence[str] = (),
    ) -> None:  # fmt: skip
        self._size.observe(units)
        self._inference.observe(run_s)
        for w in waits_s:
            self._wait.observe(w)
        for o in origins:
            child = self._by_transport.get(o)
            if child is None:
                child = self._by_transport[o] = self.m.batch_size_by_transport.labels(
                    self._model, o)  # fmt: skip
            child.observe(units)

    def dropped(self, reason: str, count: int) -> None:
        self.m.queue_dropped.labels(self._model, reason).inc(count)
