"""The Open Inference Protocol (KServe V2) over HTTP/REST, beside ``/predict``
(``app/inference/tensors.py``
says what each model takes and gives). Every request goes through the same batching queues,
deadlines (``X-Request-Deadline-Ms``, or the request's ``parameters.timeout`` in µs) and limits
as ``/predict``; errors are the protocol's ``{"error": "..."}`` with the service's status
(400 a malformed request, 404 an unknown model or version, 413, 422 an unusable tensor, 503
with ``Retry-After``, 504)."""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
import orjson
from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field, ValidationError
from starlette.types import Receive, Scope

from app.errors import ClientGone, InvalidInput, ServiceError, _describe
from app.http.deps import ready_pipeline
from app.http.requests import disconnected, header, params, read_body
from app.inference import tensors as oip
from app.inference.engine import LoadedModel
from app.pipeline import Pipeline
from app.schemas import PredictRequest
from app.state import ServiceState

router = APIRouter(prefix="/v2", tags=["open inference protocol"])


class NotFound(ServiceError):
    status = 404
    code = "not_found"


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
    inputs: list[V2Tensor]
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


ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": V2Error, "description": text}
    for code, text in {
        400: "a malformed request or tensor",
        404: "no such model or version",
        413: "the body is over MMITF_MAX_BODY_BYTES",
        422: "a tensor the model cannot use (NaN, too many objects, ...)",
        503: "not ready, draining or overloaded (Retry-After)",
        504: "the deadline passed",
    }.items()
}


def _error(err: ServiceError) -> JSONResponse:
    return JSONResponse({"error": err.message}, status_code=err.status, headers=err.headers())


async def _protocol(work: Callable[[], Awaitable[Response]]) -> Response:
    """``work``'s response, or its error in the protocol's shape (a client gone: a 499)."""
    try:
        return await work()
    except ServiceError as err:
        return _error(err)
    except ClientGone:
        return Response(status_code=499)


def _state(request: Request) -> ServiceState:
    state: ServiceState = request.app.state.service
    return state


def _resolve(state: ServiceState, name: str, version: str | None) -> tuple[LoadedModel, bool]:
    """The loaded model a V2 name means, and whether it is its keypoints model."""
    predictor = ready_pipeline(state).predictor
    base, keypoints = name, False
    if name not in predictor.models and name.endswith(oip.KEYPOINTS_SUFFIX):
        base, keypoints = name[: -len(oip.KEYPOINTS_SUFFIX)], True
    model = predictor.models.get(base)
    if model is None:
        raise NotFound(f"no model {name!r}; served: {', '.join(v2_names(state))}")
    if version is not None and version != model.version:
        raise NotFound(f"model {name!r} has version {model.version}, not {version!r}")
    return model, keypoints


def v2_names(state: ServiceState) -> list[str]:
    models = state.predictor.models if state.predictor is not None else {}
    return [n for m in sorted(models) for n in (m, m + oip.KEYPOINTS_SUFFIX)]


def _signature(state: ServiceState, model: LoadedModel, keypoints: bool) -> oip.Signature:
    if keypoints:
        return oip.KEYPOINTS_SIGNATURE
    assert state.predictor is not None
    return state.predictor.signatures[model.name]


@router.get("", summary="Server metadata")
async def server_metadata(request: Request) -> dict[str, Any]:
    return {"name": "mmitf", "version": request.app.version, "extensions": ["binary_tensor_data"]}


@router.get("/health/live", summary="Server live")
async def live() -> dict[str, bool]:
    return {"live": True}


@router.get("/health/ready", summary="Server ready", responses={503: {"model": V2Error}})
async def ready(request: Request) -> Response:
    state = _state(request)
    if state.status != "ready":
        return JSONResponse({"ready": False}, status_code=503, headers={"Retry-After": "1"})
    return JSONResponse({"ready": True})


@router.get("/models/{name}", summary="Model metadata", response_model=V2ModelMetadata,
            responses=ERRORS)  # fmt: skip
async def model_metadata(request: Request, name: str) -> Response:
    return await _protocol(lambda: _metadata(request, name, None))


@router.get("/models/{name}/versions/{version}", summary="Model metadata, one version",
            response_model=V2ModelMetadata, responses=ERRORS)  # fmt: skip
async def model_version_metadata(request: Request, name: str, version: str) -> Response:
    return await _protocol(lambda: _metadata(request, name, version))


async def _metadata(request: Request, name: str, version: str | None) -> Response:
    state = _state(request)
    model, keypoints = _resolve(state, name, version)
    platform = "mmitf_keypoints" if keypoints else "onnxruntime_onnx"
    sig = _signature(state, model, keypoints)
    return JSONResponse(oip.model_metadata(name, model.version, platform, sig))


@router.get("/models/{name}/ready", summary="Model ready", responses=ERRORS)
async def model_ready(request: Request, name: str) -> Response:
    return await _protocol(lambda: _ready(request, name, None))


@router.get("/models/{name}/versions/{version}/ready", summary="Model ready, one version",
            responses=ERRORS)  # fmt: skip
