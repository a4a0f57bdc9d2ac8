"""``ModelStreamInfer``: one long-lived bidirectional stream per camera, with the websocket's
semantics (``app/http/stream.py``).

Each request on the stream is a ``ModelInferRequest`` for any protocol model (``{name}-image``
for a camera's frames, ``{name}-keypoints`` for a controller's hands, or a graph). The newest
request wins: while one is served, a newer one replaces any that waits, unless the stream keeps
up on average, when up to ``MMITF_STREAM_BACKLOG`` wait (:class:`app.backlog.Backlog`). Each
served request is answered with its ``id``, and its response's parameters carry ``seq`` (the
request's number on the stream, from 0), ``dropped`` (requests skipped since the previous
answer) and, for the image and keypoints kinds, ``events``: the stream's events as JSON (the
websocket's ``selected`` / ``released``, ``app/events.py``). An image stream's hands are
tracked from frame to frame, as a websocket's are.

A request that fails is answered with ``error_message`` (and its ``id``); the stream goes on.
Requests beyond ``MMITF_STREAM_MAX_RATE`` a second are dropped unread (counted in ``dropped``);
over twice that for a second ends the stream with ``RESOURCE_EXHAUSTED``. The stream counts
among ``MMITF_MAX_STREAMS`` (and ``MMITF_STREAMS_PER_KEY``), beyond which it is refused with
``RESOURCE_EXHAUSTED``; a client's cancellation ends it and its waiting requests; a drain ends
it with ``UNAVAILABLE`` and ``retry-after``, after the request being served is answered.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any

import orjson

from app import openinference as v2
from app.backlog import Backlog
from app.errors import ServiceError, Unavailable, internal, request_id
from app.events import EventTracker
from app.grpc import inference_pb2 as pb
from app.grpc import tensors
from app.grpc.service import SERVICE
from app.grpc.status import CallGuard, abort, deadline_ms
from app.http.auth import TokenBucket, TooManyRequests
from app.state import ServiceState
from app.vision.tracker import Track

log = logging.getLogger("mmitf")
METHOD = f"/{SERVICE}/ModelStreamInfer"


@dataclass
class Item:
    seq: int
    request: Any  # a ModelInferRequest
    arrived: float = field(default_factory=time.monotonic)  # the events' clock


class StreamCall(Backlog[Item]):
    """One ``ModelStreamInfer`` call: its waiting requests, its hands' track, its events."""

    def __init__(self, state: ServiceState) -> None:
        super().__init__(state.settings.stream_backlog, state.metrics.stream_dropped.inc)
        self.state = state
        self.seq = 0
        self.events = EventTracker()
        self.track: Track | None = None
        self.reading = True
        self.closing: str | None = None  # why the server ends the stream (a drain)

    async def close(self, code: int = 1001, reason: str = "") -> None:
        """End the stream with ``UNAVAILABLE`` once the request being served is answered (the
        service's drain calls it, as it closes the websockets)."""
        self.closing = reason or "the service is shutting down"
        self.wake.set()


async def model_stream_infer(
    state: ServiceState, requests: AsyncIterator[Any], context: Any
) -> AsyncIterator[Any]:
    guard = CallGuard(state)
    token = request_id.set(guard.request_id(context))
    who: str | None = None
    try:
        try:
            key_name = guard.check(context, METHOD)
            state.serving()
            who = _claim(state, context, key_name)
        except ServiceError as err:
            await abort(context, err)
        call = StreamCall(state)
        state.grpc_streams.add(call)
        reader = asyncio.ensure_future(_read(call, requests, context))
        try:
            async for answer in _serve(call, context):
                yield answer
        finally:
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await reader
            state.grpc_streams.discard(call)
            if call.track is not None and state.hands is not None:
                state.hands.end_track(call.track)
    finally:
        if who is not None and state.guard is not None:
            state.guard.release_stream(who)
        request_id.reset(token)


