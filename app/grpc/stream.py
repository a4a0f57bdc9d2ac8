"""``ModelStreamInfer``: a stream session (:mod:`app.streams.session`) over one long-lived gRPC
stream per camera, with the websocket's rules (``docs/api.md``, "Streams").

Each request is a ``ModelInferRequest`` for any protocol model: ``{name}-image`` for a camera's
frames (its ``centroids`` or ``boxes``, else the stream's objects, else the detector's),
``{name}-keypoints`` for a controller's hands, or a graph. A request's parameters may also carry
what the websocket's messages do: ``objects`` (a string, the JSON list) fixes the stream's
objects; any of ``top_k``, ``max_hands``, ``camera`` (a string, the JSON object) and the event
settings configures the stream as a config message does (each left out takes its default). An
image request's own ``camera`` and ``depth`` (or ``depth_png``) tensors come with its frame. A
request with such parameters and no inputs is only that, and gets no answer.

Each served request is answered with its ``id``, and its response's parameters carry ``seq``,
``dropped`` and, for the image and keypoints kinds, ``events`` (JSON). A request that fails is
answered with ``error_message`` (and its ``id``); the stream goes on. The stream ends with the
status :func:`app.rendering.grpc_status` gives its reason: ``UNAVAILABLE`` and ``retry-after`` on
a drain, ``RESOURCE_EXHAUSTED`` on a flood or without a place.
"""

from __future__ import annotations

import time
from collections.abc import AsyncIterator
from typing import Any

import orjson

from app import openinference as v2
from app.errors import BadRequest, ServiceError, request_id
from app.grpc import inference_pb2 as pb
from app.grpc import tensors
from app.grpc.service import SERVICE
from app.grpc.status import abort, caller, deadline_ms, request_id_of
from app.inference.queue_contract import origin
from app.state import ServiceState
from app.streams import messages
from app.streams.session import (
    Head,
    ImageWork,
    KeypointsWork,
    Outcome,
    StreamSession,
    TensorsWork,
    Work,
)

METHOD = f"/{SERVICE}/ModelStreamInfer"
CONFIG = messages.CONFIG_KEYS - {"model"}  # a request names its model itself


async def model_stream_infer(
    state: ServiceState, requests: AsyncIterator[Any], context: Any
) -> AsyncIterator[Any]:
    token = request_id.set(request_id_of(state, context))
    origin.set("grpc")  # this call's own context: its requests' transport
    try:
        own = deadline_ms(context)
        until = None if own is None else time.monotonic() + own / 1000
        session = StreamSession(state, caller(state, context, METHOD), "grpc",
                                lambda m: _head(state, m), until)  # fmt: skip
        session.open()
    except ServiceError as err:
        request_id.reset(token)
        await abort(context, err)
    try:
        async with session.beside(_read(session, requests)):
            async for outcome in session.answers():
                yield _rendered(outcome)
            if session.closing is not None:
                await abort(context, session.closing)
    finally:
        request_id.reset(token)


def _head(state: ServiceState, msg: Any) -> Head:
    """A request's head: the model its name means (a 404 for one not served)."""
    target = v2.resolve(state, msg.model_name, msg.model_version)

    def parse() -> Work:
        req = tensors.parse(msg, target.signature)
        t, name, timeout = req.tensors, target.model.name, req.timeout_ms
        if target.kind == "image":
            camera, depth = v2.image_space(t)
            image = t["image"].reshape(-1)[0]
            return ImageWork(image, v2.image_objects(t), name, timeout, req, depth, camera)
        if target.kind == "keypoints":
            return KeypointsWork(v2.keypoints_request(t), name, timeout, req)
        return TensorsWork(name, t, timeout, req)

    return Head(target.model.name, target.tensors, parse, target)


async def _read(session: StreamSession, requests: AsyncIterator[Any]) -> None:
    try:
        async for msg in requests:
            if session.closing is not None:
                return
            if not session.paced():  # over the rate: dropped unread
                continue
            try:
                controls = _control(session, msg)
            except ServiceError as err:
                session.report(err, msg)
                continue
            if msg.inputs or not controls:
                session.offer_frame(msg)
    finally:
        session.input_ended()


def _control(session: StreamSession, msg: Any) -> bool:
    """The stream's objects and config from a request's parameters, if it carries them."""
    params = msg.parameters
    given = {k: tensors.parameter(params, k) for k in CONFIG if k in params}
    state = session.state
    if given:
        served = state.predictor.models if state.predictor is not None else {}
        session.configure(messages.config(given, state.settings, served))
    if "objects" in params:
        text = tensors.parameter(params, "objects")
        if not isinstance(text, str):
            raise BadRequest("the objects parameter is a string: the JSON list of objects")
        try:
            value = orjson.loads(text)
        except orjson.JSONDecodeError as exc:
            raise messages.bad(f"the objects parameter is not valid JSON: {exc}") from exc
        session.set_objects(messages.objects(value, state.settings))
    return bool(given) or "objects" in params


def _rendered(outcome: Outcome) -> Any:
    msg = outcome.message
    if outcome.error is not None:
        failed = pb.ModelInferResponse(model_name=msg.model_name, model_version=msg.model_version,
                                       id=msg.id)  # fmt: skip
        if outcome.seq is not None:
            failed.parameters["seq"].int64_param = outcome.seq
        return pb.ModelStreamInferResponse(error_message=outcome.error.message,
                                           infer_response=failed)  # fmt: skip
    assert outcome.head is not None and outcome.work is not None  # served
    target, req = outcome.head.tag, outcome.work.tag
    results = v2.outputs(target, outcome.answer, outcome.results)
    response = tensors.encode(target.name, target.version, req, results, target.signature)
    response.parameters["seq"].int64_param = outcome.seq
    response.parameters["dropped"].int64_param = outcome.dropped
    if outcome.answer is not None:
        response.parameters["events"].string_param = orjson.dumps(outcome.events).decode()
    return pb.ModelStreamInferResponse(infer_response=response)
