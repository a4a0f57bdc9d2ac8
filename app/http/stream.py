"""WS /stream: one connection per camera; the newest frame wins.

Messages from the client:

- binary: one encoded frame (JPEG or PNG);
- text, a keypoints request (the body of ``POST /predict``);
- text, ``{"type": "objects", "objects": [...]}``: the scene's objects for the frames that follow
  (without it, and with a detector installed, the detector finds them in the background,
  :mod:`app.vision.detection_cache`; frames never wait for it, and each answer's ``"detection"``
  says how old its
  objects are and whether a re-detection runs);
- text, ``{"type": "auth", "key": ...}``, first, when keys are set and the handshake had none
  (browsers cannot send headers here; ``app/http/auth.py``); else it is closed with 1008;
- text, ``{"type": "config", "model": ..., "top_k": ..., "max_hands": ...}`` (each message sets
  all three; one left out takes its default). ``max_hands`` (1 to ``MMITF_MAX_HANDS``) is how
  many hands the connection tracks: fewer is faster, but a hand beyond them in view is not seen
  while the others are tracked.

Every processed frame is answered with the ``POST /predict`` response plus ``"type":
"prediction"``, ``"seq"`` (the frame's number on this connection, from 0) and ``"dropped"`` (frames
skipped since the previous answer). When a client sends faster than the server answers, the newest
frame wins: while one is processed, a newer one replaces any that waits, so memory and lag stay
bounded. A connection that keeps up on average (its last second's frames took less than 0.9 of
the time between them) keeps up to ``stream_backlog`` frames waiting instead, oldest answered
first, so a burst from the client or a stall of the machine costs no frame, only the time to
catch up. A bad message (an ``objects`` or ``config`` message with a key it does not take,
anything over ``MMITF_MAX_BODY_BYTES``) gets ``{"type": "error", "error": {...}}`` and the
connection stays open, as it does when a frame fails on the server's side (code ``internal``,
that frame's ``seq``, logged). On shutdown the server closes streams with code 1001 (going away);
a stream beyond ``max_streams`` open at once is closed with 1013 (try again later). A stream's
messages beyond ``stream_max_rate`` a second (bursts of a quarter second's) are dropped unread,
counted in the next answer's ``dropped``; one sending over twice that for a second is closed with
1008 (policy violation): one client cannot take the event loop from the others.

Each connection follows its hands from frame to frame (a :class:`~app.vision.tracker.Track`):
a tracked hand costs one landmark model run a frame, and while it tracks fewer than
``max_hands`` the palm detector looks for more on every ``stream_palm_every``-th frame only
(:mod:`app.vision.tracker`). Every stream's landmark runs that are ready together go to the model
as one batch (:mod:`app.vision.hand_batches`). The costs of these choices: ``docs/benchmarks.md``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from app.errors import InvalidInput, PayloadTooLarge, ServiceError, Unavailable, internal
from app.http import stream_messages
from app.http.auth import (
    AUTH_SCOPE_KEY,
    KEY_SCOPE_KEY,
    Guard,
    TokenBucket,
    TooManyRequests,
    websocket_authenticated,
)
from app.http.errors import error_response
from app.http.stream_connection import Connection, Frame
from app.pipeline import Pipeline
from app.scene import build_scene, ms, new_timings, objects_from_request
from app.schemas import PredictRequest
from app.state import ServiceState

router = APIRouter(tags=["stream"])
log = logging.getLogger("mmitf")


@router.websocket("/stream")
async def stream(ws: WebSocket) -> None:
    """A camera's frames in, a prediction per processed frame out (see the module's doc)."""
    state: ServiceState = ws.app.state.service
    guard = state.guard
    key_name: str | None = ws.scope.get(KEY_SCOPE_KEY)
    by_message = bool(ws.scope.get(AUTH_SCOPE_KEY))  # keys are asked for; the handshake had none
    who = None if guard is None or by_message else guard.identity(ws.scope, key_name)
    if guard is not None and who is not None and not guard.claim_stream(who):
        state.metrics.rejected.labels("streams_per_key").inc()
        await ws.send_denial_response(error_response(_too_many_streams(guard, key_name)))
        return
    try:
        await ws.accept()
        if by_message:
            assert guard is not None  # (it marks the handshake)
            key_name = await websocket_authenticated(ws, guard)
            if key_name is None:
                state.metrics.rejected.labels("unauthorized").inc()
                await ws.close(code=1008, reason="unauthorized: send the API key in a header, or "
                               'as the first message {"type": "auth", "key": ...}')  # fmt: skip
                return
            if not guard.claim_stream(key_name):
                state.metrics.rejected.labels("streams_per_key").inc()
                reason = _too_many_streams(guard, key_name).message + "; try again later"
                await ws.close(code=1013, reason=reason)
                return
            who = key_name
        try:
            state.serving()
        except Unavailable:
            await ws.close(code=1013, reason="the service is not ready")  # try again later
            return
        await _serve(ws, state)
    finally:
        if guard is not None and who is not None:
            guard.release_stream(who)


def _too_many_streams(guard: Guard, key_name: str | None) -> TooManyRequests:
    return TooManyRequests(
        f"{guard.streams_per_key} streams are open for this {'key' if key_name else 'client'}, "
        "the most it may (MMITF_STREAMS_PER_KEY)",
        1,
    )


async def _serve(ws: WebSocket, state: ServiceState) -> None:
    limit = state.settings.max_streams
    if len(state.streams) + len(state.grpc_streams) >= limit:
        state.metrics.rejected.labels("streams_full").inc()
        await ws.close(code=1013, reason=f"{limit} streams are open, the most served "
                                         "(MMITF_MAX_STREAMS); try again later")  # fmt: skip
        return
    conn, pipeline = Connection(ws, state), state.pipeline
    assert pipeline is not None  # ready (checked by the caller)
    state.streams.add(ws)
    worker = asyncio.create_task(_work(conn, pipeline))
    try:
        await _read(conn)
    finally:
        conn.closed = True
        conn.wake.set()
        worker.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await worker
        state.streams.discard(ws)
        if conn.scene is not None:
            conn.scene.close()
        if conn.track is not None:
            pipeline.hands.end_track(conn.track)


async def _read(conn: Connection) -> None:
    rate = conn.state.settings.stream_max_rate
    # the rate, in bursts of a quarter second's; past it a flood: over twice it for a second
    pace, flood = TokenBucket(rate, rate / 4), TokenBucket(rate, rate)
    while True:
        try:
            message = await conn.ws.receive()
        except (WebSocketDisconnect, RuntimeError):
            return
        if message["type"] == "websocket.disconnect":
            return
        if pace.take():  # over the rate: dropped unread, as cheaply as it can be
            conn.drop_one()
            if flood.take():
                conn.state.metrics.rejected.labels("stream_flood").inc()
                await conn.ws.close(code=1008, reason=f"more than {rate:g} messages a second "
                                    "(MMITF_STREAM_MAX_RATE)")  # fmt: skip
                return
            continue
        data, text = message.get("bytes"), message.get("text")
        limit = conn.state.settings.max_body_bytes
        # a text's characters: at most its UTF-8 bytes
        if len(data if data is not None else text or "") > limit:
            # refused as it comes, holding no place among the waiting frames
            err = PayloadTooLarge(
                f"the message is over {limit} bytes, the most taken (MMITF_MAX_BODY_BYTES)"
            )
            if data is not None:
                await conn.error(err, seq=conn.seq)
                conn.seq += 1
            else:
                await conn.error(err)
            continue
        if data is not None:
            conn.offer(Frame(seq=conn.seq, data=data))
            conn.seq += 1
            continue
        if text is None:
            continue
        try:
            _handle_text(conn, text)
        except ServiceError as err:
            await conn.error(err)


def _handle_text(conn: Connection, text: str) -> None:
    served = conn.state.predictor.models if conn.state.predictor else {}
    message = stream_messages.parse(text, conn.state.settings, served)
    if isinstance(message, PredictRequest):
        conn.offer(Frame(seq=conn.seq, request=message))
        conn.seq += 1
    elif isinstance(message, stream_messages.Config):
        conn.model, conn.top_k = message.model, message.top_k
        conn.set_max_hands(message.max_hands)
        conn.events.settings = message.events
    else:
        conn.objects = message
        conn.pending_events += conn.events.reset_objects()


async def _work(conn: Connection, pipeline: Pipeline) -> None:
    while not conn.closed:
        frame = conn.take()
        if frame is None:
            await conn.wake.wait()
            conn.wake.clear()
            continue
        dropped = conn.taken_dropped()
        start = time.perf_counter()
        try:
            answer = await _process(conn, pipeline, frame)
        except ServiceError as err:
            await conn.error(err, seq=frame.seq)
            continue
        except Exception as exc:  # a bug of ours: this frame fails, the stream goes on
            log.exception("stream frame %d failed", frame.seq)
            await conn.error(internal(exc), seq=frame.seq)
            continue
        conn.state.metrics.stream_frames.inc()
        events, conn.pending_events = conn.pending_events, []
        events += conn.events.update(frame.arrived, answer["image"]["width"],
                                     answer["image"]["height"], answer["hands"])  # fmt: skip
        answer.update(type="prediction", seq=frame.seq, dropped=dropped, events=events)
        top_k = frame.request.top_k if frame.request is not None else conn.top_k
        if top_k is not None:  # ranked whole for the events, sent as asked
            for hand in answer["hands"]:
                hand["ranking"] = hand["ranking"][:top_k]
        try:
            await conn.send(answer)
        except Exception:  # the client went away mid-send
            return
        conn.took.append(time.perf_counter() - start)


async def _process(conn: Connection, pipeline: Pipeline, frame: Frame) -> dict[str, Any]:
    settings = conn.state.settings
    if frame.request is not None:
        whole = frame.request.model_copy(update={"top_k": None})  # ranked whole for the events
        deadline = pipeline.deadline(None)
        pipeline.predictor.admit(conn.model or whole.model, 1, deadline)  # the frame's admission
        return await pipeline.predict_keypoints(whole, conn.model, deadline)
    assert frame.data is not None
    start = time.perf_counter()
    chosen = pipeline.predictor.model(conn.model)
    if conn.objects is None and not pipeline.objects.available:
        raise InvalidInput(
            f'{pipeline.objects.status}. Send {{"type": "objects", "objects": [...]}} before '
            "the frames",
            code="objects_required",
        )
    hands = pipeline.hands
    wanted = conn.max_hands or settings.max_hands
    if conn.track is None or conn.track.max_hands != wanted:
        # the connection's first frame, or a config message changed max_hands
        if conn.track is not None:
            hands.end_track(conn.track)
        conn.track = hands.new_track(wanted)
    deadline = pipeline.deadline(None)
    pipeline.predictor.admit(chosen.name, 1, deadline)  # the frame's admission
    decoded, found, decode_s, took = await hands.decode_and_find(
        frame.data, deadline, None, conn.track
    )
    timings = new_timings(decode=ms(decode_s), hands=ms(took))
    conn.state.metrics.detector.labels("hands").observe(took)
    detection = None
    if conn.objects is not None:
        objects = objects_from_request(conn.objects, settings)
    else:  # the connection's detections, refreshed in the background; never waited for
        if conn.scene is None:
            conn.scene = pipeline.scenes.new()
        current = conn.scene.observe(decoded.rgb, [h.landmarks for h in found])
        objects = (current or [])[: settings.max_objects]
        detection = conn.scene.status()
    scene = build_scene(
        decoded.width,
        decoded.height,
        objects,
        [(h.landmarks, h.handedness) for h in found[: settings.max_hands]],
        settings,
        detected=True,
    )
    result = await pipeline.answer(scene, chosen, None, deadline, start, timings)
    if detection is not None:
        result["detection"] = detection
    return result
