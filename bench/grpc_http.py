"""gRPC beside HTTP on one server, interleaved: keypoints, and an image stream.

    python -m bench grpc_http [--rounds 3] [--seconds 4] [--stream-seconds 10]
                         [--out bench/results/grpc_http.json]

One ``mmitf serve`` (pinned to core 0, ONNX Runtime on one thread) with ``MMITF_GRPC_PORT``;
the clients on core 1, the sides alternating within each round:

- **keypoints at 1 and at 32 concurrent**: ``POST /predict`` with a keypoints body (one hand, ten
  objects; the raw HTTP/1.1 client of ``tests/load.py``) against ``ModelInfer`` on
  ``{default}-keypoints`` with the same hand and objects as raw tensors (``grpc.aio``, the
  request serialized once, the answer not parsed, as the HTTP client leaves its JSON unparsed),
  closed loop for ``--seconds``: p50 at 1, requests a second at 32;
- **a 640 x 480 image stream at 30 fps** for ``--stream-seconds``: the websocket (``/stream``,
  objects in its ``objects`` message) against ``ModelStreamInfer`` on ``{default}-image`` (the
  boxes sent with each frame): frames answered, lag p50 / p95;
- **where the difference goes** (once, after the rounds, 32 concurrent for ``--seconds``): the
  server's CPU time a call (``/proc``) of keypoints over each, and of an empty call over each
  (``ServerLive`` against ``GET /healthz``: the frameworks' own floor), and the mean batch the
  model's queue ran for each (``mmitf_batch_size_hands``).

Both clients are Python on one core: the client's own cost is in each figure, gRPC's C core
client against a few lines of asyncio for HTTP/1.1.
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
from tests.load import summary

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


async def grpc_closed_loop(
    url: str, message: bytes, concurrency: int, seconds: float, method: str = INFER
) -> Any:
    import grpc

    async with grpc.aio.insecure_channel(url) as channel:
        call = channel.unary_unary(method)  # bytes in, bytes out: no (de)serialization here
        latencies: list[float] = []
        errors = 0
        end = time.perf_counter() + seconds

        async def worker() -> None:
            nonlocal errors
            while time.perf_counter() < end:
                t = time.perf_counter()
                try:
                    await call(message)
                except grpc.RpcError:
                    errors += 1
                latencies.append(time.perf_counter() - t)

        start = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(concurrency)))
        return summary(latencies, time.perf_counter() - start, errors)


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
    import urllib.request

    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/info", timeout=10) as r:
        model = json.loads(r.read())["default_model"]
    body = load.keypoints_body()
    http_request = load.http_request("/predict", body, "application/json")
    message = keypoints_message(body, model)
    jpeg, objects = load.frame_640x480()
    boxes = np.array([o["box"] for o in objects], dtype=np.float32)
    rounds: list[dict[str, Any]] = []
    try:
        asyncio.run(load.closed_loop(server.port, http_request, 4, 1.0))  # warm-up
        asyncio.run(grpc_closed_loop(url, message, 4, 1.0))
        for i in range(args.rounds):
            r: dict[str, Any] = {}
            sides = ("http", "grpc") if i % 2 == 0 else ("grpc", "http")
            for concurrency in (1, 32):
                for side in sides:
                    r[f"{side}_{concurrency}"] = asyncio.run(
                        load.closed_loop(server.port, http_request, concurrency, args.seconds)
                        if side == "http"
                        else grpc_closed_loop(url, message, concurrency, args.seconds)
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
                f"{r['grpc_1']['p50_ms']} ms; req/s at 32: HTTP {r['http_32']['rps']}, gRPC "
                f"{r['grpc_32']['rps']}; stream lag p50: websocket {ws['lag_p50_ms']} ms "
                f"({ws['answered_fps']} fps), gRPC {gs['lag_p50_ms']} ms "
                f"({gs['answered_fps']} fps)",
                flush=True,
            )
        floor = where_it_goes(server, url, http_request, message, model, args.seconds)
    finally:
        server.stop()

    def med(key: str, field: str) -> float:
        return round(statistics.median(r[key][field] for r in rounds), 2)

    rows = [
        ("keypoints, 1 concurrent: p50 ms", "1", "p50_ms"),
        ("keypoints, 32 concurrent: requests a second", "32", "rps"),
        ("keypoints, 32 concurrent: p50 ms", "32", "p50_ms"),
        ("640x480 stream at 30 fps: frames answered a second", "stream", "answered_fps"),
        ("  lag p50 ms", "stream", "lag_p50_ms"),
        ("  lag p95 ms", "stream", "lag_p95_ms"),
    ]
    table: dict[str, dict[str, float]] = {}
    print(f"\n{'median of ' + str(args.rounds) + ' rounds':52} {'HTTP/ws':>9} {'gRPC':>9} ratio")
    for label, key, field in rows:
        h, g = med(f"http_{key}", field), med(f"grpc_{key}", field)
        table[label.strip()] = {"http": h, "grpc": g, "ratio": round(g / h, 3) if h else 0.0}
        print(f"{label:52} {h:9.2f} {g:9.2f} {g / h if h else 0:5.2f}")
    for name, row in floor.items():
        print(f"{name:32} server CPU {row['server_cpu_ms_per_call']:.3f} ms a call, "
              f"{row['rps']} calls/s" + (f", mean batch {row['mean_batch']}"
                                          if "mean_batch" in row else ""))  # fmt: skip
    write_results(
        args.out,
        {"rounds": rounds, "summary": table, "where_it_goes_32": floor, "model": model,
         "seconds": args.seconds, "stream_seconds": args.stream_seconds},
    )  # fmt: skip


def where_it_goes(server: load.Server, url: str, http_request: bytes, message: bytes,
                  model: str, seconds: float) -> dict[str, dict[str, float]]:  # fmt: skip
    import re
    import urllib.request

    from bench.procfs import window

    def batches() -> tuple[float, float]:
        with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/metrics", timeout=10) as r:
            text = r.read().decode()
        found = [re.search(rf'mmitf_batch_size_hands_{k}{{model="{model}"}} (\S+)', text)
                 for k in ("count", "sum")]  # fmt: skip
        return tuple(float(m.group(1)) if m else 0.0 for m in found)  # type: ignore[return-value]

    healthz = b"GET /healthz HTTP/1.1\r\nHost: mmitf\r\n\r\n"
    empty = b""  # ServerLiveRequest, serialized
    sides = {
        "keypoints over HTTP": lambda: load.closed_loop(server.port, http_request, 32, seconds),
        "keypoints over gRPC": lambda: grpc_closed_loop(url, message, 32, seconds),
        "empty: GET /healthz": lambda: load.closed_loop(server.port, healthz, 32, seconds),
        "empty: gRPC ServerLive": lambda: grpc_closed_loop(url, empty, 32, seconds, LIVE),
    }
    out: dict[str, dict[str, float]] = {}
    for name, run in sides.items():
        c0, s0 = batches()
        with window([server.proc.pid]) as w:
            r = asyncio.run(run())
        c1, s1 = batches()
        cpu_ms = w.cpu[server.proc.pid] * 1e3 / max(1, r["requests"])
        row = {"rps": r["rps"], "server_cpu_ms_per_call": round(cpu_ms, 3)}
        if name.startswith("keypoints"):
            row["mean_batch"] = round((s1 - s0) / max(1.0, c1 - c0), 1)
        out[name] = row
    return out


if __name__ == "__main__":
    main()
