"""The per-request overheads behind the service's design choices, on one core.

    python -m bench overheads [--only SECTION] [--out bench/results/overheads.json]

- FastAPI validating ``POST /predict``'s six query / header parameters declared on the route,
  against the route parsing them itself (``app.http.requests.query``), for a request that sends
  none; and the service state and pipeline as declared dependencies against one call
  (``app.http.deps.state_of``): a bare ASGI call of each, no network;
- a round trip to the inference thread with the real MM-ITF batch function (one hand, ten
  objects): ``app.inference.worker.Worker`` against ``loop.run_in_executor``, less the function's
  own time;
- the parts of a keypoints ``POST /predict`` (``bench/peers.py``'s body: one hand, ten objects)
  at one connection, in-process: the body's parse and validation, the scene's checks, the
  features, ONNX Runtime's run, the rest of the batch function (probabilities, per-hand scores),
  the batching queue's round trip to the inference thread on uvloop with 0.5 ms idle between
  requests (as a lone client leaves it; the batch function's own time, timed on the thread,
  taken off), and the answer's
  construction and encoding;
- the parts of a 640 x 480 JPEG request with its objects (``bench/load.py``'s frame, multipart)
  that MediaPipe alone does not pay: Starlette's parse of the multipart body as the route calls
  it (a bare call, no network) and the decode to RGB (``app.vision.decode.decode``);
- the hand tracker (MediaPipe's models on ONNX Runtime, ``app.hands.landmarker.HandLandmarker``;
  before issue 29, MediaPipe's own runtime) on a real 640 x 480 photo
  (``../shared/data/images/tabletop/frame1.jpg``): a fresh tracking instance's first frame
  against later ones; the transformer's first run right after a hand frame against the next,
  and after a frame and a 5 ms pause;
- a stream's hand tracker on one pointing hand, tracking up to 4 hands against 1, and on two hands,
  tracking up to 4 against 2; with 4, its palm detector looking for more hands on every frame,
  every second or every third (``MMITF_STREAM_PALM_EVERY``);
- the lite hand models (complexity 0) against the full one: time per frame, and how far its index
  finger direction (the model's pointing feature) turns from the full model's on every real photo
  in ``../shared/data/images``.

Medians unless said otherwise; the process is pinned to core 0. ``--only stream_tracking`` (or
another section's name) measures that section alone and replaces it in the results file, keeping
the others as they were measured.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import numpy as np

# at module level: the routes' annotations are strings (postponed evaluation), which FastAPI
# resolves in this module's globals
from fastapi import Depends, FastAPI, Header, Query, Request, Response

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
IMAGES = ROOT.parent / "shared" / "data" / "images"

from app.http.deps import StateDep, state_of  # noqa: E402
from bench import median_s, write_results  # noqa: E402


def median_us(fn: Callable[[], Any], repeats: int = 2000) -> float:
    return round(median_s(fn, repeats) * 1e6, 1)


async def _stand_in_pipeline(state: StateDep) -> Any:  # the pipeline as a declared dependency
    return state.serving()


def fastapi_overheads() -> dict[str, dict[str, float]]:
    """Bare ASGI calls of routes that differ in one thing: six query / header parameters declared
    to FastAPI or parsed in the route; the service state and pipeline as declared dependencies or
    fetched by one call (``app.http.deps.state_of(request).serving()``)."""
    from types import SimpleNamespace

    from app.http.requests import query
    from app.schemas.requests import PredictParams

    no_params = PredictParams()
    app = FastAPI()
    app.state.service = SimpleNamespace(serving=lambda: "ready")

    @app.post("/declared")
    async def declared(  # the six parameters as /predict declared them before
        request: Request,
        model: Annotated[str | None, Query()] = None,
        top_k: Annotated[int | None, Query(ge=1)] = None,
        queries: Annotated[str | None, Query(max_length=2000)] = None,
        annotate: Annotated[bool, Query()] = False,
        scene: Annotated[str | None, Query(min_length=1, max_length=128)] = None,
        x_request_deadline_ms: Annotated[float | None, Header(gt=0)] = None,
    ) -> Response:
        return Response(b"{}", media_type="application/json")

    @app.post("/parsed")
    async def parsed(request: Request) -> Response:
        query(request.scope, PredictParams, no_params)
        return Response(b"{}", media_type="application/json")

    @app.post("/dependencies")
    async def dependencies(
        request: Request,
        pipeline: Annotated[Any, Depends(_stand_in_pipeline)],
        state: StateDep,
    ) -> Response:
        return Response(b"{}", media_type="application/json")

    @app.post("/called")
    async def called(request: Request) -> Response:
        state_of(request).serving()
        return Response(b"{}", media_type="application/json")

    async def call(path: str) -> None:
        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1",
                 "method": "POST", "scheme": "http", "path": path, "raw_path": path.encode(),
                 "query_string": b"", "root_path": "", "client": ("127.0.0.1", 1),
                 "server": ("127.0.0.1", 80),
                 "headers": [(b"content-type", b"application/json"), (b"host", b"x")]}  # fmt: skip

        async def receive() -> dict[str, Any]:
            return {"type": "http.request", "body": b"{}", "more_body": False}

        async def send(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start" and message["status"] != 200:
                raise RuntimeError(f"{path} answered {message['status']}")

        await app(scope, receive, send)

    async def measure(path: str) -> float:
        for _ in range(300):
            await call(path)
        times = []
        for _ in range(3000):
            t = time.perf_counter()
            await call(path)
            times.append(time.perf_counter() - t)
        return round(statistics.median(times) * 1e6, 1)

    async def all_routes() -> dict[str, float]:
        paths = ("/declared", "/parsed", "/dependencies", "/called")
        out: dict[str, list[float]] = {path: [] for path in paths}
        for _ in range(3):  # interleaved
            for path in paths:
                out[path].append(await measure(path))
        return {k: statistics.median(v) for k, v in out.items()}

    us = asyncio.run(all_routes())
    return {
        "parameters": {"declared_us": us["/declared"], "parsed_us": us["/parsed"]},
        "state_and_pipeline": {"dependencies_us": us["/dependencies"], "called_us": us["/called"]},
    }


def one_hand_job() -> tuple[Any, Any]:
    from app.inference.engine import load_models
    from app.inference.predictor import Job, batch_function
    from app.observation import Hand, ObservedObject, build_observation
    from app.settings import Settings

    settings = Settings()
    models = load_models(settings.weights_dir)
    landmarks = np.random.default_rng(0).uniform(100, 300, (21, 2))
    objects = [ObservedObject(i, None, (50.0 + 50 * i, 300.0), None, None, "client")
               for i in range(10)]  # fmt: skip
    scene = build_observation(640, 480, objects, [Hand(landmarks, None)], settings)
    return batch_function(models["mmitf3"]), [Job(scene)]


def keypoints_request_parts() -> dict[str, float]:
    """Each part of a keypoints request's serving, timed alone (medians, µs). Where a part is
    one function less another (the post-processing: the batch function less its features and
    run), the two alternate and each pair's difference is taken, so that a change of the
    machine's speed meets both."""
    import orjson
    import uvloop  # the server's event loop (uvicorn[standard]); asyncio's own wakes slower

    from app.inference import batcher
    from app.inference.batches import Job, batch_features, batch_function
    from app.inference.engine import load_models
    from app.inference.worker import Worker
    from app.observation import (
        build_observation,
        hands_from_request,
        new_timings,
        objects_from_request,
        response,
    )
    from app.schemas.requests import PredictRequest
    from app.settings import Settings
    from bench.peers import body_1280x720

    settings = Settings(intra_op_threads=1)
    model = load_models(settings.weights_dir, threads=1)["mmitf3"]
    body = body_1280x720()
    req = PredictRequest.model_validate(orjson.loads(body))

    def scene_of() -> Any:
        hands = hands_from_request(req.hands)
        objects = objects_from_request(req.objects, settings)
        return build_observation(req.image.width, req.image.height, objects, hands, settings)

    scene = scene_of()
    jobs = [Job(scene)]
    fn = batch_function(model)
    features = batch_features(jobs)
    ((scores, _),) = fn(jobs)
    out = {
        "validate_us": median_us(lambda: PredictRequest.model_validate(orjson.loads(body))),
        "scene_us": median_us(scene_of),
        "features_us": median_us(lambda: batch_features(jobs)),
        "onnx_run_us": median_us(lambda: model.engine.run(features)),
        "batch_function_us": median_us(lambda: fn(jobs)),
        "answer_us": median_us(lambda: orjson.dumps(
            response(scene, model, scores, None, time.perf_counter(), new_timings()))),
    }  # fmt: skip
    post = []
    for _ in range(2200):
        t0 = time.perf_counter()
        model.engine.run(batch_features(jobs))
        t1 = time.perf_counter()
        fn(jobs)
        post.append((time.perf_counter() - t1) - (t1 - t0))
    out["post_processing_us"] = round(statistics.median(post[200:]) * 1e6, 1)

    ran: list[float] = []

    def timed(items: list[Any]) -> Any:
        t = time.perf_counter()
        try:
            return fn(items)
        finally:
            ran.append(time.perf_counter() - t)

    async def queued() -> float:  # the service's queue and worker, this function timed inside
        q = batcher.Batcher(timed, max_batch_size=settings.max_batch_size,
                            worker=Worker("inference"))  # fmt: skip
        await q.start()
        over = []
        for _ in range(2200):
            t = time.perf_counter()
            await q.submit(jobs[0], deadline=time.monotonic() + 1.0)
            over.append(time.perf_counter() - t - ran[-1])
            await asyncio.sleep(0.0005)
        await q.stop(1.0)
        return statistics.median(over[200:]) * 1e6

    out["queue_round_trip_us"] = round(uvloop.run(queued()), 1)
    return out


