"""The FastAPI application: ``create_app(settings)`` and its lifespan.

Start-up (the lifespan): load every model of ``weights/manifest.json`` and check its sha256
(refusing to start, with the reason, on a missing or different file), warm the engines and the
hand models, start the batching queues; only then ``/readyz`` answers 200. Shutdown: ``/readyz``
turns 503 and new work is refused with 503, open streams end (a websocket with 1001), queued and
running work finishes within ``drain_s``.
"""

from __future__ import annotations

import asyncio
import gc
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.routing import APIRoute, iter_route_contexts

from app.hands.batched import Hands
from app.http.auth import Guard
from app.http.errors import install_handlers
from app.http.request_metrics import RequestMetrics
from app.http.requests import DEADLINE_HEADER
from app.http.routes import api_router
from app.inference.engine import load_models, resolve_default
from app.inference.predictor import Predictor
from app.pipeline import Pipeline
from app.settings import Settings, get_settings
from app.state import ServiceState
from app.vision.object_finder import ObjectFinder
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
    hands = await loop.run_in_executor(None, lambda: Hands(settings, state.metrics.observer))
    pipeline = Pipeline(
        predictor,
        hands,
        settings,
        on_detect=state.metrics.detector.labels("hands").observe,
        objects=objects,
    )
    await loop.run_in_executor(None, predictor.warm_up)
    await loop.run_in_executor(None, pipeline.warm_up)
    await predictor.start()
    await hands.start()
    state.predictor, state.hands, state.objects, state.pipeline = (
        predictor, hands, objects, pipeline)  # fmt: skip
    # start-up objects (models, sessions, FastAPI's routes) never become garbage: moving them
    # out of the collector's reach makes each full collection scan only what requests allocate
    # (in one A/B at 32 concurrent, full collections went from 55 to 5 ms each)
    gc.collect()
    gc.freeze()
    state.ready = True
    log.info("mmitf ready: %s", ", ".join(f"{m.name} {m.version}" for m in models.values()))


async def stop_service(state: ServiceState) -> None:
    state.draining = True
    state.ready = False
    await state.close_streams()
    if state.predictor is not None:
        await state.predictor.stop(state.settings.drain_s)
    if state.hands is not None:
        await state.hands.stop(state.settings.drain_s)
    if state.pipeline is not None:
        state.pipeline.close()
    if state.objects is not None:
        state.objects.close()


def create_app(settings: Settings | None = None, *, grpc: bool = False) -> FastAPI:
    """The app; with ``grpc`` its lifespan also serves ``MMITF_GRPC_PORT`` (``mmitf serve``
    asks for it; tests of the HTTP side need no second port)."""
    settings = settings or get_settings()
    state = ServiceState(settings)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        from app.grpc import server as grpc_server

        await start_service(state)
        port = await grpc_server.start(state, VERSION) if grpc else None
        try:
            yield
        finally:
            await stop_service(state)
            await grpc_server.stop(port, 1.0)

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
    install_handlers(app, settings.max_body_bytes)
    app.include_router(api_router)
    if settings.bench_routes:
        from app.http import bench

        app.include_router(bench.router)
    # outermost last: the request metrics see everything, CORS answers a browser's preflight
    # (which carries no key) before the keys are asked for
    app.add_middleware(Guard, policy=state.access)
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
    """/predict and the Open Inference Protocol's infer routes read their bodies themselves;
    put the JSON bodies' schemas, which their openapi_extra refer to, among the components
    (with the models they refer to); and the optional API keys' schemes."""
    from app.http.v2 import V2InferRequest
    from app.schemas.requests import PredictRequest

    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        spec = build()
        components = spec.setdefault("components", {}).setdefault("schemas", {})
        for model in (PredictRequest, V2InferRequest):
            schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
            components.update(schema.pop("$defs", {}))
            components[model.__name__] = schema
        # optional API keys (app/access.py): none needed unless the service sets some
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
