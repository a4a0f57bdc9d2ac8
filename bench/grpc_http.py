"""gRPC beside HTTP on one server, interleaved: keypoints, and an image stream.

    python -m bench grpc_http [--rounds 3] [--seconds 4] [--stream-seconds 10]
                         [--out bench/results/grpc_http.json]

One ``mmitf serve`` (pinned to core 0, ONNX Runtime on one thread) with ``MMITF_GRPC_PORT``;
the load from core 1, by C load generators that are not the bottleneck (Debian's ``wrk`` and
``nghttp2-client``'s ``h2load``), the sides alternating within each round:

- **keypoints at 1 and at 32 in flight**: ``POST /predict`` with a keypoints body (one hand,
  ten objects) by wrk on 1 and 32 connections, against ``ModelInfer`` on ``{default}-keypoints``
  with the same hand and objects as raw tensors by h2load, 1 and 32 calls in flight on one
  connection (as one robot's client multiplexes), closed loop for ``--seconds``: requests a
  second, p50, and the mean batch each side's requests ran in
  (``mmitf_request_batch_size_hands{transport}``);
- **a 640 x 480 image stream at 30 fps** for ``--stream-seconds``: the websocket (``/stream``,
  objects in its ``objects`` message) against ``ModelStreamInfer`` on ``{default}-image`` (the
  boxes sent with each frame), both from Python clients (30 frames a second is nothing to them):
  frames answered, lag p50 / p95;
- **the floors** (once, after the rounds, 32 in flight for ``--seconds``): the server's CPU time
  a call (``/proc``) of keypoints over each, of an empty call over each (``GET /healthz``
  against ``ServerLive``: the service's own floor on each), and of the two frameworks alone, a
  bare uvicorn ASGI app and a bare grpc.aio unary handler (uvloop both, as the service runs):
  what a call costs before any line of the service runs; and the service's own ``ModelInfer``
  handler called in process, with no network and no grpc.aio, at 1 and 32 concurrent.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import load, write_results

INFER = "/inference.GRPCInferenceService/ModelInfer"
STREAM = "/inference.GRPCInferenceService/ModelStreamInfer"


def keypoints_message(body: bytes, model: str) -> bytes:
    """``POST /predict``'s keypoints body as a serialized ModelInferRequest."""
    from app.grpc import inference_pb2 as pb

    doc = json.loads(body)
    arrays = [
        ("landmarks", np.array([h["landmarks"] for h in doc["hands"]], dtype=np.float32), "FP32"),
        ("centroids", np.array([o["centroid"] for o in doc["objects"]], dtype=np.float32), "FP32"),
        ("image_size", np.array([doc["image"]["width"], doc["image"]["height"]], np.int32),
         "INT32"),
    ]  # fmt: skip
    req = pb.ModelInferRequest(model_name=f"{model}-keypoints")
    for name, a, dtype in arrays:
        req.inputs.add(name=name, datatype=dtype, shape=list(a.shape))
        req.raw_input_contents.append(a.tobytes())
    return bytes(req.SerializeToString())


LIVE = "/inference.GRPCInferenceService/ServerLive"


async def grpc_stream(url: str, jpeg: bytes, boxes: np.ndarray[Any, Any], model: str,
                      fps: float, seconds: float) -> dict[str, Any]:  # fmt: skip
    import grpc

    from app.grpc import inference_pb2 as pb
    from app.inference.tensors import pack_bytes

    def request(i: int) -> Any:
        req = pb.ModelInferRequest(model_name=f"{model}-image", id=str(i))
        req.inputs.add(name="image", datatype="BYTES", shape=[1])
        req.inputs.add(name="boxes", datatype="FP32", shape=list(boxes.shape))
        req.raw_input_contents.extend([pack_bytes([jpeg]), boxes.tobytes()])
        return req

    sent_at: dict[str, float] = {}
    lags: list[float] = []
    dropped = answered = 0
    async with grpc.aio.insecure_channel(url) as channel:
        call = channel.stream_stream(
            STREAM,
            request_serializer=lambda m: m.SerializeToString(),
            response_deserializer=pb.ModelStreamInferResponse.FromString,
        )()

        async def send() -> None:
            start = time.perf_counter()
            i = 0
            while time.perf_counter() - start < seconds:
                sent_at[str(i)] = time.perf_counter()
                await call.write(request(i))
                i += 1
                await asyncio.sleep(max(0.0, start + i / fps - time.perf_counter()))
            await asyncio.sleep(0.5)
            await call.done_writing()

        writer = asyncio.ensure_future(send())
        async for answer in call:
            r = answer.infer_response
            if answer.error_message:
                continue
            answered += 1
            dropped += r.parameters["dropped"].int64_param
            lags.append(time.perf_counter() - sent_at[r.id])
        await writer
    return {
        "sent": len(sent_at),
        "answered": answered,
        "dropped": dropped,
        "answered_fps": round(answered / seconds, 1),
        "lag_p50_ms": round(statistics.median(lags) * 1e3, 1) if lags else None,
        "lag_p95_ms": round(float(np.quantile(lags, 0.95)) * 1e3, 1) if lags else None,
    }