def _claim(state: ServiceState, context: Any, key_name: str | None) -> str | None:
    """A place among the streams open (``MMITF_MAX_STREAMS``, ``MMITF_STREAMS_PER_KEY``)."""
    limit = state.settings.max_streams
    if len(state.streams) + len(state.grpc_streams) >= limit:
        state.metrics.rejected.labels("streams_full").inc()
        raise Unavailable(f"{limit} streams are open, the most served (MMITF_MAX_STREAMS); "
                          "try again later", code="overloaded")  # fmt: skip
    guard = state.guard
    if guard is None:
        return None
    who = key_name or f"addr-{context.peer()}"
    if not guard.claim_stream(who):
        state.metrics.rejected.labels("streams_per_key").inc()
        raise TooManyRequests(
            f"{guard.streams_per_key} streams are open for this "
            f"{'key' if key_name else 'client'}, the most it may (MMITF_STREAMS_PER_KEY)",
            1,
        )
    return who


async def _read(call: StreamCall, requests: AsyncIterator[Any], context: Any) -> None:
    rate = call.state.settings.stream_max_rate
    pace, flood = TokenBucket(rate, rate / 4), TokenBucket(rate, rate)
    try:
        async for request in requests:
            if pace.take():  # over the rate: dropped unread
                call.drop_one()
                if flood.take():
                    call.state.metrics.rejected.labels("stream_flood").inc()
                    call.closing = (f"more than {rate:g} requests a second "
                                    "(MMITF_STREAM_MAX_RATE)")  # fmt: skip
                    call.wake.set()
                    return
                continue
            call.offer(Item(call.seq, request))
            call.seq += 1
    finally:
        call.reading = False
        call.wake.set()


async def _serve(call: StreamCall, context: Any) -> AsyncIterator[Any]:
    while True:
        if call.closing is not None:
            flood = "MMITF_STREAM_MAX_RATE" in call.closing
            err: ServiceError = (
                TooManyRequests(call.closing, 1)
                if flood
                else Unavailable(f"{call.closing}; reconnect", code="draining", retry_after_s=2)
            )
            await abort(context, err)
        item = call.take()
        if item is None:
            if not call.reading:
                return  # the client closed its side and every request is answered
            await call.wake.wait()
            call.wake.clear()
            continue
        dropped = call.taken_dropped()
        start = time.perf_counter()
        yield await _answer(call, item, dropped, context)
        call.took.append(time.perf_counter() - start)


async def _answer(call: StreamCall, item: Item, dropped: int, context: Any) -> Any:
    """One request's answer on the stream, or its error."""
    msg, state = item.request, call.state
    try:
        target = v2.resolve(state, msg.model_name, msg.model_version)
        pipeline = state.serving()
        own_ms = deadline_ms(context)
        req = tensors.parse(msg, target.signature)
        deadline = pipeline.deadline(req.timeout_ms)
        if own_ms is not None:  # the stream's own deadline bounds every request on it
            deadline = min(deadline, time.monotonic() + own_ms / 1000)
        pipeline.predictor.admit(target.model.name, 1, deadline, tensors=target.tensors)
        track = None
        if target.kind == "image":
            if call.track is None:
                call.track = pipeline.hands.new_track()
            track = call.track
        results, answer = await v2.infer(pipeline, target, req.tensors, deadline, None, track)
    except ServiceError as err:
        state.metrics.stream_errors.labels(err.code).inc()
        return _error(msg, err.message, item.seq)
    except Exception as exc:  # a bug of ours: this request fails, the stream goes on
        log.exception("stream request %d failed", item.seq)
        return _error(msg, internal(exc).message, item.seq)
    state.metrics.stream_frames.inc()
    response = tensors.encode(target.name, target.version, req, results, target.signature)
    response.parameters["seq"].int64_param = item.seq
    response.parameters["dropped"].int64_param = dropped
    if answer is not None:
        image = answer["image"]
        events = call.events.update(item.arrived, image["width"], image["height"],
                                    answer["hands"])  # fmt: skip
        response.parameters["events"].string_param = orjson.dumps(events).decode()
    return pb.ModelStreamInferResponse(infer_response=response)


def _error(msg: Any, message: str, seq: int) -> Any:
    failed = pb.ModelInferResponse(model_name=msg.model_name, model_version=msg.model_version,
                                   id=msg.id)  # fmt: skip
    failed.parameters["seq"].int64_param = seq
    return pb.ModelStreamInferResponse(error_message=message, infer_response=failed)