async def model_version_ready(request: Request, name: str, version: str) -> Response:
    return await _protocol(lambda: _ready(request, name, version))


async def _ready(request: Request, name: str, version: str | None) -> Response:
    _resolve(_state(request), name, version)  # 503 unless ready, 404 unless served
    return JSONResponse({"name": name, "ready": True})


_INFER: dict[str, Any] = {
    "summary": "Inference",
    "response_model": V2InferResponse,
    "responses": ERRORS,
    "openapi_extra": {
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
        }
    },
}


@router.post("/models/{name}/infer", **_INFER)
async def infer(request: Request, name: str) -> Response:
    return _response(*await answer_infer(_state(request), request.scope, request.receive, name))


@router.post("/models/{name}/versions/{version}/infer", **_INFER)
async def infer_version(request: Request, name: str, version: str) -> Response:
    state, scope, receive = _state(request), request.scope, request.receive
    return _response(*await answer_infer(state, scope, receive, name, version))


def _response(status: int, body: bytes, headers: list[tuple[bytes, bytes]]) -> Response:
    r = Response(body, status_code=status)
    r.raw_headers = [*headers, (b"content-length", str(len(body)).encode())]
    return r


INFER_ROUTE = "/v2/models/{name}/infer"


def infer_target(path: str) -> tuple[str, str | None] | None:
    """The model and version of an infer path (``/v2/models/{name}[/versions/{v}]/infer``)."""
    if not (path.startswith("/v2/models/") and path.endswith("/infer")):
        return None
    parts = path[len("/v2/models/") : -len("/infer")].split("/")
    if len(parts) == 1 and parts[0]:
        return parts[0], None
    if len(parts) == 3 and parts[1] == "versions" and parts[0] and parts[2]:
        return parts[0], parts[2]
    return None


async def answer_infer(
    state: ServiceState, scope: Scope, receive: Receive, name: str, version: str | None = None
) -> tuple[int, bytes, list[tuple[bytes, bytes]]]:
    """An infer request's answer: its status, body and headers (errors in the protocol's shape,
    a client gone a bodiless 499). The one implementation: ``app/http/requests.py``'s front
    serves infer requests with it before the routing, the routes above when called directly."""
    try:
        return await _infer(state, scope, receive, name, version)
    except ServiceError as err:
        headers = [(k.lower().encode(), v.encode()) for k, v in err.headers().items()]
        return err.status, orjson.dumps({"error": err.message}), [_JSON, *headers]
    except ClientGone:
        return 499, b"", []


_JSON = (b"content-type", b"application/json")


async def _infer(
    state: ServiceState, scope: Scope, receive: Receive, name: str, version: str | None
) -> tuple[int, bytes, list[tuple[bytes, bytes]]]:
    model, keypoints = _resolve(state, name, version)
    pipeline = ready_pipeline(state)
    _, deadline_ms = params(scope)
    body = await read_body(scope, receive, state.settings.max_body_bytes)
    sig = _signature(state, model, keypoints)
    req = oip.parse(body, header(scope, oip.HEADER_LENGTH.encode()), sig)
    deadline = pipeline.deadline(deadline_ms if deadline_ms is not None else req.timeout_ms)
    gone = disconnected(receive)
    if keypoints:
        results = await _keypoints(pipeline, model, req.tensors, deadline, gone)
    else:
        results, _ = await pipeline.predictor.infer_tensors(model.name, req.tensors, deadline, gone)
    payload, head = oip.encode(name, model.version, req, results, sig)
    if head is None:
        return 200, payload, [_JSON]
    return 200, payload, [(b"content-type", b"application/octet-stream"),
                          (b"inference-header-content-length", str(head).encode())]  # fmt: skip


async def _keypoints(
    pipeline: Pipeline,
    model: LoadedModel,
    tensors: dict[str, np.ndarray[Any, Any]],
    deadline: float,
    gone: Any,
) -> dict[str, np.ndarray[Any, Any]]:
    """``/predict``'s checks and answer for a controller's tensors: each hand's scores and
    probabilities over the objects in their order, then "not pointing"."""
    width, height = (int(v) for v in tensors["image_size"])
    doc = {
        "image": {"width": width, "height": height},
        "hands": [{"landmarks": lm} for lm in tensors["landmarks"].tolist()],
        "objects": [{"centroid": c} for c in tensors["centroids"].tolist()],
    }
    try:
        req = PredictRequest.model_validate(doc)
    except ValidationError as exc:
        raise InvalidInput(_describe(exc.errors())) from exc
    scene = pipeline.keypoints_scene(req)
    scored, _ = await pipeline.predictor.score(model.name, scene, deadline, gone)
    tokens = len(scene.objects) + 1
    scores = np.array([h.scores for h in scored], dtype=np.float32).reshape(-1, tokens)
    probs = np.array([h.probabilities for h in scored], dtype=np.float32).reshape(-1, tokens)
    return {"scores": scores, "probabilities": probs}
