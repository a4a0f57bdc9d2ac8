"""Capacity: the CPU time and memory each kind of work costs, and the fleet they size.

    python -m bench capacity [--rounds 2] [--seconds 5] [--stream-seconds 6]
                             [--detector base|tiny|none] [--detector-size 960] [--detections 1]
                             [--refresh-s 30] [--target 0.6] [--out bench/results/capacity.json]

The CPU time and memory each kind of work costs the service, measured on the machine this runs
on, and from them the cores and pods a fleet of streaming robots needs.

CPU time is the server process's own: utime + stime of all its threads (``/proc/PID/stat``) over
the measured window, divided by the requests, frames or stream-seconds in it; not wall time, so a
figure holds at any load (but not across machines, nor across this machine's drift: it is a VM
whose speed moves by up to 2x within an hour; the rounds show the spread). The server is
``mmitf serve`` as ``bench/load.py``'s ``Server`` runs it, one process pinned to core 0 (one pod:
one worker process on one core), and this client runs on core 1. Per round (the order of the two
servers turned each round):

- server A, no object detector: keypoints ``POST /predict`` (``bench/load.py``'s body: one hand,
  ten objects) closed-loop at 32 connections (batched, the CPU-cheapest) and at a light constant
  100 requests/s (batches of one); a 640 x 480 JPEG with its objects, multipart, one connection;
  a websocket stream of that JPEG with its objects sent in the stream's ``objects`` message
  (hands only: the hand tracker, no detector) at 30 and at 15 frames/s; streams of keypoints
  requests (text messages) at 30 and 15 a second (a robot that finds the hands itself), 8 at
  once, as a pod would hold several (a message costs less when others keep the core busy:
  batching, no halt between messages); and the memory per stream: image streams at 5 frames/s
  opened one every 2 s, RSS and PSS sampled with each number open. A stream's cost per
  stream-second is its CPU time per answered frame times the frame rate (what it needs to be
  answered in full: one that does not keep up answers fewer frames, and its CPU time per wall
  second understates that);
- server B, with an object detector (``--detector``): the same JPEG sent *without* objects, one
  connection, so each request runs the detector; its CPU time less that of the image request
  with objects (A) is one detection's. Only a stand-in can be measured here: the real checkpoint
  (``google/owlv2-base-patch16-ensemble``) cannot be downloaded on this machine, so ``base``
  (the default) exports the same architecture (ViT-B/16 at ``--detector-size``, 960 as the real
  one) with random weights, which costs the same compute (``bench/detector.py`` does the same);
  ``tiny`` measures the tiny random OWLv2 the tests use (``mmitf detector tiny``: its figure says
  nothing about the real detector); the export is cached under ``~/.cache/mmitf-bench`` (a
few minutes, once).

A stream's re-detection runs in the background every ``MMITF_DETECTOR_REFRESH_S`` (30 s) and when
the scene changes (``docs/detector.md``); its cost per stream-second is computed here as one
detection's CPU time over ``--refresh-s`` (a static scene: no change-triggered re-detection),
added to the hands-only stream's.

The fleet table: for 10, 100 and 1,000 robots at 15 and 30 frames/s, keypoints streams, image
streams hands only, and image streams with re-detection. A pod is one worker process
(``mmitf serve``) on one core, or on two with re-detection (the worker's one
detector thread runs beside the streams' threads); it holds as many streams as keep its cores
at most ``--target`` busy (60 %: a slow spell of the machine, a burst, or a lost pod's streams
landing on the rest do not overload them), at least one (``pod busy`` shows where that one is
over the target), and there is one pod more than needed (N+1). Streams stay on the pod they
connected to, so a pod holds a whole number of them. A stream whose frames, served one at a
time, need more than 0.9 of a thread's time (or whose re-detections need more than 0.9 of the
detector thread's) does not keep up on this CPU at all, however many pods: the table says so.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, cast

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import write_results  # noqa: E402
from bench.load import (  # noqa: E402
    CLIENT_CORE,
    SERVER_CORE,
    Server,
    closed_loop,
    frame_640x480,
    http_request,
    keypoints_body,
    multipart,
    open_loop,
    stream,
)
from bench.procfs import Window, cpu_model, load_now, memory_mb, wait_quiet, window  # noqa: E402

ROBOTS = (10, 100, 1000)
RATES = (15, 30)
LIGHT_RPS = 100.0
MEMORY_STREAMS, MEMORY_FPS, MEMORY_GAP_S = 4, 5.0, 2.0
KEYPOINTS_STREAMS = 8  # at once: a pod holds several (one alone costs more a message)
ONE_CORE = 0.9  # the most of one thread's time a stream's work may take and keep up
CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "mmitf-bench"


# ----------------------------------------------------------------------------- the detector


def detector_folder(kind: str, size: int) -> tuple[Path | None, str]:
    """The exported stand-in detector (made once, then cached) and what it is; ``None`` and why
    when it cannot be made."""
    if kind == "none":
        return None, "not measured (--detector none)"
    folder = CACHE / (f"owlv2-base-{size}" if kind == "base" else "owlv2-tiny")
    what = (
        f"OWLv2 base architecture (ViT-B/16, {size} x {size} input), random weights"
        if kind == "base"
        else "the tiny random OWLv2 of the tests (mmitf detector tiny): not the real detector's "
        "cost"
    )
    if (folder / "onnx" / "detector.json").exists():
        return folder / "onnx", what
    try:
        # bench/detector.py's base checkpoint and queries (it needs torch: imported here)
        detector_bench = importlib.import_module("bench.detector")
        from model_export.detector import build_tiny_checkpoint, export
    except ImportError as exc:  # torch and transformers: the train extra
        return None, f"cannot be measured: exporting a stand-in needs torch ({exc})"
    print(f"exporting the stand-in detector to {folder} (once; minutes)", flush=True)
    os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
    try:
        t = time.perf_counter()
        ckpt = (
            detector_bench.base_checkpoint(folder / "checkpoint", size)
            if kind == "base"
            else build_tiny_checkpoint(folder / "checkpoint")
        )
        export(ckpt, folder / "onnx", queries=detector_bench.QUERIES, strict=False)
        print(f"  exported in {time.perf_counter() - t:.0f} s", flush=True)
    except Exception as exc:  # said in the results; the rest still runs
        return None, f"cannot be measured: the export failed ({type(exc).__name__}: {exc})"
    finally:
        os.sched_setaffinity(0, {CLIENT_CORE})
    return folder / "onnx", what


# ----------------------------------------------------------------------------- measuring


@contextmanager
def cpu_of(server: Server) -> Iterator[Window]:
    """The server process's CPU time over the block (``taskset`` execs it: one pid)."""
    with window([server.proc.pid]) as w:
        yield w