def image_request_parts() -> dict[str, float]:
    """The multipart body's parse (``request.form`` with the route's limits, the image read, the
    form closed) and the frame's decode, each timed alone on the server's core."""
    from starlette.requests import Request

    from app.vision.decode import decode
    from bench.load import frame_640x480, multipart

    jpeg, objects = frame_640x480()
    body, content_type = multipart(jpeg, objects)
    scope = {"type": "http", "method": "POST", "path": "/predict", "query_string": b"",
             "headers": [(b"content-type", content_type.encode()),
                         (b"content-length", str(len(body)).encode())]}  # fmt: skip

    async def parse() -> bytes:
        sent = False

        async def receive() -> dict[str, Any]:
            nonlocal sent
            if sent:
                return {"type": "http.disconnect"}
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}

        form = await Request(scope, receive).form(
            max_files=2, max_fields=8, max_part_size=len(body)
        )
        image = form["image"]
        data = await image.read() if not isinstance(image, str) else b""
        await form.close()
        return data

    async def timed() -> float:
        assert await parse() == jpeg
        times = []
        for _ in range(1000):
            t = time.perf_counter()
            await parse()
            times.append(time.perf_counter() - t)
        return round(statistics.median(times) * 1e6, 1)

    return {
        "jpeg_bytes": len(jpeg),
        "multipart_parse_us": asyncio.run(timed()),
        "decode_us": median_us(lambda: decode(jpeg, max_pixels=10**7, max_side=10**4), 300),
    }


