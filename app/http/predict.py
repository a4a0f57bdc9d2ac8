"""POST /predict: which object each hand points at, from keypoints or from an image."""

from __future__ import annotations

import json
from typing import Any, get_args

import orjson
from fastapi import APIRouter, Request, Response
from pydantic import TypeAdapter, ValidationError
from starlette.datastructures import FormData, UploadFile
from starlette.requests import ClientDisconnect

from app.errors import (
    BadRequest,
    ClientGone,
    InvalidInput,
    PayloadTooLarge,
    UnsupportedMedia,
    _describe,
)
from app.http.deps import serving
from app.http.requests import (
    DEADLINE,
    DEADLINE_HEADER,
    DEADLINE_TEXT,
    content_type,
    disconnected,
    keypoints_answer,
    loads,
    read_body,
    wants_drawing,
)
from app.http.requests import params as read_params
from app.inference.engine import ModelName
from app.schemas import (
    MAX_QUERIES,
    MAX_QUERY_CHARS,
    ErrorResponse,
    ObjectIn,
    PredictParams,
    PredictResponse,
)

router = APIRouter(tags=["predict"])

_OBJECTS = TypeAdapter(list[ObjectIn])
_IMAGE_TYPES = ("image/jpeg", "image/png")
FRAME_TYPES = frozenset(("multipart/form-data", *_IMAGE_TYPES))  # served by frame_answer

_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse, "description": text}
    for code, text in {
        400: "the body is not valid JSON",
        413: "the body or the image is over a limit",
        415: "a content type other than JSON, multipart, JPEG or PNG",
        422: "the input cannot be used (landmarks, coordinates, objects, image)",
        503: "starting, draining, or the queue is full (see Retry-After)",
        504: "the request's deadline passed before it was served",
    }.items()
}


def _parameters() -> list[dict[str, Any]]:
    """The OpenAPI parameters, from the same model and constraint the handler parses with."""
    schema = PredictParams.model_json_schema()
    out = [
        {"name": name, "in": "query", "required": False, "schema": prop,
         "description": prop["description"]}
        for name, prop in schema["properties"].items()
    ]  # fmt: skip
    deadline = {**DEADLINE.json_schema(), "description": DEADLINE_TEXT}
    out.append({"name": DEADLINE_HEADER, "in": "header", "required": False, "schema": deadline,
                "description": DEADLINE_TEXT})  # fmt: skip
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
                    "required": ["image"],
                    "additionalProperties": False,  # refused (_read_form)
                    "properties": {
                        "image": {
                            "type": "string",
                            "format": "binary",
                            "description": "a JPEG or PNG frame",
                        },
                        "objects": {
                            "type": "string",
                            "description": "JSON list of {label, centroid | box}, as in the "
                            "JSON body's `objects`",
                            "contentMediaType": "application/json",
                            "contentSchema": {
                                "type": "array",
                                "items": {"$ref": "#/components/schemas/ObjectIn"},
                            },
                        },
                        "top_k": {"type": "integer", "minimum": 1},
                        "model": {"type": "string", "enum": list(get_args(ModelName))},
                    },
                }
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


FORM_FIELDS = ("image", "objects", "model", "top_k")


async def _read_form(
    form: FormData, limit: int
) -> tuple[bytes, list[ObjectIn] | None, str | None, int | None]:
    """The multipart fields: image bytes, objects, model and top_k. Any other field, or one of
    these twice, is refused, as the JSON body refuses unknown keys: a misspelt ``objects`` would
    otherwise send the frame to the object detector, and a second image would go unanswered."""
    image = form.get("image")
    if not isinstance(image, UploadFile):
        raise InvalidInput(
            "the multipart body needs a file field `image` (JPEG or PNG)", code="image_required"
        )
    unknown = sorted(set(form.keys()) - set(FORM_FIELDS))
    if unknown:
        raise InvalidInput(
            f"the multipart body has unknown fields {', '.join(map(repr, unknown))}; it takes "
            f"{', '.join(FORM_FIELDS)}"
        )
    for name in FORM_FIELDS:
        if (count := len(form.getlist(name))) > 1:
            hint = " (one frame a request: a camera's frames go to WS /stream)"
            raise InvalidInput(
                f"the multipart body has {count} `{name}` fields; send one"
                + (hint if name == "image" else "")
            )
    data = await image.read(limit + 1)
    objects = None
    raw_objects = form.get("objects")
    if raw_objects is not None:
        # a file part's bytes go to orjson as they are: it refuses any that are not UTF-8
        text = raw_objects if isinstance(raw_objects, str) else await raw_objects.read()
        try:
            objects = _OBJECTS.validate_python(loads(text, "the objects field"))
        except ValidationError as exc:
            raise InvalidInput(f"objects: {_describe(exc.errors())}") from exc
    model = form.get("model")
    chosen = model if isinstance(model, str) and model else None
    return data, objects, chosen, _int_field(form.get("top_k"), "top_k")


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


