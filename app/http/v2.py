"""The Open Inference Protocol (KServe V2) over HTTP/REST, beside ``/predict``
(``app/inference/tensors.py``
says what each model takes and gives). Every request goes through the same batching queues,
deadlines (``X-Request-Deadline-Ms``, or the request's ``parameters.timeout`` in µs) and limits
as ``/predict``; errors are the protocol's ``{"error": "..."}`` (``app/http/errors.py`` renders
every error under ``/v2/`` so) with the service's status
(400 a malformed request, 404 an unknown model or version, 413, 422 an unusable tensor, 503
with ``Retry-After``, 504)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

from app import openinference as v2
from app.admission import admit
from app.http import v2_body
from app.http.deps import state_of
from app.http.errors import ServiceRoute, documented
from app.http.requests import (
    DEADLINE_TEXT,
    body,
    deadline_ms,
    deadline_parameter,
    disconnected,
    header,
)

router = APIRouter(prefix="/v2", tags=["open inference protocol"], route_class=ServiceRoute)


class V2Error(BaseModel):
    error: str


class V2Tensor(BaseModel):
    name: str
    shape: list[int]
    datatype: str
    parameters: dict[str, Any] | None = None
    data: list[Any] | None = Field(None, description="flat or nested as the shape; absent "
                                   "when the tensor is sent raw (binary_data_size)")  # fmt: skip


class V2RequestedOutput(BaseModel):
    name: str
    parameters: dict[str, Any] | None = None


class V2InferRequest(BaseModel):
    id: str | None = None
    parameters: dict[str, Any] | None = None
    inputs: list[V2Tensor] = Field(min_length=1)  # tensors.parse refuses none (400)
    outputs: list[V2RequestedOutput] | None = None


class V2InferResponse(BaseModel):
    model_name: str
    model_version: str
    id: str | None = None
    outputs: list[V2Tensor]


class V2TensorMetadata(BaseModel):
    name: str
    datatype: str
    shape: list[int]


class V2ModelMetadata(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[V2TensorMetadata]
    outputs: list[V2TensorMetadata]


ERRORS = documented(
    V2Error,
    {
        400: "a malformed request or tensor",
        404: "no such model or version",
        413: "the body is over MMITF_MAX_BODY_BYTES",
        422: "a tensor the model cannot use (NaN, too many objects, ...)",
        503: "not ready, draining or overloaded (Retry-After)",
        504: "the deadline passed",
    },
)


@router.get("", summary="Server metadata")
async def server_metadata(request: Request) -> dict[str, Any]:
    return {"name": v2.SERVER_NAME, "version": request.app.version, "extensions": v2.EXTENSIONS}


@router.get("/health/live", summary="Server live")
async def live() -> dict[str, bool]:
    return {"live": True}


@router.get("/health/ready", summary="Server ready", responses={503: {"model": V2Error}})
async def ready(request: Request) -> Response:
    state = state_of(request)
    if state.status != "ready":
        return JSONResponse({"ready": False}, status_code=503, headers={"Retry-After": "1"})
    return JSONResponse({"ready": True})


@router.get("/models/{name}", summary="Model metadata", response_model=V2ModelMetadata,
            responses=ERRORS)  # fmt: skip
async def model_metadata(request: Request, name: str) -> Response:
    return _metadata(request, name, None)


@router.get("/models/{name}/versions/{version}", summary="Model metadata, one version",
            response_model=V2ModelMetadata, responses=ERRORS)  # fmt: skip
async def model_version_metadata(request: Request, name: str, version: str) -> Response:
    return _metadata(request, name, version)


def _metadata(request: Request, name: str, version: str | None) -> Response:
    return JSONResponse(v2.resolve(state_of(request), name, version).metadata())


@router.get("/models/{name}/ready", summary="Model ready", responses=ERRORS)
async def model_ready(request: Request, name: str) -> Response:
    return _ready(request, name, None)


@router.get("/models/{name}/versions/{version}/ready", summary="Model ready, one version",
            responses=ERRORS)  # fmt: skip
async def model_version_ready(request: Request, name: str, version: str) -> Response:
    return _ready(request, name, version)


def _ready(request: Request, name: str, version: str | None) -> Response:
    v2.resolve(state_of(request), name, version)  # 503 unless ready, 404 unless served
    return JSONResponse({"name": name, "ready": True})


_INFER: dict[str, Any] = {
    "summary": "Inference",
    "response_model": V2InferResponse,
    "responses": ERRORS,
    "openapi_extra": {
        # read by admit() as /predict reads it; it wins over the request's parameters.timeout
        "parameters": [
            deadline_parameter(DEADLINE_TEXT + "; it takes precedence over parameters.timeout")
        ],
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": {"$ref": "#/components/schemas/V2InferRequest"}},
                "application/octet-stream": {
                    "schema": {"type": "string", "format": "binary"},
                    "description": "the binary tensor extension: the JSON request (its length "
                    "in Inference-Header-Content-Length), then the raw tensors",
                },
            },
        },
    },
}


@router.post("/models/{name}/infer", **_INFER)
async def infer(request: Request, name: str) -> Response:
    return await _infer(request, name, None)


@router.post("/models/{name}/versions/{version}/infer", **_INFER)
async def infer_version(request: Request, name: str, version: str) -> Response:
    return await _infer(request, name, version)


_JSON = (b"content-type", b"application/json")


async def _infer(request: Request, name: str, version: str | None) -> Response:
    """An infer request: admitted from its head (:mod:`app.admission`), its tensors parsed and
    checked against the model's signature (``app/inference/tensors.py``), then served by the
    model's queue: ``{name}-keypoints`` as ``/predict`` serves keypoints, ``{name}`` by its
    graph's own queue."""
    state, scope = state_of(request), request.scope
    target = v2.resolve(state, name, version)
    admitted = admit(state, target.model.name, tensors=target.tensors, own_ms=deadline_ms(scope))
    data = await body(request, state.settings.max_body_bytes)
    req = v2_body.parse(data, header(scope, v2_body.HEADER_LENGTH.encode()), target.signature)
    admitted = admitted.with_timeout(req.timeout_ms)  # the header, when sent, wins
    gone = disconnected(request.receive)
    results, _ = await v2.infer(admitted.pipeline, target, req.tensors, admitted.deadline, gone)
    payload, head = v2_body.encode(name, target.version, req, results, target.signature)
    headers = (
        [_JSON]
        if head is None
        else [
            (b"content-type", b"application/octet-stream"),
            (b"inference-header-content-length", str(head).encode()),
        ]
    )
    response = Response(payload)
    response.raw_headers = [*headers, (b"content-length", str(len(payload)).encode())]
    return response
