"""The FastAPI application: ``create_app(settings)`` and its lifespan.

Start-up (the lifespan): load every model of ``weights/manifest.json`` and check its sha256
(refusing to start, with the reason, on a missing or different file), warm the engines and
MediaPipe, start the batching queues; only then ``/readyz`` answers 200. Shutdown: ``/readyz``
turns 503 and new work is refused with 503, open streams are closed (1001), queued and running
work finishes within ``drain_s``.
"""

from __future__ import annotations

import asyncio
import gc
import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.routing import APIRoute, iter_route_contexts
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.errors import install_handlers
from app.http.auth import Guard
from app.http.front import PredictFront
from app.http.requests import DEADLINE_HEADER
from app.http.routes import api_router
from app.inference.engine import load_models, resolve_default
from app.inference.predictor import Predictor
from app.keepawake import KeepAwake
from app.pipeline import Pipeline
from app.settings import Settings, get_settings
from app.state import ServiceState
from app.vision.finders import HandFinder, ObjectFinder
from app.vision.objects import OnnxObjectDetector, load_detector

log = logging.getLogger("mmitf")
VERSION = "0.1.0"


def _operation_id(route: APIRoute) -> str:
    """Stable OpenAPI operation ids: the handler's name (``predict``, ``readyz``, ...)."""
    return route.name


def load_object_finder(settings: Settings) -> tuple[OnnxObjectDetector | None, str]:
    return load_detector(
        settings.detector_dir,
        queries=settings.detector_queries,
        threshold=settings.detector_threshold,
        iou=settings.detector_iou,
        max_objects=settings.max_objects,
        threads=settings.detector_threads,
        int8=settings.detector_int8,
    )


async def start_service(state: ServiceState) -> None:
    settings = state.settings
    loop = asyncio.get_running_loop()
    models = await loop.run_in_executor(
        None,
        lambda: load_models(
            settings.weights_dir,
            threads=settings.intra_op_threads,
            optimize=settings.graph_optimization,
            providers=settings.execution_providers,
        ),
    )
    default = resolve_default(models, settings.default_model, settings.weights_dir)
    # from here on every part reads the resolved default
    state.settings = settings = settings.model_copy(update={"default_model": default})
    # a detector folder that exists but cannot be loaded stops the start here (DetectorError)
    detector, detector_status = await loop.run_in_executor(
        None, lambda: load_object_finder(settings)
    )
    objects = ObjectFinder(
        detector,
        detector_status,
        state.metrics.detector.labels("objects").observe,
        max_waiting=settings.max_image_queue,
    )
    predictor = Predictor(models, settings, state.metrics.observer)
    hands = HandFinder(settings)
    await loop.run_in_executor(None, predictor.warm_up)
    await loop.run_in_executor(None, hands.warm_up)
    await loop.run_in_executor(None, objects.warm_up)
    await predictor.start()
    state.predictor, state.hands, state.objects = predictor, hands, objects
    state.pipeline = Pipeline(
        predictor,
        hands,
        settings,
        on_detect=state.metrics.detector.labels("hands").observe,
        objects=objects,
    )
    # start-up objects (models, MediaPipe, FastAPI's routes) never become garbage: moving them
    # out of the collector's reach makes each full collection scan only what requests allocate
    # (in one A/B at 32 concurrent, full collections went from 55 to 5 ms each)
    gc.collect()
    gc.freeze()
    keep_awake = KeepAwake(settings.idle_spin_ms)
    keep_awake.start()
    state.keep_awake = keep_awake
    state.ready = True
    log.info("mmitf ready: %s", ", ".join(f"{m.name} {m.version}" for m in models.values()))


async def stop_service(state: ServiceState) -> None:
    state.draining = True
    state.ready = False
    await state.close_streams()
    if state.predictor is not None:
        await state.predictor.stop(state.settings.drain_s)
    if state.hands is not None:
        state.hands.close()
    if state.pipeline is not None:
        state.pipeline.scenes.close()
    if state.objects is not None:
        state.objects.close()
    if state.keep_awake is not None:
        state.keep_awake.close()


CLOSE = (b"connection", b"close")


