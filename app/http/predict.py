"""POST /predict: which object each hand points at, from keypoints or from an image.

One route for three bodies: keypoints as JSON, a frame as multipart with its objects, or a raw
JPEG / PNG frame. It is admitted from its head first (:mod:`app.admission`), then read by its
content type. The query parameters and the deadline header are read by hand
(``app/http/requests.py``) from the same model the OpenAPI document shows them from: FastAPI
would validate each declared parameter on its own even when a request sends none, as robots
mostly do (``bench/overheads.py`` times both).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from typing import Any, get_args

import orjson
from fastapi import APIRouter, Request, Response
from starlette.datastructures import FormData, UploadFile

from app.admission import Admitted, admit
from app.errors import InvalidInput, UnsupportedMedia
from app.http.deps import state_of
from app.http.errors import ServiceRoute, documented
from app.http.requests import (
    body,
    content_type,
    deadline_ms,
    deadline_parameter,
    disconnected,
    form,
    header,
    loads,
    query,
)
from app.inference.engine import ModelName
from app.observation import camera_in, keypoints_request, objects_in
from app.pipeline import ImageRequest
from app.schemas.answers import ErrorResponse, PredictResponse
from app.schemas.requests import (
    MAX_QUERIES,
    MAX_QUERY_CHARS,
    CameraIn,
    ObjectIn,
    PredictParams,
    PredictRequest,
)

router = APIRouter(tags=["predict"], route_class=ServiceRoute)
_NO_PARAMS = PredictParams()

_IMAGE_TYPES = ("image/jpeg", "image/png")
FRAME_TYPES = frozenset(("multipart/form-data", *_IMAGE_TYPES))

_ANNOTATED: dict[str, Any] = {
    "description": "the answer as JSON; with annotate (or an Accept of image/jpeg and not "
    "JSON) on a frame, the frame as a JPEG with the answer drawn on it",
    "content": {"image/jpeg": {"schema": {"type": "string", "format": "binary"}}},
    "headers": {
        "X-MMITF-Hands": {
            "description": "with the JPEG: each hand's index, pointing and target, as JSON",
            "schema": {"type": "string"},
        }
    },
}
_ERRORS = documented(
    ErrorResponse,
    {
        400: "the body is not valid JSON",
        413: "the body or the image is over a limit",
        415: "a content type other than JSON, multipart, JPEG or PNG",
        422: "the input cannot be used (landmarks, coordinates, objects, image)",
        503: "starting, draining, or the queue is full (see Retry-After)",
        504: "the request's deadline passed before it was served",
    },
)


def _parameters() -> list[dict[str, Any]]:
    """The OpenAPI parameters, from the same model and constraint the handler parses with."""
    schema = PredictParams.model_json_schema()
    out = [
        {"name": name, "in": "query", "required": False, "schema": prop,
         "description": prop["description"]}
        for name, prop in schema["properties"].items()
    ]  # fmt: skip
    out.append(deadline_parameter())
    return out


_BODY = {
    "parameters": _parameters(),
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/PredictRequest"}},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "additionalProperties": False,  # refused (_read_form)
                    "properties": {
                        "image": {
                            "type": "string",
                            "format": "binary",
                            "description": "a JPEG or PNG frame",
                        },
                        # a part holding JSON (the encoding below): a JSON text that is not
                        # such a list is refused, 400 or 422 as the JSON body's would be
                        "objects": {
                            "type": "array",
                            "items": {"$ref": "#/components/schemas/ObjectIn"},
                            "description": "JSON list of {label, centroid | box}, as in the "
                            "JSON body's `objects`",
                        },
                        "top_k": {"type": "integer", "minimum": 1},
                        "model": {"type": "string", "enum": list(get_args(ModelName))},
                        "camera": {
                            "$ref": "#/components/schemas/CameraIn",
                            "description": "JSON: the colour camera, for answers in metres "
                            "(docs/depth.md)",
                        },
                        "keypoints": {
                            "$ref": "#/components/schemas/PredictRequest",
                            "description": "instead of image (and then beside depth alone): "
                            "a controller's keypoints, the JSON body, for a depth frame",
                        },
                        "depth": {
                            "type": "string",
                            "format": "binary",
                            "description": "with camera: a 16-bit single-channel PNG aligned "
                            "with the frame pixel for pixel, camera.depth_scale metres a unit "
                            "(millimetres, as RealSense and Azure Kinect write them); 0: no "
                            "reading",
                        },
                    },
                },
                "encoding": {
                    "objects": {"contentType": "application/json"},
                    "camera": {"contentType": "application/json"},
                    "keypoints": {"contentType": "application/json"},
                    "depth": {"contentType": "image/png"},
                },
            },
            "image/jpeg": {"schema": {"type": "string", "format": "binary"}},
            "image/png": {"schema": {"type": "string", "format": "binary"}},
        },
    },
}


def _int_field(value: Any, name: str) -> int | None:
    if value is None or value == "":
        return None
    try:
        number = int(str(value))
    except ValueError as exc:
        raise InvalidInput(f"{name} must be an integer") from exc
    if number < 1:
        raise InvalidInput(f"{name} must be at least 1")
    return number


FORM_FIELDS = ("image", "objects", "model", "top_k", "camera", "depth", "keypoints")
KEYPOINTS_FIELDS = ("keypoints", "depth")


@dataclass(frozen=True)
class FormParts:
    image: bytes
    objects: list[ObjectIn] | None
    model: str | None
    top_k: int | None
    camera: CameraIn | None
    depth: bytes | None
    keypoints: PredictRequest | None = None


async def _json_part(part: str | UploadFile) -> bytes | str:
    # a file part's bytes go to orjson as they are: it refuses any that are not UTF-8
    return part if isinstance(part, str) else await part.read()


async def _read_form(fields: FormData, limit: int) -> FormParts:
    """The multipart fields. Any other field, or one of these twice, is refused, as the JSON
    body refuses unknown keys: a misspelt ``objects`` would otherwise send the frame to the
    object detector, and a second image would go unanswered."""
    image, keypoints = fields.get("image"), fields.get("keypoints")
    if not isinstance(image, UploadFile) and keypoints is None:
        raise InvalidInput(
            "the multipart body needs a file field `image` (JPEG or PNG), or `keypoints` (the "
            "JSON body) with `depth`",
            code="image_required",
        )
    unknown = sorted(set(fields.keys()) - set(FORM_FIELDS))
    if unknown:
        raise InvalidInput(
            f"the multipart body has unknown fields {', '.join(map(repr, unknown))}; it takes "
            f"{', '.join(FORM_FIELDS)}"
        )
    for name in FORM_FIELDS:
        if (count := len(fields.getlist(name))) > 1:
            hint = " (one frame a request: a camera's frames go to WS /stream)"
            raise InvalidInput(
                f"the multipart body has {count} `{name}` fields; send one"
                + (hint if name == "image" else "")
            )
    depth = fields.get("depth")
    if depth is not None and not isinstance(depth, UploadFile):
        raise InvalidInput("depth must be a file part: the 16-bit PNG", code="invalid_depth")
    depth_bytes = None if depth is None else await depth.read(limit + 1)
    if keypoints is not None:  # a controller's landmarks and a depth frame
        others = sorted(set(fields.keys()) - set(KEYPOINTS_FIELDS))
        if others:
            raise InvalidInput(
                f"with keypoints the multipart body takes depth alone, not "
                f"{', '.join(map(repr, others))}: the rest is in the keypoints JSON (its "
                "objects, top_k, model and camera)"
            )
        req = keypoints_request(loads(await _json_part(keypoints), "the keypoints field"))
        return FormParts(b"", None, None, None, None, depth_bytes, req)
    if not isinstance(image, UploadFile):
        raise InvalidInput("image must be a file part: the JPEG or PNG", code="image_required")
    data = await image.read(limit + 1)
    objects = None
    raw_objects = fields.get("objects")
    if raw_objects is not None:
        objects = objects_in(loads(await _json_part(raw_objects), "the objects field"))
    camera = None
    raw_camera = fields.get("camera")
    if raw_camera is not None:
        camera = camera_in(loads(await _json_part(raw_camera), "the camera field"))
    model = fields.get("model")
    chosen = model if isinstance(model, str) and model else None
    return FormParts(
        data, objects, chosen, _int_field(fields.get("top_k"), "top_k"), camera, depth_bytes
    )


def _queries(raw: str | None) -> list[str] | None:
    """``?queries=mug,red cube`` as a list. ``PredictParams`` has checked it against
    ``QUERIES_PATTERN`` (a 422 naming the limits); this splits it the way the pattern reads it."""
    if raw is None:
        return None
    out = [q.strip(" \t") for q in raw.split(",")]
    if not all(out) or len(out) > MAX_QUERIES or any(len(q) > MAX_QUERY_CHARS for q in out):
        raise InvalidInput(  # only when called without the model's check
            f"queries: at most {MAX_QUERIES} comma-separated queries of 1 to {MAX_QUERY_CHARS} "
            "characters each"
        )
    return out


def wants_drawing(request: Request, params: PredictParams) -> bool:
    """``annotate=true``, or an ``Accept`` that takes a JPEG and not JSON."""
    accept = header(request.scope, b"accept") or ""
    return params.annotate or ("image/jpeg" in accept and "application/json" not in accept)


@router.post(
    "/predict",
    response_model=PredictResponse,
    responses={200: _ANNOTATED, **_ERRORS},
    openapi_extra=_BODY,
    summary="Which object each hand points at",
)
async def predict(request: Request) -> Response:
    """Keypoints and objects as JSON; or a JPEG / PNG frame, raw or as multipart with its objects.

    Each hand's objects come back ranked by score; the top token is the answer, the non-object
    token meaning "not pointing".
    """
    params = query(request.scope, PredictParams, _NO_PARAMS)
    admitted = admit(state_of(request), params.model, own_ms=deadline_ms(request.scope))
    kind = content_type(request.scope)
    if kind == "application/json":
        return await _keypoints(request, params, admitted)
    if kind in FRAME_TYPES:
        return await _frame(request, kind, params, admitted)
    raise UnsupportedMedia(
        f"content type {kind or '(none)'!r} is not taken: send application/json, "
        "multipart/form-data, image/jpeg or image/png"
    )


async def _keypoints(request: Request, params: PredictParams, admitted: Admitted) -> Response:
    if wants_drawing(request, params):
        raise _annotate_needs_image()
    data = await body(request, state_of(request).settings.max_body_bytes)
    req = keypoints_request(loads(data, "the body"))
    gone = disconnected(request.receive)
    result = await admitted.pipeline.predict_keypoints(req, params.model, admitted.deadline, gone)
    return Response(orjson.dumps(result), media_type="application/json")


def _annotate_needs_image() -> InvalidInput:
    return InvalidInput(
        "annotate draws on an image: send a JPEG or PNG frame, or leave annotate out",
        code="annotate_needs_image",
    )


async def _frame(
    request: Request, kind: str, params: PredictParams, admitted: Admitted
) -> Response:
    """A frame: multipart with its objects, or a raw JPEG / PNG body."""
    limit = state_of(request).settings.max_body_bytes
    parts = FormParts(b"", None, params.model, params.top_k, None, None)
    if kind == "multipart/form-data":
        fields = await form(request, limit, max_files=4, max_fields=8)
        try:  # the form's files are closed however this ends
            parts = await _read_form(fields, limit)
        finally:
            await fields.close()
        if parts.keypoints is not None:
            if wants_drawing(request, params):
                raise _annotate_needs_image()
            result = await admitted.pipeline.predict_keypoints(
                parts.keypoints, params.model, admitted.deadline,
                disconnected(request.receive), depth=parts.depth,
            )  # fmt: skip
            return Response(orjson.dumps(result), media_type="application/json")
    else:
        parts = replace(parts, image=await body(request, limit))
    req = ImageRequest(
        parts.image,
        parts.objects,
        params.top_k or parts.top_k,
        params.model or parts.model,
        _queries(params.queries),
        params.scene,
        camera=parts.camera,
        depth=parts.depth,
    )
    pipeline, gone = admitted.pipeline, disconnected(request.receive)
    if not wants_drawing(request, params):
        result = await pipeline.predict_image(req, admitted.deadline, gone)
        return Response(orjson.dumps(result), media_type="application/json")
    result, jpeg = await pipeline.predict_image_annotated(req, admitted.deadline, gone)
    summary = [
        {"index": h["index"], "pointing": h["pointing"],
         "target": h["target"] and {k: h["target"][k] for k in ("index", "label", "score")}}
        for h in result["hands"]
    ]  # fmt: skip
    return Response(jpeg, media_type="image/jpeg",
                    # ASCII-escaped: header values are Latin-1, labels may be anything
                    headers={"X-MMITF-Hands": json.dumps(summary, ensure_ascii=True)})  # fmt: skip
