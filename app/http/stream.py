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
  many hands the connection's MediaPipe tracks: fewer is faster, but a hand beyond them in view
  is not seen while the others are tracked.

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

Each connection has its own MediaPipe instance in tracking (video) mode, taken from a few kept
initialised (``stream_spare_detectors``); while it tracks fewer than ``max_hands`` its palm
detector looks for more on every ``stream_palm_every``-th frame only (:mod:`app.vision.hands`).
The costs of these choices: ``docs/benchmarks.md``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import statistics
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import orjson
from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from app.errors import InvalidInput, PayloadTooLarge, ServiceError
from app.events import EventTracker
from app.http import stream_messages
from app.http.auth import AUTH_SCOPE_KEY, TokenBucket, websocket_authenticated
from app.pipeline import Pipeline
from app.scene import build_scene, ms, new_timings, objects_from_request
from app.schemas import ObjectIn, PredictRequest
from app.state import ServiceState
from app.vision.detection_cache import SceneObjects
from app.vision.finders import HandFinder, decode_and_detect
from app.vision.hands import HandDetector

router = APIRouter(tags=["stream"])
log = logging.getLogger("mmitf")


# A connection keeps up when its last KEEP_UP_WINDOW frames (1 s at 30 fps) took, on average,
# less than KEEP_UP_MARGIN of the time between the client's frames.
KEEP_UP_WINDOW, KEEP_UP_MARGIN = 30, 0.9


@dataclass
class _Frame:
    seq: int
    data: bytes | None = None  # an encoded image
    request: PredictRequest | None = None  # or keypoints
    arrived: float = field(default_factory=time.monotonic)  # the events' clock


@dataclass
class _Connection:
    ws: WebSocket
    state: ServiceState
    objects: list[ObjectIn] | None = None
    model: str | None = None
    top_k: int | None = None
    seq: int = 0
    dropped: int = 0
    pending: deque[_Frame] = field(default_factory=deque)  # oldest first
    arrived: deque[float] = field(default_factory=lambda: deque(maxlen=KEEP_UP_WINDOW))
    took: deque[float] = field(default_factory=lambda: deque(maxlen=KEEP_UP_WINDOW))
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    closed: bool = False
    detector: HandDetector | None = None
    max_hands: int | None = None  # the connection's own, below MMITF_MAX_HANDS; None: that
    detector_hands: int | None = None  # the max_hands ``detector`` was made for
    scene: SceneObjects | None = None  # the detector's objects, when the client sends none
    events: EventTracker = field(default_factory=EventTracker)  # app/events.py
    pending_events: list[dict[str, Any]] = field(default_factory=list)  # sent with the next
    executor: ThreadPoolExecutor = field(
        default_factory=lambda: ThreadPoolExecutor(max_workers=1, thread_name_prefix="stream")
    )

    async def send(self, message: dict[str, Any]) -> None:
        await self.ws.send_text(orjson.dumps(message).decode())

    async def error(self, err: ServiceError, seq: int | None = None) -> None:
        self.state.metrics.stream_errors.labels(err.code).inc()
        body: dict[str, Any] = {"type": "error", **err.body()}
        if seq is not None:
            body["seq"] = seq
        await self.send(body)

    def set_max_hands(self, max_hands: int | None) -> None:
        """Track at most this many hands from the next frame on (``None``: ``MMITF_MAX_HANDS``).
        MediaPipe fixes the count when its graph is made, so the next frame takes a new
        instance (:func:`_process`)."""
        self.max_hands = None if max_hands == self.state.settings.max_hands else max_hands

    def keeps_up(self) -> bool:
        """Whether the last ``KEEP_UP_WINDOW`` frames took less than ``KEEP_UP_MARGIN`` of the
        time between the client's frames, on average (``False`` until 8 of each are known)."""
        arrived, took = self.arrived, self.took
        if len(arrived) < 8 or len(took) < 8:
            return False
        interval = (arrived[-1] - arrived[0]) / (len(arrived) - 1)
        return statistics.fmean(took) < KEEP_UP_MARGIN * interval

    def _trim(self) -> None:
        """Drop the oldest waiting frames beyond what may wait: ``stream_backlog`` while the
        connection keeps up, else only the newest."""
        keep = self.state.settings.stream_backlog if self.keeps_up() else 1
        while len(self.pending) > keep:
            self.pending.popleft()
            self.dropped += 1
            self.state.metrics.stream_dropped.inc()

    def offer(self, frame: _Frame, now: float | None = None) -> None:
        """A frame from the client, to wait for the worker (see the module's doc)."""
        self.arrived.append(time.perf_counter() if now is None else now)
        self.pending.append(frame)
        self._trim()
        self.wake.set()

    def take(self) -> _Frame | None:
        """The next frame to process, oldest first, of those still worth it."""
        self._trim()  # the connection may have stopped keeping up since they came
        return self.pending.popleft() if self.pending else None


