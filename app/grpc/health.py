"""``grpc.health.v1.Health``: the standard health check, for Kubernetes' ``grpc`` probe,
``grpc_health_probe`` and load balancers. The server (``""``) and the inference service are
``SERVING`` while the service is ready (``/readyz`` answers 200), ``NOT_SERVING`` while it
starts, drains or is degraded; any other service name is ``NOT_FOUND`` (``Check``) or
``SERVICE_UNKNOWN`` (``Watch``, which sends the status, then each change, until the call ends).
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any

import grpc

from app.grpc import health_pb2 as pb
from app.grpc.service import SERVICE
from app.state import ServiceState

NAME = "grpc.health.v1.Health"
KNOWN = ("", SERVICE)
WATCH_EVERY_S = 0.5
Status = pb.HealthCheckResponse


class HealthService:
    def __init__(self, state: ServiceState) -> None:
        self.state = state

    def status(self, service: str) -> Any:
        if service not in KNOWN:
            return Status.SERVICE_UNKNOWN
        return Status.SERVING if self.state.status == "ready" else Status.NOT_SERVING

    async def check(self, request: Any, context: Any) -> Any:
        status = self.status(request.service)
        if status == Status.SERVICE_UNKNOWN:
            await context.abort(grpc.StatusCode.NOT_FOUND, f"no service {request.service!r}")
        return Status(status=status)

    async def watch(self, request: Any, context: Any) -> AsyncIterator[Any]:
        last = None
        while True:
            status = self.status(request.service)
            if status != last:
                yield Status(status=status)
                last = status
            await asyncio.sleep(WATCH_EVERY_S)
