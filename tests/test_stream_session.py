"""A stream session (``app/streams/session.py``), the one implementation behind the websocket and
gRPC's ``ModelStreamInfer``: its backlog (newest wins unless it keeps up), its pace, its place
among the streams; and one script of messages (objects, config, frames, a failing frame, new
objects, a drain) sent over both transports to one ``mmitf serve``, answered alike."""

from __future__ import annotations

import json
import queue
import signal
import struct
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from app.access import Caller
from app.errors import TooManyRequests, Unavailable
from app.state import ServiceState
from app.streams.session import Frame, StreamSession

from .helpers import TABLETOP, free_port, running_service, settings


def _session(backlog: int = 3, **kw: Any) -> StreamSession:
    state = ServiceState(settings(stream_backlog=backlog, **kw))
    return StreamSession(state, Caller(None, "addr-127.0.0.1"), "websocket", prepare=lambda m: m)


def _paced(session: StreamSession, frames: int, took: float, interval: float = 1 / 30) -> float:
    """``frames`` frames from the client every ``interval`` s, each processed in ``took`` s
    before the next came; the clock after them."""
    now = 0.0
    for _ in range(frames):
        session.offer(Frame(session.next_seq(), None), now=now)
        assert session.take() is not None
        session.took.append(took)
        now += interval
    return now


def _burst(session: StreamSession, n: int, now: float) -> None:
    for _ in range(n):
        session.offer(Frame(session.next_seq(), None), now=now)


def test_a_stream_that_keeps_up_answers_a_burst_oldest_first_up_to_the_backlog() -> None:
    session = _session(backlog=3)
    now = _paced(session, 12, took=0.020)  # 20 of every 33 ms
    assert session.keeps_up()
    _burst(session, 2, now)  # a stall or a burst: two frames wait, neither is dropped
    assert [f.seq for f in session.pending] == [12, 13] and session.dropped == 0
    _burst(session, 3, now)  # more than the backlog: the oldest go
    assert [f.seq for f in session.pending] == [14, 15, 16] and session.dropped == 2
    assert session.state.metrics.stream_dropped._value.get() == 2
    assert [session.take().seq for _ in range(3)] == [14, 15, 16]  # type: ignore[union-attr]
    assert session.take() is None


def test_a_stream_that_falls_behind_keeps_only_the_newest_frame() -> None:
    session = _session(backlog=3)
    now = _paced(session, 12, took=0.040)  # 40 of every 33 ms: the server cannot keep up
    assert not session.keeps_up()
    _burst(session, 3, now)
    assert [f.seq for f in session.pending] == [14] and session.dropped == 2


def test_the_backlog_is_left_when_the_stream_stops_keeping_up() -> None:
    session = _session(backlog=3)
    now = _paced(session, 12, took=0.020)
    _burst(session, 3, now)
    for _ in range(30):  # its frames now take 50 ms (four streams on the core, say)
        session.took.append(0.050)
    frame = session.take()  # the two older ones are stale now
    assert frame is not None and frame.seq == 14 and session.dropped == 2
    assert not session.pending


def test_without_history_or_backlog_the_newest_frame_wins() -> None:
    session = _session(backlog=3)
    for _ in range(3):  # a new stream: not yet known to keep up
        session.offer(Frame(session.next_seq(), None), now=0.0)
    assert [f.seq for f in session.pending] == [2] and session.dropped == 2
    one = _session(backlog=1)
    now = _paced(one, 12, took=0.001)
    _burst(one, 2, now)
    assert [f.seq for f in one.pending] == [13] and one.dropped == 1


def test_messages_over_the_rate_are_dropped_and_a_flood_ends_the_stream() -> None:
    """A quarter second's burst passes; beyond it messages are dropped unread (counted), and
    over twice the rate for a second ends the stream with 429 ``stream_flood``."""
    session = _session(stream_max_rate=40.0)  # bursts of 10
    assert all(session.paced() for _ in range(10))
    assert not session.paced() and session.dropped == 1 and session.closing is None
    for _ in range(60):
        session.paced()
    assert isinstance(session.closing, TooManyRequests)
    assert session.closing.code == "stream_flood" and "MMITF_STREAM_MAX_RATE" in str(
        session.closing
    )