@router.websocket("/stream")
async def stream(ws: WebSocket) -> None:
    """A camera's frames in, a prediction per processed frame out (see the module's doc)."""
    state: ServiceState = ws.app.state.service
    await ws.accept()
    guard = ws.scope.get(AUTH_SCOPE_KEY)
    key_name = None if guard is None else await websocket_authenticated(ws, guard)
    if guard is not None and key_name is None:
        state.metrics.rejected.labels("unauthorized").inc()
        await ws.close(code=1008, reason="unauthorized: send the API key in a header, or as "
                       'the first message {"type": "auth", "key": ...}')  # fmt: skip
        return
    if state.draining or not state.ready or state.pipeline is None:
        await ws.close(code=1013, reason="the service is not ready")  # try again later
        return
    if guard is not None and key_name is not None and not guard.claim_stream(key_name):
        await ws.close(code=1013, reason="this key's streams are open, the most it may "
                       "(MMITF_STREAMS_PER_KEY); try again later")  # fmt: skip
        return
    try:
        await _serve(ws, state)
    finally:
        if guard is not None and key_name is not None:
            guard.release_stream(key_name)


async def _serve(ws: WebSocket, state: ServiceState) -> None:
    limit = state.settings.max_streams
    if len(state.streams) >= limit:  # each holds a MediaPipe instance (≈55 MB) and a thread
        state.metrics.rejected.labels("streams_full").inc()
        await ws.close(code=1013, reason=f"{limit} streams are open, the most served "
                                         "(MMITF_MAX_STREAMS); try again later")  # fmt: skip
        return
    conn, pipeline = _Connection(ws, state), state.pipeline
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
        # on the connection's thread, after whatever runs there: a detector being taken when the
        # client went away is released once it is taken (the cancelled await never saw it)
        conn.executor.submit(_release_detector, conn, pipeline.hands)
        conn.executor.shutdown(wait=False)


async def _read(conn: _Connection) -> None:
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
            conn.dropped += 1
            conn.state.metrics.stream_dropped.inc()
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
            conn.offer(_Frame(seq=conn.seq, data=data))
            conn.seq += 1
            continue
        if text is None:
            continue
        try:
            _handle_text(conn, text)
        except ServiceError as err:
            await conn.error(err)


def _handle_text(conn: _Connection, text: str) -> None:
    served = conn.state.predictor.models if conn.state.predictor else {}
    message = stream_messages.parse(text, conn.state.settings, served)
    if isinstance(message, PredictRequest):
        conn.offer(_Frame(seq=conn.seq, request=message))
        conn.seq += 1
    elif isinstance(message, stream_messages.Config):
        conn.model, conn.top_k = message.model, message.top_k
        conn.set_max_hands(message.max_hands)
        conn.events.settings = message.events
    else:
        conn.objects = message
        conn.pending_events += conn.events.reset_objects()


async def _work(conn: _Connection, pipeline: Pipeline) -> None:
    while not conn.closed:
        frame = conn.take()
        if frame is None:
            await conn.wake.wait()
            conn.wake.clear()
            continue
        dropped, conn.dropped = conn.dropped, 0
        start = time.perf_counter()
        try:
            answer = await _process(conn, pipeline, frame)
        except ServiceError as err:
            await conn.error(err, seq=frame.seq)
            continue
        except Exception as exc:  # a bug of ours: this frame fails, the stream goes on
            log.exception("stream frame %d failed", frame.seq)
            await conn.error(ServiceError(f"internal error: {type(exc).__name__}"), seq=frame.seq)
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


def _take_detector(conn: _Connection, hands: HandFinder) -> None:
    """The connection's detector for its ``max_hands`` (one it had for another count goes back
    first), set on the connection's thread, as the only place besides
    :func:`_release_detector`: a take still running when the client goes away is seen by the
    release queued after it."""
    _release_detector(conn, hands)
    wanted = conn.max_hands
    conn.detector = hands.take_stream_detector(wanted)
    conn.detector_hands = wanted


def _release_detector(conn: _Connection, hands: HandFinder) -> None:
    """The connection's detector, if any, goes back (closed, the spares refilled)."""
    detector, conn.detector = conn.detector, None
    if detector is not None:
        hands.release_stream_detector(detector)


async def _process(conn: _Connection, pipeline: Pipeline, frame: _Frame) -> dict[str, Any]:
    settings = conn.state.settings
    if frame.request is not None:
        whole = frame.request.model_copy(update={"top_k": None})  # ranked whole for the events
        return await pipeline.predict_keypoints(whole, conn.model, pipeline.deadline(None))
    assert frame.data is not None
    start = time.perf_counter()
    chosen = pipeline.predictor.model(conn.model)
    if conn.objects is None and not pipeline.objects.available:
        raise InvalidInput(
            f'{pipeline.objects.status}. Send {{"type": "objects", "objects": [...]}} before '
            "the frames",
            code="objects_required",
        )
    loop = asyncio.get_running_loop()
    data, hands = frame.data, pipeline.hands
    if conn.detector is None or conn.detector_hands != conn.max_hands:
        # the connection's own, from the initialised spares; or a config message changed
        # max_hands and the one it has goes back first
        await loop.run_in_executor(conn.executor, _take_detector, conn, hands)
    detector = conn.detector
    assert detector is not None
    # from here: the stream's own MediaPipe instance, made for its first frame (≈0.2 s, seconds
    # when several streams start at once on one core), is no part of a frame's time to serve
    deadline = pipeline.deadline(None)

    # one hop to the connection's thread for both
    decoded, found, decode_s, took = await loop.run_in_executor(
        conn.executor, decode_and_detect, detector, data, settings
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