def per(w: Window, count: float) -> float:
    """CPU-ms of the server per unit of ``count``."""
    return round(w.server_s * 1e3 / count, 3) if count else float("nan")


def measure_a(args: argparse.Namespace) -> dict[str, Any]:
    """Server A, hands only (no detector): every figure but the detection's."""
    kp = keypoints_body()
    kp_request = http_request("/predict", kp, "application/json")
    jpeg, objects = frame_640x480()
    form, content_type = multipart(jpeg, objects)
    image_request = http_request("/predict", form, content_type)
    out: dict[str, Any] = {"load_before": wait_quiet()}
    server = Server({"MMITF_MAX_STREAMS": "64"})
    pid = server.proc.pid
    try:
        asyncio.run(closed_loop(server.port, kp_request, 16, 1.0))  # warm
        with cpu_of(server) as w:
            r = asyncio.run(closed_loop(server.port, kp_request, 32, args.seconds))
        out["keypoints_32"] = {**r, "cpu_ms": per(w, r["requests"]), **w.summary()}
        with cpu_of(server) as w:
            r = asyncio.run(open_loop(server.port, kp_request, LIGHT_RPS, args.seconds))
        out["keypoints_light"] = {**r, "cpu_ms": per(w, r["requests"]), **w.summary()}

        asyncio.run(closed_loop(server.port, image_request, 1, 1.0))  # warm
        with cpu_of(server) as w:
            r = asyncio.run(closed_loop(server.port, image_request, 1, args.seconds))
        out["image"] = {**r, "cpu_ms": per(w, r["requests"]), **w.summary()}

        for fps in (30, 15):
            with cpu_of(server) as w:
                s = asyncio.run(stream(server.port, jpeg, objects, fps, args.stream_seconds))
            out[f"stream_hands_{fps}fps"] = {
                **s,
                "cpu_ms_per_frame": per(w, s["answered"]),
                # what the stream asks for: every frame answered (one that does not keep up
                # answers fewer, and its measured CPU time says less than it needs)
                "cpu_ms_per_stream_s_all_answered": round(per(w, s["answered"]) * fps, 1),
                **w.summary(),
            }
        # websockets sends a str as a text message: a keypoints request (docs/api.md)
        text = cast(bytes, kp.decode())
        kp_objects = json.loads(kp)["objects"]
        for fps in (30, 15):

            async def several(fps: float = fps) -> list[dict[str, Any]]:
                return list(await asyncio.gather(*(
                    stream(server.port, text, kp_objects, fps, args.stream_seconds)
                    for _ in range(KEYPOINTS_STREAMS)
                )))  # fmt: skip

            with cpu_of(server) as w:
                runs = asyncio.run(several())
            answered = sum(r["answered"] for r in runs)
            out[f"stream_keypoints_{fps}fps"] = {
                "streams": KEYPOINTS_STREAMS,
                "answered_fps_after_1s": [r["answered_fps_after_1s"] for r in runs],
                "lag_p95_ms": [r["lag_p95_ms"] for r in runs],
                "cpu_ms_per_frame": per(w, answered),
                "cpu_ms_per_stream_s_all_answered": round(per(w, answered) * fps, 1),
                **w.summary(),
            }
        time.sleep(1.0)  # the last stream's track ends
        out["memory"] = asyncio.run(memory_ramp(server.port, pid, jpeg, objects))
        time.sleep(2.0)
        out["memory"]["after_close"] = memory_mb(pid)
    finally:
        server.stop()
    return out