def test_a_stream_takes_a_place_and_gives_it_back() -> None:
    """Not before the service serves; among ``MMITF_MAX_STREAMS`` and its client's
    ``MMITF_STREAMS_PER_KEY``, whatever the transport; given back when it closes."""
    state = ServiceState(settings(max_streams=2, streams_per_key=1))
    caller = Caller(None, "addr-10.0.0.7")

    def session(who: Caller = caller, transport: Any = "websocket") -> StreamSession:
        return StreamSession(state, who, transport, prepare=lambda m: m)

    with pytest.raises(Unavailable, match="starting"):
        session().open()
    state.ready, state.pipeline = True, object()  # type: ignore[assignment]
    first = session()
    first.open()
    with pytest.raises(TooManyRequests, match="MMITF_STREAMS_PER_KEY"):
        session(transport="grpc").open()  # the same client over gRPC: the same count
    other = session(Caller(None, "addr-10.0.0.8"), "grpc")
    other.open()
    with pytest.raises(Unavailable, match="MMITF_MAX_STREAMS") as full:
        session(Caller(None, "addr-10.0.0.9")).open()
    assert full.value.code == "streams_full"
    first.close()
    assert first.ended.is_set() and state.streams == {other}
    session(transport="grpc").open()  # its place came back


# ----------------------------------------------------------------------------- one script


def _script(cubes: list[dict[str, Any]]) -> list[tuple[str, Any]]:
    """What a client sends, in turn: each a message and whether it is answered."""
    frame = (TABLETOP / "frame1.jpg").read_bytes()
    config = {"hold_ms": 0, "smoothing_ms": 0}  # events on the frame they happen on
    return [
        ("objects", cubes),
        ("config", config),
        ("frame", frame),
        ("frame", frame),
        ("frame", frame),
        ("frame", b"not an image"),  # fails: its error, and the stream goes on
        ("objects", cubes[::-1]),  # new objects: the selection is released
        ("frame", frame),
    ]


def _prediction(answer: dict[str, Any], seq: int, dropped: int, events: list[Any]) -> Any:
    """The parts of an answer that two transports must give alike."""
    hands = [(h["pointing"], h["target"] and h["target"]["label"]) for h in answer["hands"]]
    kinds = [(e["event"], e.get("reason"), e.get("object", {}).get("label")) for e in events]
    return ("prediction", seq, dropped, hands, kinds)


