"""The service's latency and throughput targets, each as an A/B in short interleaved slices.

    python -m bench targets [--pairs 12] [--slice 1.0] [--stream-s 10] [--only image]
                            [--out bench/results/targets.json]

``python -m bench load`` runs each route for 4 s in turn, so a stall of this VM's core (tens of
ms, a few times a second on a bad stretch) lands in one route's run and not the other's, and the
targets it checks flip from run to run. Here the two sides of each target alternate in slices of
``--slice`` seconds, ``--pairs`` times, on one server (``mmitf serve`` pinned to core 0 with the
benchmark routes on; this client on core 1), and each side's latencies are pooled over its
slices, so both meet the same stretch of the machine:

- keypoints at 32 connections: ``POST /predict`` (batching on, the defaults) against the ceiling
  ``/_bench/features`` (parse, validate, features): the throughput share and ``/predict``'s p99
  (targets: at least 0.8, at most 50 ms), and the ceiling's own p99;
- keypoints at 1 connection: ``/predict``'s median against ``/_bench/direct`` (the model run in
  the handler, no queue; target: at most 1.1 times), and against the ceiling route (target: at
  most 0.5 ms above it);
- the 640 x 480 JPEG with its objects (multipart, 1 connection) against MediaPipe alone on that
  frame: a detector with the server's settings made on the server's core, run back to back
  there between the image slices while the servers idle (targets: the image path's median at
  most MediaPipe's plus 5 ms, and plus 3 ms); also against MediaPipe's time inside those
  requests (``timings_ms.hands``), and against the floor: the same frame to the ``frame`` peer
  of ``bench/peer_servers.py`` (form, decode, MediaPipe, the service's default model, an orjson
  answer, and nothing else), started beside the service on its core and sent its slices in
  turn with it, so that its median over MediaPipe alone is what any server on this stack adds
  here. Before it is timed the floor must score the frame's objects as the service does
  (within 1e-6): a floor that computed something else would be no floor;
- one websocket stream of that frame and its objects at 30 frames/s for ``--stream-s`` seconds
  (target: answered at 30 frames/s from its second second on, ``bench/load.py``'s ``stream``),
  with its answers' lag behind their frames.

A busy loop on the server's core for 3 s, first and last, says how much of it the machine took.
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

# bench/load.py: the server, the client, the request bodies, the stall meter
from bench import load, write_results
from bench.peers import PEER_ARGV, TOLERANCE


def _q(values: list[float], q: float) -> float:
    return round(float(np.quantile(values, q)) * 1e3, 2)


def ab(
    port: int, a: bytes, b: bytes, connections: int, pairs: int, seconds: float
) -> dict[str, Any]:
    """``a`` and ``b`` in alternating closed-loop slices (``b`` first in every other pair)."""
    lat: dict[str, list[float]] = {"a": [], "b": []}
    took = {"a": 0.0, "b": 0.0}
    ratios = []
    for k in range(pairs):
        rps = {}
        for side in ("a", "b") if k % 2 == 0 else ("b", "a"):
            request = a if side == "a" else b
            t = time.perf_counter()
            r = asyncio.run(
                load.closed_loop(port, request, connections, seconds, latencies=lat[side])
            )
            took[side] += time.perf_counter() - t
            rps[side] = r["rps"]
        ratios.append(rps["a"] / rps["b"])
    out: dict[str, Any] = {}
    for side in ("a", "b"):
        v = lat[side]
        out[side] = {"requests": len(v), "rps": round(len(v) / took[side], 1),
                     "p50_ms": _q(v, 0.5), "p99_ms": _q(v, 0.99)}  # fmt: skip
    out["rps_ratio_per_pair"] = [round(x, 3) for x in ratios]
    return out


def image_against_mediapipe(
    port: int, floor_port: int, pairs: int, seconds: float
) -> dict[str, Any]:
    from app.vision.decode import decode

    jpeg, objects = load.frame_640x480()
    form, form_type = load.multipart(jpeg, objects)
    request = load.http_request("/predict", form, form_type)
    floor_request = load.http_request("/rank", form, form_type)
    rgb = decode(jpeg, max_pixels=10**8, max_side=10**5).rgb
    os.sched_setaffinity(0, {load.SERVER_CORE})  # MediaPipe's threads start on the server's core
    detector = load.photo_detector()
    for _ in range(5):
        detector.detect(rgb)
    os.sched_setaffinity(0, {load.CLIENT_CORE})
    check_floor(port, floor_port, request, floor_request, len(objects))
    image: list[float] = []
    floor: list[float] = []
    alone: list[float] = []
    steps: list[dict[str, float]] = []
    floors: list[bytes] = []  # the floor's answers
    try:
        for k in range(pairs):
            answers: list[bytes] = []
            for side in ("mmitf", "floor") if k % 2 == 0 else ("floor", "mmitf"):
                if side == "mmitf":
                    run = load.closed_loop(port, request, 1, seconds, answers, image)
                else:
                    run = load.closed_loop(floor_port, floor_request, 1, seconds, floors, floor)
                asyncio.run(run)
            steps += [json.loads(a)["timings_ms"] for a in answers]
            os.sched_setaffinity(0, {load.SERVER_CORE})
            try:
                for _ in range(max(5, int(seconds * 25))):
                    t = time.perf_counter()
                    detector.detect(rgb)
                    alone.append(time.perf_counter() - t)
            finally:
                os.sched_setaffinity(0, {load.CLIENT_CORE})
    finally:
        detector.close()
    if not json.loads(floors[-1])["ranking"]:
        raise SystemExit("the floor server found no hand on the frame: its figure is no floor")
    med = {k: round(statistics.median(s[k] for s in steps), 2) for k in steps[0]}
    return {
        "requests": len(image),
        "p50_ms": _q(image, 0.5),
        "floor_requests": len(floor),
        "floor_p50_ms": _q(floor, 0.5),
        "mediapipe_alone_runs": len(alone),
        "mediapipe_alone_p50_ms": _q(alone, 0.5),
        "in_request_timings_p50_ms": med,
    }


def check_floor(
    port: int, floor_port: int, request: bytes, floor_request: bytes, objects: int
) -> None:
    """The floor finds the hand and scores every object of the frame as the service does."""
    answers: dict[str, list[bytes]] = {"mmitf": [], "floor": []}
    asyncio.run(load.closed_loop(port, request, 1, 0.01, answers["mmitf"]))
    asyncio.run(load.closed_loop(floor_port, floor_request, 1, 0.01, answers["floor"]))
    if not answers["mmitf"] or not answers["floor"]:
        raise SystemExit(f"the service or the floor did not answer the frame with 200: {answers}")
    hand = json.loads(answers["mmitf"][0])["hands"][0]
    want = {e["index"]: e["score"] for e in hand["ranking"]} | {-1: hand["no_object_score"]}
    answer = json.loads(answers["floor"][0])
    if not answer["ranking"]:
        raise SystemExit("the floor server found no hand on the frame: its figure is no floor")
    got = {e["index"]: e["score"] for e in answer["ranking"]} | {-1: answer["none_score"]}
    off = {i: (got.get(i), want[i]) for i in want if abs(got.get(i, 1e9) - want[i]) > TOLERANCE}
    if got.keys() != want.keys() or len(want) != objects + 1 or off:
        raise SystemExit(f"the floor scores the frame otherwise than the service: {off or got}")
    print("checked: the floor scores the frame as the service does", flush=True)


def image_checks(img: dict[str, Any]) -> dict[str, float]:
    alone, hands = img["mediapipe_alone_p50_ms"], img["in_request_timings_p50_ms"]["hands"]
    return {
        "image_median_minus_mediapipe_ms": round(img["p50_ms"] - alone, 2),
        "image_median_minus_in_request_mediapipe_ms": round(img["p50_ms"] - hands, 2),
        "floor_median_minus_mediapipe_ms": round(img["floor_p50_ms"] - alone, 2),
        "image_median_minus_floor_ms": round(img["p50_ms"] - img["floor_p50_ms"], 2),
    }


def floor_server(port: int) -> load.Server:
    """``bench/peer_servers.py``'s ``frame`` peer on the file of the model the service on
    ``port`` serves frames with (its default, from ``GET /info``)."""
    from urllib.request import urlopen

    with urlopen(f"http://127.0.0.1:{port}/info", timeout=10) as answer:
        info = json.loads(answer.read())
    onnx = load.ROOT / "weights" / info["models"][info["default_model"]]["file"]
    return load.Server({"PEER": "frame", "PEER_ONNX": str(onnx)}, argv=PEER_ARGV)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=12)
    parser.add_argument("--slice", type=float, default=1.0, help="seconds per slice")
    parser.add_argument("--stream-s", type=float, default=10.0, help="the 30 fps stream's length")
    parser.add_argument("--only", choices=["image"], help="the image path's figures alone")
    parser.add_argument("--out", type=Path, default=load.ROOT / "bench/results/targets.json")
    args = parser.parse_args()
    os.sched_setaffinity(0, {load.CLIENT_CORE})
    body = load.keypoints_body()
    predict, direct, ceiling = (
        load.http_request(path, body, "application/json")
        for path in ("/predict", "/_bench/direct", "/_bench/features")
    )
    stalls_before = load.stalls(load.SERVER_CORE)
    print(f"server core, a busy loop for 3 s: {stalls_before}", flush=True)
    result: dict[str, Any] = {"pairs": args.pairs, "slice_s": args.slice}
    checks: dict[str, Any] = {}
    server = load.Server(load.BATCHING_ON)
    try:
        if args.only is None:
            c32 = ab(server.port, predict, ceiling, 32, args.pairs, args.slice)
            print(f"c=32 /predict {c32['a']}, ceiling {c32['b']}", flush=True)
            c1 = ab(server.port, predict, direct, 1, args.pairs, args.slice)
            print(f"c=1 /predict {c1['a']}, direct {c1['b']}", flush=True)
            c1c = ab(server.port, predict, ceiling, 1, args.pairs, args.slice)
            print(f"c=1 /predict {c1c['a']}, ceiling {c1c['b']}", flush=True)
            result |= {
                "keypoints_c32": {"predict": c32["a"], "ceiling": c32["b"],
                                  "rps_ratio_per_pair": c32["rps_ratio_per_pair"]},
                "keypoints_c1": {"predict": c1["a"], "direct": c1["b"],
                                 "rps_ratio_per_pair": c1["rps_ratio_per_pair"]},
                "keypoints_c1_ceiling": {"predict": c1c["a"], "ceiling": c1c["b"],
                                         "rps_ratio_per_pair": c1c["rps_ratio_per_pair"]},
            }  # fmt: skip
            checks |= {
                "c32_share_of_ceiling": round(c32["a"]["rps"] / c32["b"]["rps"], 3),
                "c32_p99_ms": c32["a"]["p99_ms"],
                "ceiling_c32_p99_ms": c32["b"]["p99_ms"],
                "c1_median_vs_direct": round(c1["a"]["p50_ms"] / c1["b"]["p50_ms"], 3),
                "c1_median_minus_ceiling_ms": round(c1c["a"]["p50_ms"] - c1c["b"]["p50_ms"], 3),
            }
        floor = floor_server(server.port)
        try:
            img = image_against_mediapipe(server.port, floor.port, args.pairs, args.slice)
        finally:
            floor.stop()
        print(f"image {img}", flush=True)
        result["image_640x480"] = img
        checks |= image_checks(img)
        if args.only is None:
            jpeg, objects = load.frame_640x480()
            live = asyncio.run(load.stream(server.port, jpeg, objects, 30, args.stream_s))
            print(f"stream at 30 frames/s: {live}", flush=True)
            result["stream_30fps"] = live
            checks |= {
                "stream_30fps_answered_fps": live["answered_fps_after_1s"],
                "stream_30fps_lag_p50_ms": live["lag_p50_ms"],
            }
    finally:
        server.stop()
    stalls_after = load.stalls(load.SERVER_CORE)
    # (the bar's name, the figure it is on, its test)
    bars = [
        ("c32_share_of_ceiling", "c32_share_of_ceiling", lambda v: v >= 0.8),
        ("c32_p99_ms", "c32_p99_ms", lambda v: v <= 50),
        ("c1_median_vs_direct", "c1_median_vs_direct", lambda v: v <= 1.1),
        ("image_median_minus_mediapipe_ms", "image_median_minus_mediapipe_ms", lambda v: v <= 5),
        ("c1_median_minus_ceiling_ms", "c1_median_minus_ceiling_ms", lambda v: v <= 0.5),
        ("image_median_minus_mediapipe_ms_3", "image_median_minus_mediapipe_ms",
         lambda v: v <= 3),
        ("stream_30fps_answered_fps", "stream_30fps_answered_fps",
         lambda v: v >= 29.7),  # ≥ 99 % of the frames
    ]  # fmt: skip
    bars = [b for b in bars if b[1] in checks]  # --only: the bars of what was measured
    targets = {name: bool(test(checks[figure])) for name, figure, test in bars}
    print(f"\n{'target':44} {'measured':>10}   met")
    for name, figure, _ in bars:
        print(f"{name:44} {checks[figure]:>10}   {'yes' if targets[name] else 'no'}")
    barred = {figure for _, figure, _ in bars}
    for key in (k for k in checks if k not in barred):  # figures with no bar, in their order
        print(f"{key:44} {checks[key]:>10}")
    print(f"server core stalls: before {stalls_before}, after {stalls_after}")
    result |= {
        "server_core_stalls": {"before": stalls_before, "after": stalls_after},
        "checks": checks,
        "met": targets,
    }
    write_results(args.out, result)


if __name__ == "__main__":
    main()