class RequestMetrics:
    """Counts and times every HTTP request by route and status; no keep-alive while draining.
    Every request, and every message a stream gets or sends, tells the idle spinners when the
    service is busy and when it is idle again (``app/keepawake.py``)."""

    def __init__(self, app: ASGIApp, state: ServiceState, paths: frozenset[str]) -> None:
        self.app = app
        self.state = state
        self.paths = paths

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        spin = self.state.keep_awake
        if spin is not None and not spin.running:
            spin = None
        if scope["type"] != "http":
            if spin is None or scope["type"] != "websocket":
                await self.app(scope, receive, send)
                return
            busy, idle = spin.busy, spin.idle

            async def received() -> Message:
                message = await receive()
                busy(False)
                return message

            async def sent(message: Message) -> None:
                await send(message)
                idle(False)

            await self.app(scope, received, sent)
            return
        if spin is not None:
            spin.busy()
        start = time.perf_counter()
        status = 500

        async def capture(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                if self.state.draining:
                    # no keep-alive while draining: a client's next request opens a new
                    # connection (answered 503, or refused once the listener closes) instead of
                    # racing the server closing an idle one
                    message = {**message, "headers": [*message.get("headers", []), CLOSE]}
            await send(message)

        try:
            await self.app(scope, receive, capture)
        finally:
            route = scope.get("route")
            # refused before routing (401, 429, an early 503): the path, when it is a route's
            path = (
                getattr(route, "path", None)
                or scope.get("mmitf.route")
                or (scope["path"] if scope["path"] in self.paths else "unmatched")
            )
            self.state.metrics.request(path, status, time.perf_counter() - start)
            if spin is not None:
                spin.idle()


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    state = ServiceState(settings)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        await start_service(state)
        try:
            yield
        finally:
            await stop_service(state)

    app = FastAPI(
        title="mmitf",
        version=VERSION,
        summary="Which object is that person pointing at? MM-ITF over MediaPipe hand landmarks.",
        lifespan=lifespan,
        generate_unique_id_function=_operation_id,
        # FastAPI's native OpenTelemetry only when asked for: otherwise each request would look
        # up the global providers to learn that none is set (a share of the loop's time)
        telemetry={"tracing": settings.otel, "metrics": settings.otel, "logs": settings.otel},
    )
    app.state.service = state
    install_handlers(app)
    app.include_router(api_router)
    if settings.bench_routes:
        from app.http import bench

        app.include_router(bench.router)
    # outermost last: metrics and keep-awake see everything, CORS answers a browser's
    # preflight (which carries no key) before the keys are asked for, POST /predict's front
    # (the early shed, and keypoints served before the routing) comes after the keys and limits
    app.add_middleware(PredictFront, state=state)
    app.add_middleware(Guard, state=state)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST"],
            allow_headers=[
                "Authorization",
                "X-API-Key",
                "Content-Type",
                "X-Request-ID",
                DEADLINE_HEADER,
            ],
            expose_headers=["X-Request-ID", "Retry-After", "X-MMITF-Hands"],
        )
    paths = frozenset(rc.path for rc in iter_route_contexts(app.routes) if rc.path)
    app.add_middleware(RequestMetrics, state=state, paths=paths)
    _document_request_bodies(app)
    return app


def _document_request_bodies(app: FastAPI) -> None:
    """/predict reads its body itself (three content types); put the JSON body's schema, which
    its openapi_extra refers to, among the components; and the optional API keys' schemes."""
    from app.schemas import PredictRequest

    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        spec = build()
        schema = PredictRequest.model_json_schema(ref_template="#/components/schemas/{model}")
        components = spec.setdefault("components", {}).setdefault("schemas", {})
        components.update(schema.pop("$defs", {}))
        components["PredictRequest"] = schema
        # optional API keys (app/http/auth.py): none needed unless the service sets some
        spec["components"]["securitySchemes"] = {
            "bearer": {"type": "http", "scheme": "bearer",
                       "description": "an API key, when MMITF_API_KEYS is set"},
            "apiKey": {"type": "apiKey", "in": "header", "name": "X-API-Key",
                       "description": "the same key, as a header of its own"},
        }  # fmt: skip
        spec["security"] = [{}, {"bearer": []}, {"apiKey": []}]
        app.openapi_schema = spec
        return spec

    app.openapi = openapi  # type: ignore[method-assign]


def openapi_spec() -> dict[str, Any]:
    """The spec as ``openapi/openapi.json`` holds it (no lifespan needed)."""
    spec: dict[str, Any] = create_app(Settings()).openapi()
    return spec