def batch_means(port: int, model: str) -> dict[str, tuple[float, float]]:
    """(sum, count) of ``mmitf_request_batch_size_hands`` by transport, for ``model``."""
    import re
    import urllib.request

    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as r:
        text = r.read().decode()
    out: dict[str, tuple[float, float]] = {}
    pattern = (
        rf'^mmitf_request_batch_size_hands_(sum|count){{model="{model}",transport="(\w+)"}} (\S+)$'
    )
    for kind, transport, value in re.findall(pattern, text, re.M):
        total, count = out.get(transport, (0.0, 0.0))
        out[transport] = (float(value), count) if kind == "sum" else (total, float(value))
    return out


def keypoints(side: str, server: load.Server, url: str, body: Path, message: bytes,
              model: str, in_flight: int, seconds: float) -> dict[str, Any]:  # fmt: skip
    """One side's keypoints at ``in_flight``: wrk for HTTP, h2load for gRPC, and the mean batch
    its requests ran in."""
    from bench.peers import wrk

    transport = "http" if side == "http" else "grpc"
    before = batch_means(server.port, model).get(transport, (0.0, 0.0))
    if side == "http":
        r = wrk(server.port, "/predict", body, seconds, connections=in_flight)
        got = {"rps": round(r["rps"], 1), "p50_ms": r["p50_us"] / 1e3}
    else:
        got = load.h2load(f"http://{url}{INFER}", message, in_flight, seconds)
        assert got["http_statuses"] == ["200"], got
    after = batch_means(server.port, model).get(transport, (0.0, 0.0))
    got["mean_batch"] = round((after[0] - before[0]) / max(1.0, after[1] - before[1]), 1)
    return got


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--stream-seconds", type=float, default=10.0)
    parser.add_argument("--out", type=Path, default=load.ROOT / "bench/results/grpc_http.json")
    args = parser.parse_args()
    os.sched_setaffinity(0, {load.CLIENT_CORE})
    grpc_port = load.free_port()
    server = load.Server({**load.BATCHING_ON, "MMITF_GRPC_PORT": str(grpc_port)})
    url = f"127.0.0.1:{grpc_port}"
    import tempfile
    import urllib.request

    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/info", timeout=10) as r:
        model = json.loads(r.read())["default_model"]
    body = load.keypoints_body()
    message = keypoints_message(body, model)
    jpeg, objects = load.frame_640x480()
    boxes = np.array([o["box"] for o in objects], dtype=np.float32)
    rounds: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        body_file = Path(tmp) / "keypoints.json"
        body_file.write_bytes(body)
        try:
            keypoints("http", server, url, body_file, message, model, 4, 1.0)  # warm-up
            keypoints("grpc", server, url, body_file, message, model, 4, 1.0)
            for i in range(args.rounds):
                r: dict[str, Any] = {}
                sides = ("http", "grpc") if i % 2 == 0 else ("grpc", "http")
                for in_flight in (1, 32):
                    for side in sides:
                        r[f"{side}_{in_flight}"] = keypoints(
                            side, server, url, body_file, message, model, in_flight, args.seconds
                        )
                for side in sides:
                    r[f"{side}_stream"] = asyncio.run(
                        load.stream(server.port, jpeg, objects, 30, args.stream_seconds)
                        if side == "http"
                        else grpc_stream(url, jpeg, boxes, model, 30, args.stream_seconds)
                    )
                rounds.append(r)
                ws, gs = r["http_stream"], r["grpc_stream"]
                print(
                    f"round {i + 1}: keypoints p50 at 1: HTTP {r['http_1']['p50_ms']} ms, gRPC "
                    f"{r['grpc_1']['p50_ms']} ms; req/s at 32: HTTP {r['http_32']['rps']} "
                    f"(batches of {r['http_32']['mean_batch']}), gRPC {r['grpc_32']['rps']} "
                    f"(batches of {r['grpc_32']['mean_batch']}); stream lag p50: websocket "
                    f"{ws['lag_p50_ms']} ms ({ws['answered_fps']} fps), gRPC "
                    f"{gs['lag_p50_ms']} ms ({gs['answered_fps']} fps)",
                    flush=True,
                )
            floor = where_it_goes(server, url, body_file, message, model, args.seconds)
        finally:
            server.stop()
    floor |= frameworks_alone(args.seconds)
    handler = handler_alone(message)

    def med(key: str, field: str) -> float:
        return round(statistics.median(r[key][field] for r in rounds), 3)

    rows = [
        ("keypoints, 1 in flight: p50 ms", "1", "p50_ms"),
        ("keypoints, 32 in flight: requests a second", "32", "rps"),
        ("keypoints, 32 in flight: hands a batch", "32", "mean_batch"),
        ("640x480 stream at 30 fps: frames answered a second", "stream", "answered_fps"),
        ("  lag p50 ms", "stream", "lag_p50_ms"),
        ("  lag p95 ms", "stream", "lag_p95_ms"),
    ]
    table: dict[str, dict[str, float]] = {}
    print(f"\n{'median of ' + str(args.rounds) + ' rounds':52} {'HTTP/ws':>9} {'gRPC':>9} ratio")
    for label, key, field in rows:
        h, g = med(f"http_{key}", field), med(f"grpc_{key}", field)
        ratios = [r[f"grpc_{key}"][field] / r[f"http_{key}"][field] for r in rounds
                  if r[f"http_{key}"][field]]  # fmt: skip
        table[label.strip()] = {"http": h, "grpc": g,
                                "ratio": round(statistics.median(ratios), 3) if ratios else 0.0,
                                "ratio_min": round(min(ratios), 3) if ratios else 0.0,
                                "ratio_max": round(max(ratios), 3) if ratios else 0.0}  # fmt: skip
        print(f"{label:52} {h:9.2f} {g:9.2f} {table[label.strip()]['ratio']:5.2f}")
    for name, row in floor.items():
        print(f"{name:34} server CPU {row['server_cpu_ms_per_call']:.3f} ms a call, "
              f"{row['rps']} calls/s")  # fmt: skip
    print(f"the gRPC handler in process, no network: {handler['in_flight_1_rps']} calls/s at 1, "
          f"{handler['in_flight_32_rps']} at 32")  # fmt: skip
    write_results(
        args.out,
        {"rounds": rounds, "summary": table, "floors_32": floor, "handler_in_process": handler,
         "model": model,
         "seconds": args.seconds, "stream_seconds": args.stream_seconds},
    )  # fmt: skip


