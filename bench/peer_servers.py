"""The peer servers ``bench/peers.py`` measures mmitf against: each takes mmitf's keypoints body
on ``POST /rank``, runs ``weights/mmitf3.onnx`` with mmitf's own feature code (``app/features/``)
and ONNX Runtime options (``app.inference.engine.make_session``), and answers each object's score,
ranked.
They differ from mmitf only in the serving layer, and answer much less (no labels, landmarks,
probabilities or timings). ``PEER`` (an environment variable) picks one:

- ``minimal``: validate and compute the features, no model (a ceiling for any server on this
  stack);
- ``plain``: the model run in a sync handler (FastAPI's thread pool), one request at a time;
- ``batch``: an asyncio micro-batcher, up to ``MAX_BS`` (32) requests or ``WAIT_S`` (0.002 s)
  after the first, one ``session.run`` a batch in one worker thread (``WAIT_S=0``: greedy);
- ``batch_orjson``: the same, its answers encoded with orjson;
- ``ray``: none here: ``bench/peer_ray.py`` serves these bodies with Ray Serve, from this
  module's request model, features, model run and answer;
- ``frame``: a camera frame instead, as mmitf's multipart ``POST /predict`` takes it (an
  ``image`` part, the JPEG, and an ``objects`` part, the JSON list of ``{label, box}``), served
  with the least a server on this stack can do: Starlette's form parser, then on one thread
  OpenCV's decode to RGB, MediaPipe's hands by mmitf's detector with the service's settings
  (``bench/load.py``'s ``photo_detector``), the first hand's features and the model, and an
  orjson answer of each object's score. No limits, checks, queue or timings: the floor under
  mmitf's image path that ``bench/targets.py`` sets it against.

Run: ``PEER=batch taskset -c 0 python -m uvicorn bench.peer_servers:app --http httptools
--loop uvloop --no-access-log`` from the repository's root.
"""

from __future__ import annotations

import asyncio
import os
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import orjson
from fastapi import FastAPI, Response
from pydantic import BaseModel, Field, FiniteFloat

from app.features import HandFeatures, collate, encode_hand
from app.inference.engine import make_session

ROOT = Path(__file__).resolve().parents[1]
PEER = os.environ.get("PEER", "batch")
MAX_BS = int(os.environ.get("MAX_BS", "32"))
WAIT_S = float(os.environ.get("WAIT_S", "0.002"))
MODEL = Path(os.environ.get("PEER_ONNX", ROOT / "weights" / "mmitf3.onnx"))

Point = tuple[FiniteFloat, FiniteFloat]


class Size(BaseModel):
    width: Annotated[int, Field(gt=0, le=16384)]
    height: Annotated[int, Field(gt=0, le=16384)]


class Hand(BaseModel):
    landmarks: Annotated[list[Point], Field(min_length=21, max_length=21)]


class Obj(BaseModel):
    centroid: Point


class Body(BaseModel):
    image: Size
    hands: Annotated[list[Hand], Field(min_length=1, max_length=4)]
    objects: Annotated[list[Obj], Field(min_length=1, max_length=64)]


def features(body: Body) -> HandFeatures:
    """The first hand's model input, by mmitf's own code."""
    return encode_hand(
        body.hands[0].landmarks,
        [o.centroid for o in body.objects],
        (body.image.width, body.image.height),
    )


def ranked(scores: np.ndarray, n: int) -> dict[str, Any]:
    order = np.argsort(-scores[:n], kind="stable").tolist()
    values = scores.tolist()
    return {
        "ranking": [{"index": i, "score": values[i]} for i in order],
        "none_score": values[n],
    }


session = make_session(MODEL) if PEER not in ("minimal", "ray") else None


def run(items: list[HandFeatures], on: Any = None) -> list[np.ndarray]:
    """One ``session.run`` for the batch (``on``: another session than this module's)."""
    session_ = on or session
    assert session_ is not None
    names = {i.name for i in session_.get_inputs()}
    feeds = {k: v for k, v in collate(items).as_inputs().items() if k in names}
    scores = session_.run(["scores"], feeds)[0]
    return [scores[i, : item.num_tokens] for i, item in enumerate(items)]


