"""POST /predict: which object each hand points at, from keypoints or from an image."""

from __future__ import annotations

import json
import time
from collections.abc import Awaitable, Callable
from typing import Annotated, Any, get_args

import orjson
from fastapi import APIRouter, Request, Response
from pydantic import Field, TypeAdapter, ValidationError
from starlette.datastructures import FormData, UploadFile
from starlette.requests import ClientDisconnect

from app.engine import ModelName
from app.errors import (
    BadRequest,
    ClientGone,
    DeadlineExceeded,
    InvalidInput,
    PayloadTooLarge,
    ServiceError,
    Unavailable,
    UnsupportedMedia,
    _describe,
)
from app.routes.deps import serving
from app.schemas import (
    MAX_QUERIES,
    MAX_QUERY_CHARS,
    ErrorResponse,
    ObjectIn,
    PredictParams,
    PredictRequest,
    PredictResponse,
)

router = APIRouter(tags=["predict"])

_OBJECTS = TypeAdapter(list[ObjectIn])
_IMAGE_TYPES = ("image/jpeg", "image/png")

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

DEADLINE_HEADER = "x-request-deadline-ms"
_DEADLINE_TEXT = "serve within this many ms, or answer 504"
_DEADLINE = TypeAdapter(Annotated[float, Field(gt=0, allow_inf_nan=False)])
_NO_PARAMS = PredictParams()


def _parameters() -> list[dict[str, Any]]:
    """The OpenAPI parameters, from the same model and constraint the handler parses with."""
    schema = PredictParams.model_json_schema()
    out = [
        {"name": name, "in": "query", "required": False, "schema": prop,
         "description": prop["description"]}
        for name, prop in schema["properties"].items()
    ]  # fmt: skip
    deadline = {**_DEADLINE.json_schema(), "description": _DEADLINE_TEXT}
    out.append({"name": DEADLINE_HEADER, "in": "header", "required": False, "schema": deadline,
                "description": _DEADLINE_TEXT})  # fmt: skip
    return out


def _params(request: Request) -> tuple[PredictParams, float | None]:
    """The query parameters and the deadline header, checked (422 naming the parameter).

    Parsed here rather than declared to FastAPI, which validates each declared parameter on its
    own even when a request sends none, as robots mostly do (``bench/overheads.py`` times
    both)."""
    params = _NO_PARAMS
    if request.scope.get("query_string"):
        try:
            params = PredictParams.model_validate(dict(request.query_params))
        except ValidationError as exc:
            errors = [{**e, "loc": ("query", *e["loc"])} for e in exc.errors()]
            raise InvalidInput(_describe(errors)) from exc
    raw = request.headers.get(DEADLINE_HEADER)
    if raw is None:
        return params, None
    try:
        return params, _DEADLINE.validate_python(raw, strict=False)
    except ValidationError as exc:
        errors = [{**e, "loc": ("header", DEADLINE_HEADER)} for e in exc.errors()]
        raise InvalidInput(_describe(errors)) from exc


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


async def _read_body(request: Request, limit: int) -> bytes:
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise PayloadTooLarge(
            f"the body is {declared} bytes; at most {limit} are taken (MMITF_MAX_BODY_BYTES)"
        )
    chunks, size = [], 0
    try:
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise PayloadTooLarge(f"the body is over {limit} bytes (MMITF_MAX_BODY_BYTES)")
            chunks.append(chunk)
    except ClientDisconnect as exc:
        raise ClientGone("the client disconnected while it sent the body") from exc
    return b"".join(chunks)


def _loads(data: bytes | str, what: str) -> Any:
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError as exc:
        if _reads_with_nan_or_infinity(data):
            raise InvalidInput(
                f"{what} holds NaN or Infinity: coordinates must be finite numbers",
                code="invalid_coordinates",
            ) from exc
        raise BadRequest(f"{what} is not valid JSON: {exc}") from exc


def _reads_with_nan_or_infinity(data: bytes | str) -> bool:
    """Whether Python's json, which takes NaN and Infinity (orjson rightly refuses them), reads
    ``data`` and meets one of them. Anything else orjson refused stays bad JSON: nesting deeper
    than it takes, or a body that is not UTF-8 (Python's json would read UTF-16 bytes)."""
    met = False

    def constant(_name: str) -> float:
        nonlocal met
        met = True
        return 0.0

    try:
        json.loads(data, parse_constant=constant)
    except (ValueError, RecursionError):
        return False
    return met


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


def _disconnected(request: Request) -> Callable[[], Awaitable[None]]:
    """Resolves once the client has gone (the body is read by then, so the next ASGI message is
    the disconnect)."""

    async def wait() -> None:
        while True:
            message = await request.receive()
            if message["type"] == "http.disconnect":
                return

    return wait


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
            objects = _OBJECTS.validate_python(_loads(text, "the objects field"))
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


_DEADLINE_KEY = DEADLINE_HEADER.encode()


def shed_early(scope: Any, state: Any) -> ServiceError | None:
    """The 503 a ``POST /predict`` would get from the batching queue's admission, decided from
    the request's head alone, before routing, body or validation: under overload most requests
    are refused, and a refusal must cost a fraction of a served request, or refusing them
    would itself take the CPU the admitted ones need (``tests/test_faults.py``). ``None``: let
    the route decide (not started, draining, another model asked for by name, a malformed
    deadline: the route answers those with their own errors)."""
    predictor = state.predictor
    if (
        predictor is None
        or not state.ready
        or state.draining
        or scope["method"] != "POST"
        or b"model=" in scope.get("query_string", b"")
    ):
        return None
    ms = state.settings.deadline_ms
    for key, value in scope["headers"]:
        if key == _DEADLINE_KEY:
            try:
                ms = float(value)
            except ValueError:
                return None
            if not 0 < ms < float("inf"):
                return None
    try:
        predictor.admit(None, 1, time.monotonic() + ms / 1000.0)
    except (Unavailable, DeadlineExceeded) as err:
        return err
    return None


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
    state, pipeline = serving(request)
    settings = state.settings
    params, deadline_ms = _params(request)
    model, top_k, annotate, scene = params.model, params.top_k, params.annotate, params.scene
    deadline = pipeline.deadline(deadline_ms)
    wanted = _queries(params.queries)
    accept = request.headers.get("accept", "")
    drawn = annotate or ("image/jpeg" in accept and "application/json" not in accept)
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type == "application/json":
        if drawn:
            raise InvalidInput(
                "annotate draws on an image: send a JPEG or PNG frame, or leave annotate out",
                code="annotate_needs_image",
            )
        body = await _read_body(request, settings.max_body_bytes)
        try:
            req = PredictRequest.model_validate(_loads(body, "the body"))
        except ValidationError as exc:
            raise InvalidInput(_describe(exc.errors())) from exc
        result = await pipeline.predict_keypoints(req, model, deadline, _disconnected(request))
        return Response(orjson.dumps(result), media_type="application/json")
    if content_type == "multipart/form-data":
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
    elif content_type in _IMAGE_TYPES:
        data = await _read_body(request, settings.max_body_bytes)
        objects, chosen, k = None, model, top_k
    else:
        raise UnsupportedMedia(
            f"content type {content_type or '(none)'!r} is not taken: send application/json, "
            "multipart/form-data, image/jpeg or image/png"
        )
    args = (data, objects, k, chosen, deadline, _disconnected(request), wanted, scene)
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
