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

import numpy as np
from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field, ValidationError

from app.errors import InvalidInput, ServiceError, _describe
from app.http.admission import admit
from app.http.deps import state_of
from app.http.errors import ServiceRoute, documented
from app.http.requests import DEADLINE_TEXT, body, deadline_parameter, disconnected, header
from app.inference import tensors as oip
from app.inference.engine import LoadedModel
from app.pipeline import Pipeline
from app.schemas import PredictRequest
from app.state import ServiceState

router = APIRouter(prefix="/v2", tags=["open inference protocol"], route_class=ServiceRoute)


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


def _resolve(state: ServiceState, name: str, version: str | None) -> tuple[LoadedModel, bool]:
    """The loaded model a V2 name means, and whether it is its keypoints model."""
    predictor = state.serving().predictor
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
    state = state_of(request)
    model, keypoints = _resolve(state, name, version)
    platform = "mmitf_keypoints" if keypoints else "onnxruntime_onnx"
    sig = _signature(state, model, keypoints)
    return JSONResponse(oip.model_metadata(name, model.version, platform, sig))


@router.get("/models/{name}/ready", summary="Model ready", responses=ERRORS)
async def model_ready(request: Request, name: str) -> Response:
    return _ready(request, name, None)


@router.get("/models/{name}/versions/{version}/ready", summary="Model ready, one version",
            responses=ERRORS)  # fmt: skip
async def model_version_ready(request: Request, name: str, version: str) -> Response:
    return _ready(request, name, version)


def _ready(request: Request, name: str, version: str | None) -> Response:
    _resolve(state_of(request), name, version)  # 503 unless ready, 404 unless served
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
    """An infer request: admitted from its head (``app/http/admission.py``), its tensors parsed
    and checked against the model's signature (``app/inference/tensors.py``), then served by
    the model's queue: ``{name}-keypoints`` as ``/predict`` serves keypoints, ``{name}`` by
    its graph's own queue."""
    state, scope = state_of(request), request.scope
    model, keypoints = _resolve(state, name, version)
    admitted = admit(state, scope, model.name, tensors=not keypoints)
    sig = _signature(state, model, keypoints)
    data = await body(request, state.settings.max_body_bytes)
    req = oip.parse(data, header(scope, oip.HEADER_LENGTH.encode()), sig)
    deadline = admitted.deadline
    if admitted.header_ms is None and req.timeout_ms is not None:  # the header wins
        deadline = admitted.pipeline.deadline(req.timeout_ms)
    pipeline, gone = admitted.pipeline, disconnected(request.receive)
    if keypoints:
        results = await _keypoints(pipeline, model, req.tensors, deadline, gone)
    else:
        results, _ = await pipeline.predictor.infer_tensors(model.name, req.tensors, deadline, gone)
    payload, head = oip.encode(name, model.version, req, results, sig)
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