async def memory_ramp(
    port: int, pid: int, jpeg: bytes, objects: list[dict[str, Any]]
) -> dict[str, Any]:
    """Image streams opened one every ``MEMORY_GAP_S`` (at ``MEMORY_FPS``, so that one core
    serves them all), all closed together; the server's memory with each number open."""
    samples = [{"streams": 0, **memory_mb(pid)}]
    tasks = []
    for j in range(MEMORY_STREAMS):
        seconds = (MEMORY_STREAMS - j) * MEMORY_GAP_S + 0.5
        tasks.append(asyncio.create_task(stream(port, jpeg, objects, MEMORY_FPS, seconds)))
        await asyncio.sleep(MEMORY_GAP_S)
        samples.append({"streams": j + 1, **memory_mb(pid)})
    await asyncio.gather(*tasks)
    n = [s["streams"] for s in samples[1:]]

    def slope(key: str) -> float:
        return round(float(np.polyfit(n, [s[key] for s in samples[1:]], 1)[0]), 1)

    return {
        "samples": samples,
        # the marginal cost is the slope from one stream open on (before issue 29 the first
        # stream took a spare MediaPipe instance made at start-up and each one after made its
        # own; a stream's track is now a few rectangles)
        "rss_mb_per_stream": slope("rss_mb"),
        "pss_mb_per_stream": slope("pss_mb"),
        "rss_mb_first_stream": round(samples[1]["rss_mb"] - samples[0]["rss_mb"], 1),
    }