def thread_hop() -> dict[str, float]:
    from concurrent.futures import ThreadPoolExecutor

    from app.inference.worker import Worker

    fn, jobs = one_hand_job()

    def stamped() -> tuple[float, float]:
        t = time.perf_counter()
        fn(jobs)
        return t, time.perf_counter()

    async def measure() -> dict[str, float]:
        loop = asyncio.get_running_loop()
        executor, worker = ThreadPoolExecutor(max_workers=1), Worker("bench")
        runners = {
            "run_in_executor_us": lambda: loop.run_in_executor(executor, stamped),
            "worker_us": lambda: worker.run(stamped),
        }
        out: dict[str, list[float]] = {k: [] for k in runners}
        for _ in range(3):  # interleaved rounds
            for name, run in runners.items():
                hops = []
                for _ in range(2000):
                    t0 = time.perf_counter()
                    t1, t2 = await run()
                    hops.append((t1 - t0) + (time.perf_counter() - t2))
                out[name].append(statistics.median(hops[200:]) * 1e6)
        worker.close()
        executor.shutdown()
        return {k: round(statistics.median(v), 1) for k, v in out.items()}

    return asyncio.run(measure())


def mediapipe_start_and_cold_onnx() -> dict[str, float]:
    import cv2

    from app.hands.landmarker import HandLandmarker, read_rgb
    from app.inference.engine import MMITFEngine
    from model_export.export import random_batch

    rgb = cv2.resize(read_rgb(str(IMAGES / "tabletop" / "frame1.jpg")), (640, 480))
    HandLandmarker().detect(rgb)  # the module's own one-off loading, out of the figures
    first, later = [], []
    for _ in range(5):
        with HandLandmarker(tracking=True) as d:
            t = time.perf_counter()
            d.detect(rgb)
            first.append(time.perf_counter() - t)
            for _ in range(5):
                t = time.perf_counter()
                d.detect(rgb)
                later.append(time.perf_counter() - t)
    engine = MMITFEngine(ROOT / "weights" / "mmitf3.onnx")
    batch = random_batch(1, 11, np.random.default_rng(0))
    after_mp, next_run, after_pause = [], [], []
    with HandLandmarker() as d:
        for _ in range(40):
            d.detect(rgb)
            t = time.perf_counter()
            engine.scores(batch)
            after_mp.append(time.perf_counter() - t)
            t = time.perf_counter()
            engine.scores(batch)
            next_run.append(time.perf_counter() - t)
            # a pause after the frame: were MediaPipe's threads still spinning on the core, the
            # run would be back to its speed; were its caches the cause, it would not
            d.detect(rgb)
            time.sleep(0.005)
            t = time.perf_counter()
            engine.scores(batch)
            after_pause.append(time.perf_counter() - t)
    ms = lambda v: round(statistics.median(v) * 1e3, 2)  # noqa: E731
    return {"fresh_first_frame_ms": ms(first), "later_frames_ms": ms(later),
            "onnx_after_mediapipe_ms": ms(after_mp), "onnx_next_run_ms": ms(next_run),
            "onnx_after_mediapipe_and_5ms_pause_ms": ms(after_pause)}  # fmt: skip