def where_it_goes(server: load.Server, url: str, body: Path, message: bytes,
                  model: str, seconds: float) -> dict[str, dict[str, float]]:  # fmt: skip
    """The service's CPU a call at 32 in flight: keypoints and an empty call, on each side."""
    from app.grpc import inference_pb2 as pb
    from bench.peers import wrk
    from bench.procfs import window

    empty = Path(body).with_name("empty.txt")
    empty.write_bytes(b"")
    live = pb.ServerLiveRequest().SerializeToString()
    sides = {
        "keypoints over HTTP": lambda: wrk(server.port, "/predict", body, seconds),
        "keypoints over gRPC": lambda: load.h2load(f"http://{url}{INFER}", message, 32, seconds),
        "empty: GET /healthz": lambda: wrk(server.port, "/healthz", empty, seconds, method="GET"),
        "empty: gRPC ServerLive": lambda: load.h2load(f"http://{url}{LIVE}", live, 32, seconds),
    }
    out: dict[str, dict[str, float]] = {}
    for name, run in sides.items():
        with window([server.proc.pid]) as w:
            r = run()
        out[name] = per_call(r, w.cpu[server.proc.pid])
    return out


def per_call(result: dict[str, Any], cpu_s: float) -> dict[str, float]:
    """A load's calls a second and the server's CPU ms a call."""
    calls = result.get("requests") or 1
    return {"rps": round(result["rps"], 1), "server_cpu_ms_per_call": round(cpu_s * 1e3 / calls, 3)}