class Batcher:
    """Up to MAX_BS waiting requests, or what came within WAIT_S of the first, as one batch."""

    def __init__(self) -> None:
        self.queue: asyncio.Queue[tuple[HandFeatures, asyncio.Future[np.ndarray]]] = asyncio.Queue()
        self.thread = ThreadPoolExecutor(max_workers=1)

    async def submit(self, item: HandFeatures) -> np.ndarray:
        future: asyncio.Future[np.ndarray] = asyncio.get_running_loop().create_future()
        self.queue.put_nowait((item, future))
        return await future

    async def loop(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = [await self.queue.get()]
            until = loop.time() + WAIT_S
            while len(batch) < MAX_BS:
                if not self.queue.empty():
                    batch.append(self.queue.get_nowait())
                    continue
                left = until - loop.time()
                if left <= 0:
                    break
                try:
                    batch.append(await asyncio.wait_for(self.queue.get(), left))
                except TimeoutError:
                    break
            try:
                outs = await loop.run_in_executor(self.thread, run, [b[0] for b in batch])
            except Exception as exc:
                for _, f in batch:
                    if not f.done():
                        f.set_exception(exc)
                continue
            for (_, f), out in zip(batch, outs, strict=True):
                if not f.done():
                    f.set_result(out)


batcher = Batcher()


@asynccontextmanager
async def lifespan(_: FastAPI) -> AsyncIterator[None]:
    task = asyncio.create_task(batcher.loop()) if PEER.startswith("batch") else None
    yield
    if task is not None:
        task.cancel()


app = FastAPI(lifespan=lifespan)


@app.get("/readyz")
async def readyz() -> dict[str, str]:  # what bench/load.py's Server waits for
    return {"status": "ready"}


if PEER == "minimal":

    @app.post("/rank")
    async def rank_minimal(body: Body) -> dict[str, Any]:
        features(body)
        n = len(body.objects)
        return {"ranking": [{"index": i, "score": 0.0} for i in range(n)], "none_score": 0.0}

elif PEER == "plain":

    @app.post("/rank")
    def rank_plain(body: Body) -> dict[str, Any]:
        return ranked(run([features(body)])[0], len(body.objects))

elif PEER in ("batch", "batch_orjson"):

    @app.post("/rank")
    async def rank_batched(body: Body) -> Any:
        answer = ranked(await batcher.submit(features(body)), len(body.objects))
        if PEER == "batch_orjson":
            return Response(orjson.dumps(answer), media_type="application/json")
        return answer

elif PEER == "frame":
    import cv2
    from fastapi import Request

    from bench.load import photo_detector

    detector = photo_detector()
    frame_thread = ThreadPoolExecutor(max_workers=1)  # MediaPipe's graph: one frame at a time

    def frame_scores(jpeg: bytes, boxes: list[list[float]]) -> dict[str, Any]:
        rgb = cv2.imdecode(np.frombuffer(jpeg, dtype=np.uint8), cv2.IMREAD_COLOR_RGB)
        found = detector.detect(rgb)
        if not found:
            return {"ranking": [], "none_score": None}
        centroids = [((b[0] + b[2]) / 2, (b[1] + b[3]) / 2) for b in boxes]
        size = (rgb.shape[1], rgb.shape[0])
        scores = run([encode_hand(found[0].landmarks, centroids, size)])[0]
        return ranked(scores, len(boxes))

    @app.post("/rank")
    async def rank_frame(request: Request) -> Response:
        async with request.form() as form:
            upload, objects = form["image"], form["objects"]
            assert not isinstance(upload, str) and isinstance(objects, str)
            jpeg = await upload.read()
        boxes = [o["box"] for o in orjson.loads(objects)]
        answer = await asyncio.get_running_loop().run_in_executor(
            frame_thread, frame_scores, jpeg, boxes
        )
        return Response(orjson.dumps(answer), media_type="application/json")

elif PEER != "ray":
    raise SystemExit(
        f"PEER={PEER!r}: one of minimal, plain, batch, batch_orjson, frame (ray: its own)"
    )