def tracking_max_hands() -> dict[str, float]:
    """A stream's MediaPipe (video mode), 10 ms between frames as in a stream, on the same photo
    again and again: frame1 (one pointing hand, at 640 x 480) tracking up to 4 hands (the
    default) or 1 (``{"type": "config", "max_hands": 1}``), and frame15 (two hands, as taken)
    tracking up to 4 or 2. With fewer hands in view than it tracks, MediaPipe's palm detector
    looks for more on every frame (``palm_every`` 1, MediaPipe's own way) or on every second or
    third (``MMITF_STREAM_PALM_EVERY``); with as many, never. Means over the frames, since with
    ``palm_every`` above 1 the frames alternate between two costs; the configurations are
    interleaved, eight rounds of 15 frames each."""
    import cv2

    from app.hands.landmarker import HandLandmarker, read_rgb

    one = cv2.resize(read_rgb(str(IMAGES / "tabletop" / "frame1.jpg")), (640, 480))
    two = read_rgb(str(IMAGES / "tabletop" / "frame15.jpg"))
    cases = {}
    for key, rgb, max_hands in (("max_hands_4", one, 4), ("max_hands_1", one, 1),
                                ("two_hands_max_hands_4", two, 4),
                                ("two_hands_max_hands_2", two, 2)):  # fmt: skip
        for every in (1, 2, 3) if max_hands > 2 else (1,):
            d = HandLandmarker(max_hands=max_hands, tracking=True, palm_every=every)
            for _ in range(6):
                d.detect(rgb)
            cases[f"{key}_palm_every_{every}_ms"] = (d, rgb, [])
    for _ in range(8):
        for d, rgb, times in cases.values():
            for _ in range(15):
                t = time.perf_counter()
                d.detect(rgb)
                times.append(time.perf_counter() - t)
                time.sleep(0.01)
    out = {}
    for key, (d, _, times) in cases.items():
        out[key] = round(statistics.fmean(times) * 1e3, 2)
        d.close()
    return out