def measure_b(folder: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Server B, with the stand-in detector: images without objects, so each runs it."""
    jpeg, _ = frame_640x480()
    request = http_request("/predict", jpeg, "image/jpeg")
    out: dict[str, Any] = {"load_before": wait_quiet()}
    env = {
        "MMITF_DETECTOR_DIR": str(folder),
        "MMITF_DETECTOR_THREADS": "1",  # the default
        "MMITF_DEADLINE_MS": "600000",  # a detection takes seconds on one core
    }
    t = time.perf_counter()
    server = Server(env)
    out["start_s"] = round(time.perf_counter() - t, 1)
    try:
        out["rss_mb_idle"] = memory_mb(server.proc.pid)
        bodies: list[bytes] = []  # warm already: the service ran the detector once to start
        runs = []
        with cpu_of(server) as w:
            for _ in range(args.detections):  # one request each
                runs.append(asyncio.run(closed_loop(server.port, request, 1, 0.05, bodies)))
        count = sum(r["requests"] for r in runs)
        errors = sum(r["errors"] for r in runs)
        walls = [json.loads(b)["timings_ms"]["objects"] for b in bodies if b.startswith(b"{")]
        out["image_without_objects"] = {
            "requests": count,
            "errors": errors,
            "cpu_ms": per(w, count),
            "detector_wall_ms": walls,
            **w.summary(),
        }
        out["rss_mb_after"] = memory_mb(server.proc.pid)
    finally:
        server.stop()
    return out


# ----------------------------------------------------------------------------- sizing


def pod_plan(own_ms: float, detect_ms: float, robots: int, target: float) -> dict[str, Any]:
    """The pods for ``robots`` streams that each cost ``own_ms`` CPU-ms a second (decode,
    the hand models, the transformer) and ``detect_ms``
    (their re-detections, on the worker's one detector thread). A pod is one worker process on
    one core, or two with re-detection (its detector thread runs beside the streams'); it holds
    as many streams as keep its cores at most ``target`` busy, and at least one (``pod_busy``
    then says by how much it is over). A stream whose own frames, or whose re-detections, take
    more than ``ONE_CORE`` of one thread's time does not keep up at all (the service's own
    measure of keeping up, ``app/http/stream.py``): no pods. One pod more than needed: N+1."""
    own, detect = own_ms / 1e3, detect_ms / 1e3
    plan: dict[str, Any] = {"robots": robots, "cpu_ms": round(own_ms + detect_ms, 1),
                            "busy_cores": round(robots * (own + detect), 1)}  # fmt: skip
    if own > ONE_CORE or detect > ONE_CORE:
        plan.update(pods=None, cores=None, streams_per_pod=0, pod_cores=None, pod_busy=None)
        plan["why"] = (
            f"a stream needs {own:.2f} of a thread's time for its frames"
            + (f" and {detect:.2f} of the detector's" if detect else "")
            + f", over {ONE_CORE}"
        )
        return plan
    pod_cores = 2 if detect else 1
    per_pod = max(1, math.floor(target * pod_cores / (own + detect) + 1e-9))
    if detect:  # the worker's one detector thread
        per_pod = min(per_pod, max(1, math.floor(ONE_CORE / detect + 1e-9)))
    pods = math.ceil(robots / per_pod) + 1
    plan.update(pod_cores=pod_cores, streams_per_pod=per_pod,
                pod_busy=round(per_pod * (own + detect) / pod_cores, 2), pods=pods,
                cores=pods * pod_cores)  # fmt: skip
    return plan


def each(rounds: list[dict[str, Any]], get: Callable[[dict[str, Any]], float]) -> list[float]:
    return [get(r) for r in rounds]


def spread(values: list[float], fmt: str = ".2f") -> str:
    clean = [v for v in values if not math.isnan(v)]
    if not clean:
        return "n/a"
    mid = statistics.median(clean)
    return f"{mid:{fmt}} ({min(clean):{fmt}}..{max(clean):{fmt}})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=5.0, help="each request measurement")
    parser.add_argument("--stream-seconds", type=float, default=6.0)
    parser.add_argument("--detector", choices=["base", "tiny", "none"], default="base")
    parser.add_argument("--detector-size", type=int, default=960)
    parser.add_argument("--detections", type=int, default=1, help="measured per round")
    parser.add_argument(
        "--refresh-s", type=float, default=30.0, help="re-detection interval (the default)"
    )
    parser.add_argument("--target", type=float, default=0.6, help="most a pod's cores are busy")
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/capacity.json")
    args = parser.parse_args()
    began = time.perf_counter()
    folder, detector_what = detector_folder(args.detector, args.detector_size)
    os.sched_setaffinity(0, {CLIENT_CORE})
    rounds: list[dict[str, Any]] = []
    for r in range(args.rounds):
        got: dict[str, Any] = {}
        order = ["a", "b"] if r % 2 == 0 else ["b", "a"]
        for which in order:
            if which == "a":
                got["a"] = measure_a(args)
                print(f"round {r + 1}, hands only: " + ", ".join(
                    f"{k} {v['cpu_ms' if 'cpu_ms' in v else 'cpu_ms_per_frame']} ms"
                    for k, v in got["a"].items() if isinstance(v, dict) and
                    ("cpu_ms" in v or "cpu_ms_per_frame" in v)), flush=True)  # fmt: skip
            elif folder is not None:
                got["b"] = measure_b(folder, args)
                print(f"round {r + 1}, detector: {got['b']['image_without_objects']}", flush=True)
        if "b" in got:
            got["detection_cpu_ms"] = round(
                got["b"]["image_without_objects"]["cpu_ms"] - got["a"]["image"]["cpu_ms"], 1
            )
        rounds.append(got)

    a = [g["a"] for g in rounds]
    figures: dict[str, list[float]] = {
        "keypoints request, 32 connections (batched)": each(
            a, lambda m: m["keypoints_32"]["cpu_ms"]
        ),
        f"keypoints request, {LIGHT_RPS:.0f}/s (batches of one)": each(
            a, lambda m: m["keypoints_light"]["cpu_ms"]
        ),
        "image request, 640x480 JPEG with objects": each(a, lambda m: m["image"]["cpu_ms"]),
        "image stream frame (hands only), at 30 fps": each(
            a, lambda m: m["stream_hands_30fps"]["cpu_ms_per_frame"]
        ),
        "image stream frame (hands only), at 15 fps": each(
            a, lambda m: m["stream_hands_15fps"]["cpu_ms_per_frame"]
        ),
        "image stream-second, hands only, 30 fps": each(
            a, lambda m: m["stream_hands_30fps"]["cpu_ms_per_stream_s_all_answered"]
        ),
        "image stream-second, hands only, 15 fps": each(
            a, lambda m: m["stream_hands_15fps"]["cpu_ms_per_stream_s_all_answered"]
        ),
        "keypoints stream message (8 at once), at 30/s": each(
            a, lambda m: m["stream_keypoints_30fps"]["cpu_ms_per_frame"]
        ),
        "keypoints stream-second (8 at once), 30 fps": each(
            a, lambda m: m["stream_keypoints_30fps"]["cpu_ms_per_stream_s_all_answered"]
        ),
        "keypoints stream-second (8 at once), 15 fps": each(
            a, lambda m: m["stream_keypoints_15fps"]["cpu_ms_per_stream_s_all_answered"]
        ),
    }
    detection = [g["detection_cpu_ms"] for g in rounds if "detection_cpu_ms" in g]
    if detection:
        figures["one detection (stand-in detector)"] = detection
        figures[f"re-detection per stream-second, every {args.refresh_s:g} s"] = [
            round(d / args.refresh_s, 1) for d in detection
        ]
    memory = {
        "server RSS idle, MB": each(a, lambda m: m["memory"]["samples"][0]["rss_mb"]),
        "server PSS idle, MB": each(a, lambda m: m["memory"]["samples"][0]["pss_mb"]),
        "RSS per image stream, MB": each(a, lambda m: m["memory"]["rss_mb_per_stream"]),
        "PSS per image stream, MB": each(a, lambda m: m["memory"]["pss_mb_per_stream"]),
        "RSS of the first stream, MB": each(a, lambda m: m["memory"]["rss_mb_first_stream"]),
    }
    if "b" in rounds[0]:
        memory["detector's RSS on top, MB"] = [
            round(g["b"]["rss_mb_idle"]["rss_mb"] - g["a"]["memory"]["samples"][0]["rss_mb"], 1)
            for g in rounds
            if "b" in g
        ]

    print(f"\n{'CPU-ms of the server, median of ' + str(args.rounds) + ' rounds (min..max)':62}")
    for k, v in figures.items():
        print(f"  {k:60} {spread(v, ',.1f'):>26}")
    print("memory")
    for k, v in memory.items():
        print(f"  {k:60} {spread(v, ',.0f'):>26}")

    # the fleet, from the medians
    base_mb = statistics.median(memory["server PSS idle, MB"])
    stream_mb = statistics.median(memory["RSS per image stream, MB"])
    detector_mb = statistics.median(memory.get("detector's RSS on top, MB", [0.0]))
    redetect = f"re-detection per stream-second, every {args.refresh_s:g} s"
    modes = [
        ("keypoints (robot's own hands)", "keypoints stream-second (8 at once), {fps} fps", False),
        ("images, hands only", "image stream-second, hands only, {fps} fps", False),
    ]
    if detection:
        modes.append((f"images, re-detect {args.refresh_s:g} s", modes[1][1], True))  # fmt: skip
    fleet = []
    for mode, key, detects in modes:
        for fps in RATES:
            own = statistics.median(figures[key.format(fps=fps)])
            detect = statistics.median(figures[redetect]) if detects else 0.0
            for robots in ROBOTS:
                plan = pod_plan(own, detect, robots, args.target)
                mb = base_mb + (detector_mb if detects else 0.0)
                if "keypoints" not in mode:
                    mb += plan["streams_per_pod"] * stream_mb
                fleet.append({"mode": mode, "fps": fps, **plan, "memory_per_pod_mb": round(mb),
                              "memory_gb": round(plan["pods"] * mb / 1024, 1)
                              if plan["pods"] else None})  # fmt: skip
    print(
        f"\nfleet: pods of one worker, at most {args.target:.0%} busy, N+1; CPU-ms per "
        f"stream-second (its own + re-detection)\n{'':32}{'fps':>4}{'robots':>7}{'CPU-ms':>8}"
        f"{'busy cores':>11}{'cores/pod':>10}{'streams/pod':>12}{'pod busy':>9}{'pods':>7}"
        f"{'cores':>7}{'MB/pod':>8}{'GB':>8}"
    )
    for p in fleet:
        head = f"{p['mode']:32}{p['fps']:>4}{p['robots']:>7,}{p['cpu_ms']:>8,.0f}"
        if p["pods"] is None:
            print(head + f"  does not keep up: {p['why']}")
            continue
        print(
            head + f"{p['busy_cores']:>11,.1f}{p['pod_cores']:>10}{p['streams_per_pod']:>12}"
            f"{p['pod_busy']:>9.0%}{p['pods']:>7,}{p['cores']:>7,}{p['memory_per_pod_mb']:>8,}"
            f"{p['memory_gb']:>8,.1f}"
        )
    took_s = round(time.perf_counter() - began)
    result = {
        "machine": {
            "cpus": os.cpu_count(),
            "model": cpu_model(),
            "server_core": SERVER_CORE,
            "client_core": CLIENT_CORE,
        },
        "took_s": took_s,
        "load_after": load_now(),
        "detector": {
            "measured": detector_what,
            "folder": str(folder) if folder else None,
            "refresh_s_assumed": args.refresh_s,
        },
        "target_busy": args.target,
        "cpu_ms": figures,
        "memory_mb": memory,
        "fleet": fleet,
        "rounds": rounds,
    }
    print(f"\ntook {took_s} s")
    write_results(args.out, result)


if __name__ == "__main__":
    main()