def _over_websocket(
    port: int, script: list[tuple[str, Any]], done: queue.Queue[Any], ended: queue.Queue[Any]
) -> None:
    """The script over a websocket: its answers to ``done``, then how it ended to ``ended``."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    got = []
    with connect(f"ws://127.0.0.1:{port}/stream", max_size=None) as ws:
        for kind, message in script:
            if kind != "frame":
                body = (
                    {"type": kind, kind: message}
                    if kind == "objects"
                    else {"type": kind, **message}
                )
                ws.send(json.dumps(body))
                continue
            ws.send(message)
            m = json.loads(ws.recv(timeout=30))
            if m["type"] == "error":
                got.append(("error", m["seq"], m["error"]["message"]))
            else:
                got.append(_prediction(m, m["seq"], m["dropped"], m["events"]))
        done.put(("websocket", got))
        try:
            ws.recv(timeout=60)
        except ConnectionClosed as closed:
            ended.put(("websocket", closed.rcvd.code if closed.rcvd else None))


def _grpc_request(kind: str, message: Any) -> Any:
    from app.grpc import inference_pb2 as pb

    req = pb.ModelInferRequest(model_name="mmitf3-gated-image")
    if kind == "objects":
        req.parameters["objects"].string_param = json.dumps(message)
    elif kind == "config":
        for k, v in message.items():
            req.parameters[k].double_param = float(v)
    else:
        image = req.inputs.add(name="image", datatype="BYTES", shape=[1])
        image.contents.bytes_contents.append(message)
    return req


def _bytes_tensor(raw: bytes) -> list[bytes]:
    out, i = [], 0
    while i < len(raw):
        (n,) = struct.unpack_from("<I", raw, i)
        out.append(raw[i + 4 : i + 4 + n])
        i += 4 + n
    return out


def _over_grpc(
    url: str, script: list[tuple[str, Any]], done: queue.Queue[Any], ended: queue.Queue[Any]
) -> None:
    """The script over one ``ModelStreamInfer`` call: as :func:`_over_websocket`."""
    import grpc

    from app.grpc import inference_pb2 as pb

    with grpc.insecure_channel(url) as channel:
        call = channel.stream_stream(
            "/inference.GRPCInferenceService/ModelStreamInfer",
            request_serializer=lambda m: m.SerializeToString(),
            response_deserializer=pb.ModelStreamInferResponse.FromString,
        )
        sending: queue.Queue[Any] = queue.Queue()

        def requests() -> Iterator[Any]:
            while (req := sending.get()) is not None:
                yield req

        responses = call(requests())
        got = []
        for kind, message in script:
            sending.put(_grpc_request(kind, message))
            if kind != "frame":
                continue
            r = next(responses)
            params = r.infer_response.parameters
            if r.error_message:
                got.append(("error", params["seq"].int64_param, r.error_message))
                continue
            names = [o.name for o in r.infer_response.outputs]
            raw = r.infer_response.raw_output_contents[names.index("answer")]
            answer = json.loads(_bytes_tensor(raw)[0])
            events = json.loads(params["events"].string_param)
            seq, dropped = params["seq"].int64_param, params["dropped"].int64_param
            got.append(_prediction(answer, seq, dropped, events))
        done.put(("grpc", got))
        try:
            next(responses)
        except grpc.RpcError as err:
            ended.put(("grpc", err.code().name))
        sending.put(None)


@pytest.mark.timeout(180)
@pytest.mark.system
def test_one_script_over_the_websocket_and_grpc_is_answered_alike(tmp_path: Path, cubes) -> None:  # type: ignore[no-untyped-def]
    """The same messages over both transports to one service: the same answers (seq, dropped,
    each hand's target), the same errors, the same events (a selection, its release when new
    objects come, the next selection); then a drain ends both, after their last answers: the
    websocket with 1001 (going away), the gRPC stream with UNAVAILABLE."""
    grpc_port = free_port()
    script = _script(cubes)
    with running_service(tmp_path, MMITF_GRPC_PORT=str(grpc_port), MMITF_DRAIN_S="3",
                         MMITF_LOG_LEVEL="warning") as (proc, port):  # fmt: skip
        done: queue.Queue[Any] = queue.Queue()
        ended: queue.Queue[Any] = queue.Queue()
        clients = [
            threading.Thread(target=_over_websocket, args=(port, script, done, ended)),
            threading.Thread(
                target=_over_grpc, args=(f"127.0.0.1:{grpc_port}", script, done, ended)
            ),
        ]
        for client in clients:
            client.start()
        answers = dict(done.get(timeout=60) for _ in clients)  # both scripts sent, streams open
        proc.send_signal(signal.SIGTERM)
        ends = dict(ended.get(timeout=30) for _ in clients)
        for client in clients:
            client.join(30)
        assert proc.wait(30) == 0
    ws, rpc = answers["websocket"], answers["grpc"]
    assert ws == rpc
    assert [a[0] for a in ws] == ["prediction"] * 3 + ["error", "prediction"]
    assert [a[1] for a in ws] == [0, 1, 2, 3, 4] and all(a[2] == 0 for a in ws if len(a) > 3)
    assert all(a[3] == [(True, "red")] for a in ws if a[0] == "prediction")
    assert ws[0][4] == [("selected", None, "red")] and ws[1][4] == ws[2][4] == []
    assert "image" in ws[3][2]
    assert ws[4][4] == [("released", "another_object", "red"), ("selected", None, "red")]
    assert ends == {"websocket": 1001, "grpc": "UNAVAILABLE"}