def lite_against_full() -> dict[str, float]:
    import cv2

    from app.features import finger_vectors
    from app.hands.landmarker import HandLandmarker, read_rgb

    frame = cv2.resize(read_rgb(str(IMAGES / "tabletop" / "frame1.jpg")), (640, 480))
    full, lite = HandLandmarker(model_complexity=1), HandLandmarker(model_complexity=0)
    times = {}
    for name, d in (("full", full), ("lite", lite)):
        times[f"{name}_ms"] = round(median_us(lambda d=d: d.detect(frame), 40) / 1e3, 1)
    turns, missed, hands = [], 0, 0
    for path in sorted(IMAGES.glob("*/*.jpg")):
        rgb = read_rgb(str(path))
        lite_hands = lite.detect(rgb)
        for h in full.detect(rgb):
            hands += 1
            if not lite_hands:
                missed += 1
                continue
            other = min(lite_hands, key=lambda x: float(np.abs(x.landmarks - h.landmarks).sum()))
            a, b = finger_vectors(h.landmarks), finger_vectors(other.landmarks)
            cos = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
            turns.append(float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))))
    full.close()
    lite.close()
    return {**times, "hands": hands, "lite_missed": missed,
            "direction_turn_median_deg": round(float(np.median(turns)), 1),
            "direction_turn_p90_deg": round(float(np.quantile(turns, 0.9)), 1)}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/overheads.json")
    parser.add_argument("--only", choices=sorted(SECTIONS), default=None)
    args = parser.parse_args()
    os.sched_setaffinity(0, {0})
    if args.only is not None and SECTIONS[args.only][1] and not IMAGES.is_dir():
        parser.error(f"{args.only} needs {IMAGES}")
    result: dict[str, Any] = {"core": 0}
    if args.only is not None:
        result = json.loads(args.out.read_text()) if args.out.exists() else result
    for name, (measure, needs_images) in SECTIONS.items():
        if args.only in (None, name) and (IMAGES.is_dir() or not needs_images):
            result.update(measure())
    for section, figures in result.items():
        if isinstance(figures, dict):
            print(f"{section}:")
            for name, value in figures.items():
                print(f"  {name:36} {value}")
    write_results(args.out, result)


def _fastapi() -> dict[str, Any]:
    fastapi = fastapi_overheads()
    return {"fastapi_parameters": fastapi["parameters"],
            "fastapi_dependencies": fastapi["state_and_pipeline"]}  # fmt: skip


# section -> (what measures it, whether it needs ../shared/data/images); the results file keeps
# this order
SECTIONS: dict[str, tuple[Callable[[], dict[str, Any]], bool]] = {
    "fastapi": (_fastapi, False),
    "inference_thread_round_trip": (lambda: {"inference_thread_round_trip": thread_hop()}, False),
    "keypoints_request": (lambda: {"keypoints_request": keypoints_request_parts()}, False),
    "image_request": (lambda: {"image_request": image_request_parts()}, True),
    "mediapipe": (lambda: {"mediapipe": mediapipe_start_and_cold_onnx()}, True),
    "stream_tracking": (lambda: {"stream_tracking": tracking_max_hands()}, True),
    "hand_model": (lambda: {"hand_model": lite_against_full()}, True),
}


if __name__ == "__main__":
    main()
