"""Where a ``POST /predict`` request's CPU time goes in the running server, sampled by py-spy.

    python -m bench profile [--connections 1 32] [--seconds 15] [--path /predict]
                            [--image] [--out bench/results/profile.json]

py-spy samples the server (pinned to core 0) while wrk loads it from core 1, and every sample is
put in one part of the request by its innermost frame that names one. The parts: HTTP parsing
and writing (uvicorn, httptools), the framework (Starlette, FastAPI: the routing, request
objects, exception middleware), the service's own code around the request (its middleware: keys
and request ids; the route, its admission and the pipeline), metrics (prometheus_client), body
parsing and validation (orjson, pydantic), the scene's checks and the features, the queue and
the thread hop (the batcher, the worker, asyncio's own steps), ONNX Runtime, the answer's
construction and its encoding; for ``--image`` also decoding and MediaPipe. Samples where the
event loop waits for work are counted apart (idle). A part's time per request is its share of
the samples times the wall time per request (one core: the server's threads share it). Each
kind of request (keypoints, ``--image``) is a section of the results file, the other kept.
Needs py-spy (a dev dependency) and wrk.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import write_results  # noqa: E402
from bench.load import CLIENT_CORE, Server, frame_640x480, multipart  # noqa: E402
from bench.peers import body_1280x720, wrk  # noqa: E402

# (part, patterns of a frame "function (file)"), the innermost frame that matches wins; the order
# breaks ties within one frame
PARTS: list[tuple[str, tuple[str, ...]]] = [
    ("ONNX Runtime", ("onnxruntime/",)),
    ("the hand models", ("app/hands/",)),
    ("decoding the image", ("app/vision/decode.py", "simplejpeg", "cv2")),
    ("metrics", ("prometheus_client/", "app/metrics.py")),
    ("answer: encoding", ("orjson", "dumps")),
    (
        "answer: construction",
        (
            "response (app/observation.py)",
            "rank (app/observation.py)",
            "rank.<locals>",
            "as_json",
            "ms (app",
        ),
    ),
    ("body: parsing and validation", ("pydantic", "loads (app/http/", "read_body")),
    (
        "scene checks and features",
        (
            "app/features/",
            "build_observation",
            "objects_from_request",
            "batch_features",
            "calibration",
            "__create_fn__",
        ),
    ),
    (
        "queue, thread hop",
        (
            "app/inference/batcher.py",
            "app/inference/worker.py",
            "app/inference/predictor.py",
            "app/gone.py",
            "asyncio/",
            "concurrent/",
        ),
    ),
    (
        "the service: middleware, route, admission, pipeline",
        ("app/http/auth.py", "app/main.py", "app/http/", "app/pipeline.py", "app/errors.py"),
    ),
    ("framework (Starlette, FastAPI)", ("starlette/", "fastapi/", "opentelemetry")),
    ("HTTP parsing and writing (uvicorn)", ("uvicorn/", "httptools", "h11")),
]
# a thread waiting, its leaf the Python frame that called the blocking C function: the event
# loop (uvloop's run), the inference thread's queue, the default executor's threads
IDLE = ("Runner.run (asyncio/runners.py)", "Worker._serve (app/inference/worker.py)",
        "_worker (concurrent/futures/thread.py)", "wait (threading.py)")  # fmt: skip


def part_of(frames: list[str]) -> tuple[str, str]:
    """The part a sample is in, and the frame that says so."""
    for frame in reversed(frames):
        for name, patterns in PARTS:
            if any(p in frame for p in patterns):
                return name, frame
    return "other", frames[-1] if frames else ""


def account(raw: Path) -> dict[str, Any]:
    """py-spy's raw samples -> samples per part, main thread and others."""
    parts: collections.Counter[str] = collections.Counter()
    where: collections.Counter[tuple[str, str]] = collections.Counter()
    idle = 0
    for line in raw.read_text().splitlines():
        if not line.strip():
            continue
        stack, count = line.rsplit(" ", 1)
        frames = [re.sub(r":\d+\)", ")", f) for f in stack.split(";")[1:]]
        n = int(count)
        if frames and frames[-1] in IDLE:
            idle += n
            continue
        part, frame = part_of(frames)
        parts[part] += n
        where[(part, frame)] += n
    top = {
        part: [[frame, n] for (p, frame), n in where.most_common() if p == part][:5]
        for part in parts
    }
    return {"parts": dict(parts), "idle": idle, "top_frames": top}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--connections", type=int, nargs="+", default=[1, 32])
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--path", default="/predict")
    parser.add_argument("--image", action="store_true", help="a 640 x 480 JPEG, multipart")
    parser.add_argument("--rate", type=int, default=250, help="py-spy samples a second")
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/profile.json")
    args = parser.parse_args()
    for tool in ("py-spy", "wrk"):
        if shutil.which(tool) is None and not (Path(sys.executable).parent / tool).exists():
            raise SystemExit(f"{tool} is needed (pip install py-spy; apt-get install wrk)")
    spy = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
    os.sched_setaffinity(0, {CLIENT_CORE})
    if args.image:
        jpeg, objects = frame_640x480()
        body, ctype = multipart(jpeg, objects)
    else:
        body, ctype = body_1280x720(), "application/json"
    results: dict[str, Any] = {"path": args.path}
    with tempfile.TemporaryDirectory() as tmp:
        body_file = Path(tmp) / "body"
        body_file.write_bytes(body)
        server = Server({"MMITF_DEFAULT_MODEL": "mmitf3"})
        try:
            for c in args.connections:
                wrk(server.port, args.path, body_file, 3, c, ctype)  # warm
                raw = Path(tmp) / f"c{c}.txt"
                load = subprocess.Popen(
                    ["taskset", "-c", str(CLIENT_CORE), "wrk", "-t1", f"-c{c}",
                     f"-d{round(args.seconds) + 3}s", "-s", str(ROOT / "bench" / "wrk_post.lua"),
                     f"http://127.0.0.1:{server.port}{args.path}"],
                    env={**os.environ, "BODY": str(body_file), "CONTENT_TYPE": ctype},
                    stdout=subprocess.PIPE, text=True,
                )  # fmt: skip
                time.sleep(1.0)
                subprocess.run(
                    [spy, "record", "-p", str(server.proc.pid), "-d", f"{args.seconds:g}",
                     "-r", str(args.rate), "-f", "raw", "-o", str(raw), "--threads"],
                    capture_output=True, check=True,
                )  # fmt: skip
                out, _ = load.communicate()
                line = next(x for x in out.splitlines() if x.startswith("RESULT "))
                figures = json.loads(line[len("RESULT ") :])
                got = account(raw)
                busy = sum(got["parts"].values())
                wall_ms = 1e3 / figures["rps"]
                # samples of all threads over the samples the profile had time for: how busy
                # the core was; each part's time per request is its share of that
                taken = args.seconds * args.rate
                per = {
                    k: round(v / taken * wall_ms, 4)
                    for k, v in sorted(got["parts"].items(), key=lambda kv: -kv[1])
                }
                results[f"c{c}"] = {
                    "rps": figures["rps"],
                    "wall_ms_per_request": round(wall_ms, 4),
                    "cpu_share": round(busy / taken, 3),
                    "ms_per_request": per,
                    "samples": got,
                }
                print(f"\n{c} connection(s): {figures['rps']:.0f} req/s, {wall_ms:.3f} ms a "
                      f"request, the server's core {100 * busy / taken:.0f} % busy")  # fmt: skip
                print(f"  {'part':40} {'ms / request':>12} {'share':>7}")
                for k, v in per.items():
                    print(f"  {k:40} {v:12.4f} {100 * got['parts'][k] / busy:6.1f}%")
        finally:
            server.stop()
    section = "image" if args.image else "keypoints"
    if args.path != "/predict":
        section += f" {args.path}"
    write_results(args.out, results, section=section)


if __name__ == "__main__":
    main()
