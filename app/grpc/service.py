"""``inference.GRPCInferenceService``: the Open Inference Protocol's calls over gRPC, on the
service's own event loop, through the same models, batching queues, admission, deadlines and
limits as HTTP ``/v2`` (:mod:`app.openinference` decides what a name means and answers it).

A call's deadline is its gRPC deadline when it has one, else the request's
``parameters["timeout"]`` (µs), else ``MMITF_DEADLINE_MS`` (:mod:`app.admission`). A call the
client cancels while it waits gives up its place in the queue, as an HTTP request whose client
disconnects does.
"""

from __future__ import annotations

import asyncio
from typing import Any

from app import openinference as v2
from app.admission import admit
from app.errors import ServiceError
from app.gone import Gone
from app.grpc import inference_pb2 as pb
from app.grpc import tensors
from app.grpc.status import Handler, deadline_ms, unary
from app.state import ServiceState

SERVICE = "inference.GRPCInferenceService"


def cancelled(context: Any) -> Gone:
    """What resolves when the client cancels the call (or it ends otherwise)."""
    loop = asyncio.get_running_loop()
    done: asyncio.Future[None] = loop.create_future()

    def ended(_: Any) -> None:
        if not done.done():
            done.set_result(None)

    context.add_done_callback(ended)

    async def gone() -> None:
        await asyncio.shield(done)

    return gone


class InferenceService:
    """The calls' handlers; :meth:`handlers` gives them by method name, wrapped by
    :func:`app.grpc.status.unary` (request ids, keys, errors, metrics)."""

    def __init__(self, state: ServiceState, version: str) -> None:
        self.state = state
        self.version = version

    def handlers(self) -> dict[str, tuple[Handler, Any]]:
        """Method name -> (its wrapped handler, its request message type)."""
        calls = {
            "ServerLive": (self.server_live, pb.ServerLiveRequest),
            "ServerReady": (self.server_ready, pb.ServerReadyRequest),
            "ModelReady": (self.model_ready, pb.ModelReadyRequest),
            "ServerMetadata": (self.server_metadata, pb.ServerMetadataRequest),
            "ModelMetadata": (self.model_metadata, pb.ModelMetadataRequest),
            "ModelInfer": (self.model_infer, pb.ModelInferRequest),
        }
        return {
            name: (unary(self.state, f"/{SERVICE}/{name}", fn), message)
            for name, (fn, message) in calls.items()
        }

    async def server_live(self, request: Any, context: Any) -> Any:
        return pb.ServerLiveResponse(live=True)

    async def server_ready(self, request: Any, context: Any) -> Any:
        return pb.ServerReadyResponse(ready=self.state.status == "ready")

    async def model_ready(self, request: Any, context: Any) -> Any:
        """Ready or not, never an error: an unknown name or version, or a service that does
        not serve yet, is ``ready: false`` (HTTP answers those 404 and 503)."""
        try:
            v2.resolve(self.state, request.name, request.version)
        except ServiceError:
            return pb.ModelReadyResponse(ready=False)
        return pb.ModelReadyResponse(ready=True)

    async def server_metadata(self, request: Any, context: Any) -> Any:
        return pb.ServerMetadataResponse(
            name=v2.SERVER_NAME, version=self.version, extensions=v2.EXTENSIONS
        )

    async def model_metadata(self, request: Any, context: Any) -> Any:
        meta = v2.resolve(self.state, request.name, request.version).metadata()
        response = pb.ModelMetadataResponse(
            name=meta["name"], versions=meta["versions"], platform=meta["platform"]
        )
        for kind in ("inputs", "outputs"):
            for t in meta[kind]:
                getattr(response, kind).add(name=t["name"], datatype=t["datatype"],
                                            shape=t["shape"])  # fmt: skip
        return response

    async def model_infer(self, request: Any, context: Any) -> Any:
        """Admitted before its tensors are read (:mod:`app.admission`), then served as HTTP's
        infer is."""
        state = self.state
        target = v2.resolve(state, request.model_name, request.model_version)
        admitted = admit(
            state, target.model.name, tensors=target.tensors, own_ms=deadline_ms(context)
        )
        req = tensors.parse(request, target.signature)
        admitted = admitted.with_timeout(req.timeout_ms)  # the call's deadline, when set, wins
        results, _ = await v2.infer(
            admitted.pipeline, target, req.tensors, admitted.deadline, cancelled(context)
        )
        return tensors.encode(target.name, target.version, req, results, target.signature)
