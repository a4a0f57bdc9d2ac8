"""The gRPC port (``MMITF_GRPC_PORT``, 8001 as Triton's; 0: off; the ``grpc`` extra), served by
``grpc.aio`` on the service's own event loop beside uvicorn: the inference service
(:mod:`app.grpc.service`), the health service and server reflection. Started by the lifespan
once the service is ready, stopped after the queues have drained (calls in flight finish; new
ones get ``UNAVAILABLE`` from the moment the drain starts, as HTTP's get 503).

Messages are bounded as HTTP bodies are (``MMITF_MAX_BODY_BYTES``: a larger one is refused by
gRPC itself with ``RESOURCE_EXHAUSTED``).
"""

from __future__ import annotations

import functools
import logging
from typing import Any

from app.settings import Settings
from app.state import ServiceState

log = logging.getLogger("mmitf")


class GrpcUnavailable(RuntimeError):
    """gRPC is asked for (``MMITF_GRPC_PORT``) but cannot be served; the message says why."""


def enabled(settings: Settings) -> bool:
    """Whether the port is served: ``MMITF_GRPC_PORT`` is on and the ``grpc`` extra installed.
    Without the extra the default port is left off (a warning says how to have it); a port
    set on purpose (the setting or ``--grpc-port``) without it stops the start
    (:class:`GrpcUnavailable`)."""
    if not settings.grpc_port:
        return False
    try:
        import grpc  # noqa: F401
        from google.protobuf import descriptor_pool  # noqa: F401
    except ImportError as exc:
        if "grpc_port" in settings.model_fields_set:
            raise GrpcUnavailable(
                f"MMITF_GRPC_PORT={settings.grpc_port} needs the grpc extra ({exc}): "
                "pip install 'mmitf[grpc]', or set MMITF_GRPC_PORT=0 to serve HTTP only"
            ) from exc
        log.warning("no gRPC port: the grpc extra is not installed (pip install 'mmitf[grpc]')")
        return False
    return True


def _serialize(message: Any) -> bytes:
    return bytes(message.SerializeToString())


async def start(state: ServiceState, version: str) -> Any:
    """The started ``grpc.aio`` server (or ``None`` with ``MMITF_GRPC_PORT=0``)."""
    settings = state.settings
    if not enabled(settings):
        return None
    import grpc

    from app.grpc import health_pb2, inference_pb2, reflection_pb2
    from app.grpc.health import NAME as HEALTH
    from app.grpc.health import HealthService
    from app.grpc.reflection import V1, V1ALPHA, ReflectionService
    from app.grpc.service import SERVICE, InferenceService
    from app.grpc.status import streaming, unary
    from app.grpc.stream import model_stream_infer

    limit = settings.max_body_bytes
    server = grpc.aio.server(
        options=[
            ("grpc.max_receive_message_length", limit),
            ("grpc.max_send_message_length", max(limit, 64 * 1024 * 1024)),
            ("grpc.so_reuseport", 0),  # a second server on the port is an error, not a twin
        ]
    )
    inference = {
        name: grpc.unary_unary_rpc_method_handler(
            fn, request_deserializer=message.FromString, response_serializer=_serialize
        )
        for name, (fn, message) in InferenceService(state, version).handlers().items()
    }
    inference["ModelStreamInfer"] = grpc.stream_stream_rpc_method_handler(
        functools.partial(model_stream_infer, state),
        request_deserializer=inference_pb2.ModelInferRequest.FromString,
        response_serializer=_serialize,
    )
    health = HealthService(state)
    reflection = ReflectionService([SERVICE, HEALTH])
    info = grpc.stream_stream_rpc_method_handler(
        streaming(state, f"/{V1}/ServerReflectionInfo", reflection.info),
        request_deserializer=reflection_pb2.ServerReflectionRequest.FromString,
        response_serializer=_serialize,
    )
    server.add_generic_rpc_handlers(
        (
            grpc.method_handlers_generic_handler(SERVICE, inference),
            grpc.method_handlers_generic_handler(
                HEALTH,
                {
                    "Check": grpc.unary_unary_rpc_method_handler(
                        unary(state, f"/{HEALTH}/Check", health.check),
                        request_deserializer=health_pb2.HealthCheckRequest.FromString,
                        response_serializer=_serialize,
                    ),
                    "Watch": grpc.unary_stream_rpc_method_handler(
                        streaming(state, f"/{HEALTH}/Watch", health.watch),
                        request_deserializer=health_pb2.HealthCheckRequest.FromString,
                        response_serializer=_serialize,
                    ),
                },
            ),
            grpc.method_handlers_generic_handler(V1ALPHA, {"ServerReflectionInfo": info}),
            grpc.method_handlers_generic_handler(V1, {"ServerReflectionInfo": info}),
        )
    )
    address = f"{settings.host}:{settings.grpc_port}"
    try:
        server.add_insecure_port(address)
    except RuntimeError as exc:
        raise GrpcUnavailable(f"cannot listen on {address} (MMITF_GRPC_PORT): {exc}") from exc
    await server.start()
    log.info("gRPC (the Open Inference Protocol, health, reflection) on %s", address)
    return server


async def stop(server: Any, grace_s: float) -> None:
    if server is not None:
        await server.stop(grace_s)
