"""One camera's stream, whatever carries it: :class:`StreamSession`. The websocket
(``app/http/stream.py``) and gRPC's ``ModelStreamInfer`` (``app/grpc/stream.py``) only turn their
messages into the session's calls and render what it answers; what a stream does is here, once
(``docs/api.md``, "Streams"):

- its place: among ``MMITF_MAX_STREAMS`` and its client's ``MMITF_STREAMS_PER_KEY``
  (:meth:`StreamSession.open`), given back when it ends;
- its pace: messages beyond ``MMITF_STREAM_MAX_RATE`` a second are dropped unread, and one that
  sends over twice that for a second is ended (:meth:`StreamSession.paced`);
- its frames: the newest wins unless the stream keeps up (:class:`app.streams.backlog.Backlog`);
  each is admitted when its turn comes (:mod:`app.admission`), parsed only then, and served
  through the :class:`~app.pipeline.Pipeline` as a ``POST`` is: an image with the stream's
  objects (its own, or the detector's refreshed in the background, never waited for) and its
  hands followed from the last frame; a keypoints request; or a graph's tensors;
- its config, objects and events (``app/events.py``);
- its end: the client closes its side (what waits is answered first), goes away, floods, or the
  service drains (the frame being served is answered, then the stream ends).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy.typing as npt

from app.access import Caller, TokenBucket
from app.admission import admit
from app.errors import ServiceError, TooManyRequests, Unavailable, internal
from app.events import EventTracker
from app.hands.tracking import HandTrack
from app.pipeline import ImageRequest, Pipeline
from app.schemas.requests import CameraIn, ObjectIn, PredictRequest
from app.state import ServiceState
from app.streams.backlog import Backlog
from app.streams.messages import Config
from app.vision.detection_cache import SceneDetections

log = logging.getLogger("mmitf")
Transport = Literal["websocket", "grpc"]


@dataclass(frozen=True)
class ImageWork:
    """An encoded frame; its own objects (else the stream's), the model it names."""

    data: bytes
    objects: list[ObjectIn] | None = None
    model: str | None = None
    timeout_ms: float | None = None
    tag: Any = None  # the transport's own, for its answer
    depth: bytes | npt.NDArray[Any] | None = None  # aligned with the frame: a PNG, or metres
    camera: CameraIn | None = None  # its own (else the stream's)


@dataclass(frozen=True)
class KeypointsWork:
    """A controller's hands and objects (``POST /predict``'s JSON body)."""

    request: PredictRequest
    model: str | None = None
    timeout_ms: float | None = None
    tag: Any = None


@dataclass(frozen=True)
class TensorsWork:
    """A graph's own inputs (the Open Inference Protocol's ``{name}`` model)."""

    model: str
    tensors: dict[str, Any]
    timeout_ms: float | None = None
    tag: Any = None


Work = ImageWork | KeypointsWork | TensorsWork


@dataclass(frozen=True)
class Head:
    """What a frame asks for, read without parsing it: the model its admission is for (``None``:
    the stream's, else the default; ``tensors``: its graph's own queue), and how to parse it
    once admitted. ``tag``: the transport's own (what it needs to render the answer)."""

    model: str | None
    tensors: bool
    parse: Callable[[], Work]
    tag: Any = None


@dataclass
class Frame:
    seq: int
    message: Any  # as the transport carries it, not yet parsed
    arrived: float = field(default_factory=time.monotonic)  # the events' clock


@dataclass
class Outcome:
    """A frame's answer (``answer``: ``POST /predict``'s; ``results``: a graph's outputs), or an
    error; with the frame's ``seq`` (``None`` for a message that is not a frame), the frames
    ``dropped`` since the last answer, the stream's ``events``, and the frame's ``message``,
    ``head`` and ``work`` for the transport to render it."""

    seq: int | None
    message: Any
    head: Head | None = None
    work: Work | None = None
    dropped: int = 0
    answer: dict[str, Any] | None = None
    results: dict[str, Any] | None = None
    events: list[dict[str, Any]] = field(default_factory=list)
    error: ServiceError | None = None


Prepare = Callable[[Any], Head]  # a transport's message -> its head


class StreamSession(Backlog[Frame]):
    """One stream (see the module). ``prepare`` reads a frame's head as its transport carries it;
    ``until``: the end of the stream's own deadline, which no frame's passes."""

    def __init__(
        self,
        state: ServiceState,
        caller: Caller,
        transport: Transport,
        prepare: Prepare,
        until: float | None = None,
    ) -> None:
        s = state.settings
        super().__init__(s.stream_backlog, state.metrics.stream_dropped.inc)
        self.state, self.caller, self.transport = state, caller, transport
        self.prepare, self.until = prepare, until
        self.config = Config()
        self.objects: list[ObjectIn] | None = None  # the client's, for the frames that follow
        self.track: HandTrack | None = None  # its hands from frame to frame (from its first)
        self.detections: SceneDetections | None = None  # the detector's, when it sends none
        self.events = EventTracker()
        self.pending_events: list[dict[str, Any]] = []  # sent with the next answer
        self.reports: deque[Outcome] = deque()  # answers to messages that are not frames
        self.seq = 0
        self.reading = True  # the client may still send
        self.closing: ServiceError | None = None  # why the stream ends, once it does
        self.ended = asyncio.Event()
        self._pace = TokenBucket(s.stream_max_rate, s.stream_max_rate / 4)
        self._flood = TokenBucket(s.stream_max_rate, s.stream_max_rate)
        self._open = False

    # ------------------------------------------------------------------ its place

    def open(self) -> None:
        """Take the stream's place, or raise why it has none: the service does not serve (503),
        ``MMITF_MAX_STREAMS`` are open (503 ``streams_full``), its client has
        ``MMITF_STREAMS_PER_KEY`` open (429)."""
        state = self.state
        state.serving()
        limit = state.settings.max_streams
        if len(state.streams) >= limit:
            state.metrics.rejected.labels("streams_full").inc()
            raise Unavailable(f"{limit} streams are open, the most served (MMITF_MAX_STREAMS); "
                              "try again later", code="streams_full")  # fmt: skip
        try:
            state.access.claim_stream(self.caller)
        except TooManyRequests:
            state.metrics.rejected.labels("streams_per_key").inc()
            raise
        state.streams.add(self)
        self._open = True

    @contextlib.asynccontextmanager
    async def beside(self, work: Coroutine[Any, Any, None]) -> AsyncIterator[asyncio.Task[None]]:
        """``work`` (the transport's reading, or its sending) as a task beside the caller's; once
        the caller is done it is cancelled and the session closed, however that came."""
        task = asyncio.ensure_future(work)
        try:
            yield task
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
            self.close()

    def close(self) -> None:
        """Give the stream's place back and what it holds; the stream has ended."""
        if self._open:
            self.state.streams.discard(self)
            self.state.access.release_stream(self.caller)
            self._open = False
        if self.detections is not None:
            self.detections.close()
        self.ended.set()

    def end(self, why: ServiceError) -> None:
        """End the stream once the frame being served is answered (a drain, a flood)."""
        if self.closing is None:
            self.closing = why
        self.wake.set()

    def shut(self) -> None:
        """The service drains: end the stream, telling the client to reconnect elsewhere."""
        self.end(Unavailable("the service is shutting down; reconnect", code="draining",
                             retry_after_s=2))  # fmt: skip

    def input_ended(self) -> None:
        """The client closed its side: what waits is answered, then the stream ends."""
        self.reading = False
        self.wake.set()

    # ------------------------------------------------------------------ what the client sends

    def paced(self) -> bool:
        """Whether a message is within ``MMITF_STREAM_MAX_RATE``; one beyond is dropped unread
        (counted in the next answer's ``dropped``), and over twice the rate for a second ends the
        stream (429, ``stream_flood``)."""
        if not self._pace.take():
            return True
        self.drop_one()
        if self._flood.take():
            self.state.metrics.rejected.labels("stream_flood").inc()
            rate = self.state.settings.stream_max_rate
            why = f"more than {rate:g} messages a second (MMITF_STREAM_MAX_RATE)"
            self.end(TooManyRequests(why, 1, code="stream_flood"))
        return False

    def offer_frame(self, message: Any) -> int:
        """A frame to serve, as its transport carries it; its ``seq``."""
        seq = self.next_seq()
        self.offer(Frame(seq, message))
        return seq

    def next_seq(self) -> int:
        """The next frame's number (a frame refused as it comes takes one too)."""
        seq, self.seq = self.seq, self.seq + 1
        return seq

    def configure(self, config: Config) -> None:
        """The stream's config from the next frame on (a new ``max_hands``: a new track)."""
        self.config = config
        self.events.settings = config.events

    def set_objects(self, objects: list[ObjectIn]) -> None:
        """The objects of the frames that follow (each object's events start anew)."""
        self.objects = objects
        self.pending_events += self.events.reset_objects()

    def report(self, err: ServiceError, message: Any, seq: int | None = None) -> None:
        """An error answering a message that is not served as a frame (a bad config, a frame
        refused as it comes), sent before the next answer."""
        self.state.metrics.stream_errors.labels(err.code).inc()
        self.reports.append(Outcome(seq, message, error=err))
        self.wake.set()

    # ------------------------------------------------------------------ what it answers

    async def answers(self) -> AsyncIterator[Outcome]:
        """Each frame's outcome, in turn, until the stream ends (``closing`` then says why, or
        the client closed its side and every frame is answered)."""
        while self.closing is None:
            if self.reports:
                yield self.reports.popleft()
                continue
            frame = self.take()
            if frame is None:
                if not self.reading:
                    return
                await self.wake.wait()
                self.wake.clear()
                continue
            dropped = self.taken_dropped()
            start = time.perf_counter()
            yield await self._outcome(frame, dropped)
            self.took.append(time.perf_counter() - start)

    async def _outcome(self, frame: Frame, dropped: int) -> Outcome:
        head = None
        try:
            head = self.prepare(frame.message)
            return await self._serve(frame, head, dropped)
        except ServiceError as err:
            self.state.metrics.stream_errors.labels(err.code).inc()
            return Outcome(frame.seq, frame.message, head, dropped=dropped, error=err)
        except Exception as exc:  # a bug of ours: this frame fails, the stream goes on
            log.exception("stream frame %d failed", frame.seq)
            return Outcome(frame.seq, frame.message, head, dropped=dropped, error=internal(exc))

    async def _serve(self, frame: Frame, head: Head, dropped: int) -> Outcome:
        model = head.model or self.config.model
        admitted = admit(self.state, model, tensors=head.tensors, until=self.until)
        work = head.parse()
        admitted = admitted.with_timeout(work.timeout_ms)
        pipeline, deadline = admitted.pipeline, admitted.deadline
        out = Outcome(frame.seq, frame.message, head, work, dropped)
        top_k = self.config.top_k
        if isinstance(work, TensorsWork):
            out.results, _ = await pipeline.predictor.infer_tensors(
                work.model, work.tensors, deadline
            )
        elif isinstance(work, KeypointsWork):
            whole = work.request.model_copy(update={"top_k": None})  # ranked whole for events
            out.answer = await pipeline.predict_keypoints(
                whole, work.model or model, deadline, camera=self.config.camera
            )
            top_k = work.request.top_k or top_k
        else:
            out.answer = await pipeline.predict_image(self._image(pipeline, work, model), deadline)
        self.state.metrics.stream_frames.inc()
        if out.answer is not None:
            image, hands = out.answer["image"], out.answer["hands"]
            out.events, self.pending_events = self.pending_events, []
            out.events += self.events.update(frame.arrived, image["width"], image["height"], hands)
            if top_k is not None:  # ranked whole for the events, sent as asked
                for hand in hands:
                    hand["ranking"] = hand["ranking"][:top_k]
        return out

    def _image(self, pipeline: Pipeline, work: ImageWork, model: str | None) -> ImageRequest:
        """An image frame's request: its objects (its own, the stream's, or the stream's
        detections), its hands followed by the stream's track."""
        wanted = self.config.max_hands or self.state.settings.max_hands
        if self.track is None or self.track.max_hands != wanted:
            self.track = pipeline.hands.new_track(wanted)  # its first frame, or a new max_hands
        objects = work.objects if work.objects is not None else self.objects
        detections = None
        if objects is None and pipeline.objects.available:
            if self.detections is None:
                self.detections = pipeline.scenes.new()
            detections = self.detections
        return ImageRequest(
            work.data,
            objects,
            model=model,
            detections=detections,
            track=self.track,
            camera=work.camera or self.config.camera,
            depth=work.depth,
        )