BARE_HTTP = """
import uvloop
async def app(scope, receive, send):
    if scope["type"] == "http":
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})
"""
BARE_GRPC = """
import asyncio, sys, grpc, uvloop
async def live(request, context):
    return b""
async def main():
    server = grpc.aio.server()
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(
        "inference.GRPCInferenceService",
        {"ServerLive": grpc.unary_unary_rpc_method_handler(live)}),))
    server.add_insecure_port("127.0.0.1:" + sys.argv[1])
    await server.start()
    print("ready", flush=True)
    await server.wait_for_termination()
uvloop.install()
asyncio.run(main())
"""


IN_PROCESS = """
import asyncio, json, os, sys, time
os.sched_setaffinity(0, {%(core)d})
import uvloop
from app.grpc import inference_pb2 as pb
from app.grpc.service import InferenceService
from app.main import start_service, stop_service
from app.settings import Settings
from app.state import ServiceState
message = pb.ModelInferRequest.FromString(bytes.fromhex(sys.argv[1]))
class Context:  # what the handler asks of a call
    def invocation_metadata(self): return ()
    def peer(self): return "ipv4:127.0.0.1:1"
    def time_remaining(self): return None
    def add_done_callback(self, cb): pass
    def set_trailing_metadata(self, t): pass
    async def abort(self, code, details): raise RuntimeError(details)
async def main():
    state = ServiceState(Settings(grpc_port=0))
    await start_service(state)
    infer = InferenceService(state, "bench").handlers()["ModelInfer"][0]
    async def client(n):
        for _ in range(n):
            await infer(message, Context())
    out = {}
    for n_in_flight in (1, 32, 32):
        calls = 4000 // n_in_flight * n_in_flight
        t = time.perf_counter()
        await asyncio.gather(*(client(calls // n_in_flight) for _ in range(n_in_flight)))
        out[n_in_flight] = round(calls / (time.perf_counter() - t), 1)
    await stop_service(state)
    print(json.dumps(out))
uvloop.install()
asyncio.run(main())
"""


def handler_alone(message: bytes) -> dict[str, float]:
    """The service's own ``ModelInfer`` handler, every line of it (keys, admission, tensors,
    the batching queue, the model, the answer), called in process with no network and no
    grpc.aio, on the server's core: calls a second at 1 and 32 concurrent (at 32 its requests
    reach the queue together, as HTTP's do, and batch as HTTP's do)."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", IN_PROCESS % {"core": load.SERVER_CORE},
                           message.hex()], cwd=load.ROOT, capture_output=True, text=True,
                          check=True, env={**os.environ, "MMITF_LOG_LEVEL": "warning"})  # fmt: skip
    got = json.loads(done.stdout.strip().splitlines()[-1])
    return {"in_flight_1_rps": got["1"], "in_flight_32_rps": got["32"]}


def frameworks_alone(seconds: float) -> dict[str, dict[str, float]]:
    """The two frameworks with nothing of the service: a bare uvicorn ASGI app (httptools,
    uvloop) and a bare grpc.aio server (uvloop), each on the server's core, at 32 in flight."""
    import subprocess
    import sys
    import tempfile

    from bench.peers import wrk
    from bench.procfs import window

    out: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "bare_http.py").write_text(BARE_HTTP)
        (Path(tmp) / "bare_grpc.py").write_text(BARE_GRPC)
        empty = Path(tmp) / "empty.txt"
        empty.write_bytes(b"")
        http = load.Server({}, argv=["-m", "uvicorn", "bare_http:app", "--app-dir", tmp,
                                     "--port", "{port}", "--log-level", "warning",
                                     "--no-access-log"], readiness="/")  # fmt: skip
        grpc_port = load.free_port()
        grpc = subprocess.Popen(["taskset", "-c", str(load.SERVER_CORE), sys.executable,
                                 str(Path(tmp) / "bare_grpc.py"), str(grpc_port)],
                                stdout=subprocess.PIPE, text=True)  # fmt: skip
        try:
            assert grpc.stdout is not None and grpc.stdout.readline().strip() == "ready"
            from app.grpc import inference_pb2 as pb

            live = pb.ServerLiveRequest().SerializeToString()
            for name, pid, run in (
                ("framework alone: uvicorn", http.proc.pid,
                 lambda: wrk(http.port, "/", empty, seconds, method="GET")),
                ("framework alone: grpc.aio", grpc.pid,
                 lambda: load.h2load(f"http://127.0.0.1:{grpc_port}{LIVE}", live, 32, seconds)),
            ):  # fmt: skip
                with window([pid]) as w:
                    r = run()
                out[name] = per_call(r, w.cpu[pid])
        finally:
            http.stop()
            grpc.terminate()
            grpc.wait(10)
    return out


if __name__ == "__main__":
    main()