@router.post(
    "/predict",
    response_model=PredictResponse,
    responses=_ERRORS,
    openapi_extra=_BODY,
    summary="Which object each hand points at",
)
async def predict(request: Request) -> Response:
    """Keypoints and objects as JSON; or a JPEG / PNG frame, raw or as multipart with its objects.

    Each hand's objects come back ranked by score; the top token is the answer, the non-object
    token meaning "not pointing".
    """
    if content_type(request.scope) == "application/json":  # PredictFront serves these before
        state, _ = serving(request)
        answer = await keypoints_answer(state, request.scope, request.receive)
        return Response(answer, media_type="application/json")
    return await frame_answer(request)


async def frame_answer(request: Request) -> Response:
    """The answer to a frame: multipart with its objects, or a raw JPEG / PNG body (for any
    other content type, the 415). ``PredictFront`` serves frames with it before the routing, on
    a bare Starlette request; the route does when called without the front."""
    state, pipeline = serving(request)
    settings = state.settings
    params, deadline_ms = read_params(request.scope)
    model, top_k, scene = params.model, params.top_k, params.scene
    deadline = pipeline.deadline(deadline_ms)
    wanted = _queries(params.queries)
    drawn = wants_drawing(request.scope, params)
    kind = content_type(request.scope)
    if kind == "multipart/form-data":
        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > settings.max_body_bytes:
            raise PayloadTooLarge(
                f"the body is {declared} bytes; at most "
                f"{settings.max_body_bytes} are taken (MMITF_MAX_BODY_BYTES)"
            )
        try:
            form = await request.form(
                max_files=2, max_fields=8, max_part_size=settings.max_body_bytes
            )
        except ClientDisconnect as exc:
            raise ClientGone("the client disconnected while it sent the body") from exc
        except Exception as exc:  # python-multipart's and Starlette's parse errors
            raise BadRequest(f"the multipart body cannot be read: {exc}") from exc
        try:  # the form's files are closed however this ends
            data, objects, chosen, k = await _read_form(form, settings.max_body_bytes)
        finally:
            await form.close()
        chosen, k = model or chosen, top_k or k
    elif kind in _IMAGE_TYPES:
        data = await read_body(request.scope, request.receive, settings.max_body_bytes)
        objects, chosen, k = None, model, top_k
    else:
        raise UnsupportedMedia(
            f"content type {kind or '(none)'!r} is not taken: send application/json, "
            "multipart/form-data, image/jpeg or image/png"
        )
    args = (data, objects, k, chosen, deadline, disconnected(request.receive), wanted, scene)
    if not drawn:
        result = await pipeline.predict_image(*args)
        return Response(orjson.dumps(result), media_type="application/json")
    result, jpeg = await pipeline.predict_image_annotated(*args)
    summary = [
        {"index": h["index"], "pointing": h["pointing"],
         "target": h["target"] and {k: h["target"][k] for k in ("index", "label", "score")}}
        for h in result["hands"]
    ]  # fmt: skip
    return Response(jpeg, media_type="image/jpeg",
                    # ASCII-escaped: header values are Latin-1, labels may be anything
                    headers={"X-MMITF-Hands": json.dumps(summary, ensure_ascii=True)})  # fmt: skip
